"""``diffffd edit``: argument parsing (light: argparse only) and the run entry (heavy imports
happen inside :func:`run_edit`)."""

from __future__ import annotations

import sys
from pathlib import Path

__all__ = ["add_edit_parser", "run_edit", "open_document", "check_edit_paths"]


def add_edit_parser(sub):
    p = sub.add_parser(
        "edit",
        help="edit a mesh, its tags, poses and keys interactively in the browser",
        description=(
            "Open the interactive editor on IMAGE (start with Auto-mesh), on MESH.json (with "
            "--image) or on SCENE.json. Serves a page on 127.0.0.1 only and prints its URL, "
            "with a per-run secret token, as the first line of standard output. Ctrl-C stops "
            "it; unsaved work is kept in OUT.recovery.json and offered at the next start."
        ),
    )
    p.add_argument("input", metavar="IMAGE|MESH.json|SCENE.json", help="what to edit")
    p.add_argument("--image", default=None, help="source image (for a mesh file, or to override)")
    p.add_argument(
        "-o",
        "--output",
        default=None,
        metavar="OUT.json",
        help="scene file that Save writes (default: SCENE.json itself, else INPUT.scene.json)",
    )
    p.add_argument("--levels", type=int, default=None, metavar="L", help="subdivision levels (3)")
    p.add_argument("--port", type=int, default=0, metavar="N", help="port (0: a free one)")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="interface to serve on (default 127.0.0.1; anything else is reachable by others)",
    )
    p.add_argument("--no-browser", action="store_true", help="do not open a browser")
    return p


def open_document(input_path: str, *, image: str | None = None, levels: int | None = None):
    """``(Document, default output path)`` for an image, mesh or scene file."""
    from diffffd import DiffffdError, read_image
    from diffffd._editor.document import Document, State, state_from_scene
    from diffffd._io.meshfile import load_scene_or_mesh

    src = Path(input_path)
    if not src.exists():
        raise FileNotFoundError(f"{src}: no such file")
    if src.suffix.lower() == ".json":
        scene = load_scene_or_mesh(src)
        image_path = Path(image) if image else scene.image
        if image_path is None:
            raise DiffffdError(f"{src} names no image; pass --image IMAGE.")
        state = state_from_scene(scene)
        lv = scene.levels if levels is None else levels
        is_scene = bool(scene.poses) or scene.image is not None
        output = src if is_scene else src.with_suffix(".scene.json")
    else:
        image_path = Path(image) if image else src
        state = None
        lv = 3 if levels is None else levels
        output = src.with_suffix(".scene.json")
    img = read_image(image_path)
    if state is None:
        state = State()
    if not 0 <= lv <= 8:
        raise DiffffdError(f"--levels must be in [0, 8]; got {lv}.")
    doc = Document(image=img, image_path=Path(image_path).resolve(), levels=lv, state=state)
    if state.mesh is not None:
        doc.surface()  # a mesh without a valid surface is refused here (exit 2)
    return doc, output


def check_edit_paths(args) -> None:
    """Refuse a missing input (or ``--image``) and an ``-o`` that is not a ``.json`` scene,
    before anything heavy is imported (JAX takes seconds to load)."""
    from diffffd._errors import DiffffdError, OutputError

    for option, path in (("input", args.input), ("--image", args.image)):
        if path is not None and not Path(path).exists():
            raise DiffffdError(f"{option} {path}: there is no such file; check the path.")
    if args.output is not None and Path(args.output).suffix.lower() != ".json":
        raise OutputError(
            f"-o {args.output}: the editor saves a scene, a .json file; give -o OUT.json."
        )


def run_edit(args) -> int:
    check_edit_paths(args)
    from diffffd._editor.server import LOOPBACK_HOSTS, EditorApp, serve

    doc, output = open_document(args.input, image=args.image, levels=args.levels)
    output = Path(args.output) if args.output else output
    recovery = output.with_suffix(".recovery.json")
    found = recovery if recovery.exists() else None
    if found:
        print(
            f"diffffd edit: unsaved work from an earlier session is in {found}; the page offers "
            "to restore it.",
            file=sys.stderr,
        )
    allowed = set(LOOPBACK_HOSTS)
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(
            f"diffffd edit: warning: serving on {args.host}: other machines that can reach it "
            "can try to connect (the token still guards the editor).",
            file=sys.stderr,
        )
        allowed.add(args.host)
        if args.host in ("0.0.0.0", "::"):  # every interface: accept this machine's names
            import socket

            names = {socket.gethostname(), socket.getfqdn()}
            for name in list(names):
                try:
                    names.update(a[4][0] for a in socket.getaddrinfo(name, None))
                except OSError:
                    pass
            allowed.update(n.lower() for n in names if n)
    app = EditorApp(
        doc, output=output, recovery=recovery, recovery_found=found, allowed_hosts=allowed
    )
    serve(app, host=args.host, port=args.port, open_browser=not args.no_browser)
    if doc.dirty and doc.state.mesh is not None:
        print(f"diffffd edit: stopped; unsaved work is kept in {recovery}.", file=sys.stderr)
    else:
        print("diffffd edit: stopped.", file=sys.stderr)
    return 0
