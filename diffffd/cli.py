"""Command-line interface: ``diffffd SUBCOMMAND ...``.

Exit codes: 0 success, 1 the job ran but did not succeed (e.g. a fit whose solver
failed), 2 bad input (any :class:`diffffd.errors.DiffffdError`, bad arguments).
Only this module (and :mod:`diffffd.io`) touches argv, stdout and exit codes.

Each subcommand is a pair ``_add_NAME(subparsers)`` / ``_run_NAME(args) -> int``
registered in ``_COMMANDS``.
"""

from __future__ import annotations

import argparse
import sys

from diffffd.errors import DiffffdError

# --- subcommands -----------------------------------------------------------------------------
# (each section below is owned by the module it drives; keep them independent)

_COMMANDS: list = []  # (name, add_parser, run)


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="diffffd",
        description="Differentiable free-form deformation of 2D textured objects.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, add, run in _COMMANDS:
        p = add(sub)
        p.set_defaults(_run=run, _name=name)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except DiffffdError as exc:
        print(f"diffffd {args._name}: error: {exc}", file=sys.stderr)
        return 2
    except FileNotFoundError as exc:
        print(f"diffffd {args._name}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
