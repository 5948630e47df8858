"""``diffffd edit``: argument parsing (light: argparse only) and the run entry (heavy imports
happen inside :func:`run_edit`)."""

from __future__ import annotations

import sys
from pathlib import Path

__all__ = [
    "add_edit_parser",
    "run_edit",
    "open_document",
    "build_app",
    "check_edit_paths",
    "is_puppet_input",
    "open_puppet_document",
]

#: Pixels above which the editor warns that the picture is large (each pose renders it).
LARGE_PICTURE_PIXELS = 4096 * 4096


def _positive(text: str) -> int:
    import argparse

    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number; got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1; got {n}")
    return n


def _port(text: str) -> int:
    import argparse

    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number; got {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(
            f"must be in [0, 65535] (0: a free one); got {port}"
        ) from None
    return port


def add_edit_parser(sub):
    p = sub.add_parser(
        "edit",
        help="edit a mesh, its tags, poses and keys interactively in the browser",
        description=(
            "Open the interactive editor on IMAGE (start with Auto-mesh), on MESH.json (with "
            "--image) or on SCENE.json. Serves a page on 127.0.0.1 only and prints its URL, "
            "with a per-run secret token, as the first line of standard output. Ctrl-C stops "
            "it (a second Ctrl-C at once); unsaved work is kept in OUT.recovery.json and "
            "offered at the next start. Paths typed in the page stay inside the root folder. "
            "A layered picture (.ora, .psd, a folder of layers) or a puppet scene (format 2.0) "
            "opens as a puppet, one part active, with a Parts panel; Save writes a 2.0 scene."
        ),
    )
    p.add_argument(
        "input",
        metavar="IMAGE|MESH.json|SCENE.json|LAYERED",
        help="what to edit (LAYERED: .ora, .psd or a folder of layers)",
    )
    p.add_argument("--image", default=None, help="source image (for a mesh file, or to override)")
    p.add_argument(
        "-o",
        "--output",
        default=None,
        metavar="OUT.json",
        help="scene file that Save writes (default: SCENE.json itself, else INPUT.scene.json)",
    )
    p.add_argument("--levels", type=int, default=None, metavar="L", help="subdivision levels (3)")
    p.add_argument("--port", type=_port, default=0, metavar="N", help="port (0: a free one)")
    p.add_argument(
        "--root",
        default=None,
        metavar="DIR",
        help="the folder the page may read and write in (default: the output scene's folder)",
    )
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="interface to serve on (default 127.0.0.1; anything else is reachable by others)",
    )
    p.add_argument(
        "--max-pixels",
        type=_positive,
        default=None,
        metavar="N",
        help="accept pictures of up to N pixels (default 89 478 485; larger files are refused "
        "as possible decompression bombs)",
    )
    p.add_argument("--no-browser", action="store_true", help="do not open a browser")
    return p


def open_document(
    input_path: str,
    *,
    image: str | None = None,
    levels: int | None = None,
    max_pixels: int | None = None,
):
    """``(Document, default output path)`` for an image, mesh or scene file (``max_pixels``:
    the largest picture read, default :data:`diffffd._io.images.MAX_PIXELS`)."""
    from diffffd import DiffffdError, read_image
    from diffffd._editor.document import Document, State, state_from_scene
    from diffffd._io.meshfile import load_scene_or_mesh

    src = Path(input_path)
    if not src.exists():
        raise FileNotFoundError(f"{src}: no such file")
    if is_puppet_input(src):  # a layered picture or a 2.0 scene: the puppet editor
        return open_puppet_document(src, levels=levels)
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
    from diffffd._errors import ImageError
    from diffffd._io.images import MAX_PIXELS

    try:
        img = read_image(image_path, max_pixels=max_pixels or MAX_PIXELS)
    except ImageError as exc:
        if "max_pixels" not in str(exc):
            raise
        raise ImageError(
            str(exc).replace("pass a larger max_pixels", "pass --max-pixels N")
        ) from None
    if img.shape[0] * img.shape[1] > LARGE_PICTURE_PIXELS:
        print(
            f"diffffd edit: warning: {Path(image_path).name} is {img.shape[1]}x{img.shape[0]} "
            f"pixels (over {LARGE_PICTURE_PIXELS // 10**6} megapixels): every pose and export "
            "renders all of them, so edits and films are slow; a smaller copy edits faster.",
            file=sys.stderr,
        )
    if state is None:
        state = State()
    if not 0 <= lv <= 8:
        raise DiffffdError(f"--levels must be in [0, 8]; got {lv}.")
    doc = Document(image=img, image_path=Path(image_path).resolve(), levels=lv, state=state)
    if state.mesh is not None:
        doc.surface()  # a mesh without a valid surface is refused here (exit 2)
    return doc, output


def is_puppet_input(src: Path) -> bool:
    """Whether ``src`` opens as a puppet: a folder, an ``.ora``/``.psd`` file or a 2.0 scene."""
    from diffffd._io.puppetfile import is_puppet_file

    suffix = src.suffix.lower()
    return src.is_dir() or suffix in (".ora", ".psd") or (suffix == ".json" and is_puppet_file(src))


def open_puppet_document(src: Path, *, levels: int | None = None):
    """``(PuppetDocument, default output path)`` of a layered picture (made into a puppet as
    :func:`diffffd._commands.puppet.open_puppet` makes it) or a 2.0 scene."""
    from diffffd import DiffffdError
    from diffffd._commands.puppet import open_puppet
    from diffffd._editor.puppetdoc import puppet_document

    if levels is not None and not 0 <= levels <= 8:
        raise DiffffdError(f"--levels must be in [0, 8]; got {levels}.")
    puppet = open_puppet(src, levels=3 if levels is None else levels)
    if src.suffix.lower() == ".json":
        output = src
    else:
        output = src.parent / f"{src.name.rsplit('.', 1)[0]}.scene.json"
    doc = puppet_document(puppet, path=src, levels=levels)
    doc.surface()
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


def build_app(args):
    """The :class:`~diffffd._editor.server.EditorApp` of parsed ``diffffd edit`` arguments:
    the document, the root folder, this run's recovery file (an earlier run's file moved
    aside and offered, see :func:`diffffd._editor.paths.recovery_files`) and the hosts."""
    from diffffd import DiffffdError
    from diffffd._editor.paths import recovery_files
    from diffffd._editor.server import LOOPBACK_HOSTS, EditorApp

    doc, output = open_document(
        args.input,
        image=args.image,
        levels=args.levels,
        max_pixels=getattr(args, "max_pixels", None),
    )
    output = Path(args.output) if args.output else output
    root = Path(args.root) if getattr(args, "root", None) else output.parent
    if not root.is_dir():
        raise DiffffdError(f"--root {root}: no such folder.")
    recovery, found = recovery_files(output)
    for p in found:
        print(
            f"diffffd edit: unsaved work from an earlier session is in {p}; the page offers "
            "to restore it (or discard it).",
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
        doc,
        output=output,
        recovery=recovery,
        recovery_found=found,
        allowed_hosts=allowed,
        root=root,
    )
    h, w = doc.image.shape[:2]
    if app.working_size != (w, h):
        print(
            f"diffffd edit: the page shows a {app.working_size[0]}x{app.working_size[1]} copy "
            f"of the {w}x{h} picture (export and fit use the full picture).",
            file=sys.stderr,
        )
    return app


def run_edit(args) -> int:
    check_edit_paths(args)  # before the server (and JAX) is imported
    from diffffd._editor.server import serve

    app = build_app(args)
    serve(app, host=args.host, port=args.port, open_browser=not args.no_browser)
    doc = app.document
    if doc.dirty and doc.state.mesh is not None:
        print(f"diffffd edit: stopped; unsaved work is kept in {app.recovery}.", file=sys.stderr)
    else:
        print("diffffd edit: stopped.", file=sys.stderr)
    return 0
