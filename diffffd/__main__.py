"""``python -m diffffd``: the command line (see :mod:`diffffd._cli`)."""

if __name__ == "__main__":
    from diffffd._cli import main

    raise SystemExit(main())
