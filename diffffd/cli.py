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


# --- mesh, show (diffffd.authoring, diffffd.io.meshfile, diffffd.plot) ------------------------


def _polyline_arg(text: str):
    """``x0,y0,x1,y1[,...]`` -> ``[(x0, y0), (x1, y1), ...]`` (argparse type)."""
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers x0,y0,x1,y1[,...]; got {text!r}"
        ) from None
    if len(vals) < 4 or len(vals) % 2:
        raise argparse.ArgumentTypeError(
            f"a cut needs an even number (>= 4) of coordinates x0,y0,x1,y1[,...]; got {text!r}"
        )
    return [(vals[i], vals[i + 1]) for i in range(0, len(vals), 2)]


def _read_image_file(path: str):
    from diffffd.io.images import read_image

    return read_image(path)


def _add_mesh(sub):
    p = sub.add_parser(
        "mesh",
        help="build a control mesh for the object in an image",
        description=(
            "Build a control mesh covering the object of IMAGE (its alpha channel, or a "
            "threshold on its gray level), pin its border, and write it as a diffffd-mesh "
            "JSON file. Prints the control point and triangle counts and how far the limit "
            "border strays from the object's outline."
        ),
    )
    p.add_argument("image", metavar="IMAGE", help="image file (PNG with alpha, or any image)")
    p.add_argument("-o", "--output", required=True, metavar="MESH.json", help="mesh file to write")
    p.add_argument("--points", type=int, default=500, metavar="N", help="about N control points")
    p.add_argument(
        "--pin-border",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="tag border vertices interpolating (default) or fit the border instead",
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=None,
        metavar="T",
        help="threshold in [0, 1] on alpha (default 0.5) or gray level (default: Otsu)",
    )
    p.add_argument("--dark", action="store_true", help="the object is darker than the background")
    p.add_argument(
        "--cut",
        type=_polyline_arg,
        action="append",
        default=[],
        metavar="x0,y0,x1,y1[,...]",
        help="cut a slit along this polyline (pixels); repeat for several cuts",
    )
    p.add_argument("--levels", type=int, default=3, metavar="L", help="subdivision levels (3)")
    p.add_argument("--smooth", type=float, default=None, metavar="PX", help="mask smoothing (px)")
    p.add_argument("--seed", type=int, default=0, help="seed of the interior point jitter")
    p.add_argument(
        "--overlay", metavar="PNG", default=None, help="also draw the mesh over the image"
    )
    return p


def _run_mesh(args) -> int:
    from diffffd.authoring import mesh_from_image
    from diffffd.io.meshfile import save_mesh

    image = _read_image_file(args.image)
    mesh, report = mesh_from_image(
        image,
        n_points=args.points,
        threshold=args.threshold,
        dark=args.dark,
        pin_border=args.pin_border,
        cuts=args.cut,
        levels=args.levels,
        smooth=args.smooth,
        seed=args.seed,
    )
    save_mesh(args.output, mesh)
    print(report.summary())
    print(f"wrote {args.output}")
    if args.overlay:
        from diffffd.io.figures import save_figure
        from diffffd.plot import mesh_overlay_figure
        from diffffd.surface import Surface

        fig = mesh_overlay_figure(mesh, image=image, surface=Surface(mesh, levels=args.levels))
        save_figure(fig, args.overlay)
        print(f"wrote {args.overlay}")
    return 0


def _add_show(sub):
    p = sub.add_parser(
        "show",
        help="draw a mesh (or scene) over its image",
        description=(
            "Draw the control mesh of MESH (a diffffd-mesh or diffffd-scene file), its limit "
            "border, ghost points and interpolating vertices over an image, to a PNG/PDF/SVG."
        ),
    )
    p.add_argument("mesh", metavar="MESH", help="mesh or scene file (JSON)")
    p.add_argument("-o", "--output", required=True, metavar="OVERLAY.png", help="figure to write")
    p.add_argument("--image", default=None, help="image to draw under (default: the scene's)")
    p.add_argument("--levels", type=int, default=None, metavar="L", help="levels (scene's or 3)")
    p.add_argument("--indices", action="store_true", help="label control points with indices")
    p.add_argument("--no-ghosts", action="store_true", help="do not draw ghost points")
    p.add_argument("--width", type=float, default=6.0, help="figure width in inches (6)")
    p.add_argument("--dpi", type=float, default=150.0, help="figure resolution (150)")
    return p


def _run_show(args) -> int:
    from diffffd.io.figures import save_figure
    from diffffd.io.meshfile import load_scene_or_mesh
    from diffffd.plot import mesh_overlay_figure
    from diffffd.surface import Surface

    scene = load_scene_or_mesh(args.mesh)
    image_path = args.image if args.image is not None else scene.image
    image = None if image_path is None else _read_image_file(str(image_path))
    levels = scene.levels if args.levels is None else args.levels
    status = 0
    try:
        surface = Surface(scene.mesh, levels=levels)
    except DiffffdError as exc:
        print(
            f"diffffd show: warning: no limit surface ({exc}); drawing the control mesh only.",
            file=sys.stderr,
        )
        surface, status = None, 1
    fig = mesh_overlay_figure(
        scene.mesh,
        image=image,
        surface=surface,
        width=args.width,
        dpi=args.dpi,
        show_indices=args.indices,
        show_ghosts=not args.no_ghosts,
    )
    save_figure(fig, args.output)
    print(f"wrote {args.output}")
    return status


_COMMANDS.append(("mesh", _add_mesh, _run_mesh))
_COMMANDS.append(("show", _add_show, _run_show))

# --- animate (diffffd.animate, diffffd.io.animation) -----------------------------------------


def _add_animate(sub):
    p = sub.add_parser(
        "animate",
        help="render a scene's keyframed poses as GIF, MP4 or PNG frames",
        description=(
            "Interpolate the poses of SCENE (a diffffd-scene file with times) as keyframes and "
            "render its image deformed through them, FPS frames per second from the first key "
            "to the last (or for --duration seconds), to a .gif, a .mp4 or a folder of PNG "
            "frames. Frames are kept as PNGs with a manifest while rendering, so an "
            "interrupted render continues with --resume."
        ),
    )
    p.add_argument("scene", metavar="SCENE", help="scene file (JSON) with an image and poses")
    p.add_argument(
        "-o", "--output", required=True, metavar="OUT", help="out.gif, out.mp4 or outdir/"
    )
    p.add_argument("--fps", type=float, default=24.0, help="frames per second (24)")
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="seconds to render from the first key (default: to the last key); poses without "
        "times are spread evenly over it (default 1 s apart)",
    )
    p.add_argument(
        "--method", choices=("cubic", "linear"), default="cubic", help="interpolation (cubic)"
    )
    p.add_argument("--resume", action="store_true", help="reuse frames of an interrupted render")
    p.add_argument("--antialias", action="store_true", help="antialias edges (3 x 3 supersampling)")
    p.add_argument("--batch-size", type=int, default=8, metavar="N", help="frames per batch (8)")
    p.add_argument(
        "--frames-dir", default=None, metavar="DIR", help="PNG frames folder (OUT.frames)"
    )
    p.add_argument("--keep-frames", action="store_true", help="keep the PNG frames of a GIF/MP4")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _run_animate(args) -> int:
    from diffffd.animate import frame_times, keyframes_from_scene
    from diffffd.errors import FileFormatError
    from diffffd.io.animation import write_animation
    from diffffd.io.images import read_image
    from diffffd.io.meshfile import load_scene
    from diffffd.surface import Surface

    scene = load_scene(args.scene)
    if scene.image is None:
        raise FileFormatError(f"{args.scene}: $.image: the scene names no image to animate.")
    if args.duration is not None and not args.duration >= 0:
        raise DiffffdError(f"--duration must be >= 0 seconds; got {args.duration}.")
    spacing = 1.0
    if args.duration is not None and len(scene.poses) > 1:
        spacing = args.duration / (len(scene.poses) - 1)
    keys = keyframes_from_scene(scene, method=args.method, spacing=spacing or None)
    duration = keys.duration if args.duration is None else args.duration
    poses = keys.sample(frame_times(duration, args.fps, start=float(keys.times[0])))
    image = read_image(scene.image)
    surface = Surface(scene.mesh, levels=scene.levels)
    result = write_animation(
        args.output,
        surface,
        image,
        poses,
        fps=args.fps,
        antialias=args.antialias,
        batch_size=args.batch_size,
        resume=args.resume,
        frames_dir=args.frames_dir,
        keep_frames=args.keep_frames,
        progress=not args.no_progress,
    )
    print(
        f"wrote {result.path}: {result.n_frames} frames at {args.fps:g} fps "
        f"({result.rendered} rendered, {result.reused} reused)"
    )
    return 0


_COMMANDS.append(("animate", _add_animate, _run_animate))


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
