"""Command-line interface: ``diffffd SUBCOMMAND ...``.

Exit codes: 0 success, 1 the job ran but did not succeed (e.g. a fit whose solver
failed), 2 bad input (any :class:`diffffd._errors.DiffffdError`, bad arguments, an output
that cannot be written, an operating-system error while writing), 130 interrupted (Ctrl-C,
SIGINT), 143 terminated (SIGTERM). Every failure is one line on stderr, never a traceback.
Only this module (and :mod:`diffffd._io`) touches argv, stdout and exit codes.

Each subcommand is a pair ``_add_NAME(subparsers)`` / ``_run_NAME(args) -> int``
registered in ``_COMMANDS``. A run function checks its options and outputs, then calls one
library function and reports. This module imports nothing heavy at import time (no JAX, no
NumPy), so ``diffffd --help`` and argument errors are instant: library modules are imported
inside the run functions.
"""

from __future__ import annotations

import argparse
import contextlib
import sys

from diffffd._errors import DiffffdError

# --- subcommands -----------------------------------------------------------------------------
# (each section below is owned by the module it drives; keep them independent)

_COMMANDS: list = []  # (name, add_parser, run)


# --- option types shared by the sections below (argparse only; checked before any work) -------

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".gif", ".webp")
_FIGURE_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg")


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer; got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer; got {text!r}")
    return v


def _levels_arg(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = -1
    if not 0 <= v <= 8:
        raise argparse.ArgumentTypeError(f"expected an integer in [0, 8]; got {text!r}")
    return v


def _number_arg(low: float, high: float, *, low_open: bool = True):
    """argparse type: a finite number in ``(low, high]`` (or ``[low, high]``)."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            v = float("nan")
        ok = (v > low if low_open else v >= low) and v <= high
        if not ok:  # also NaN
            lo = "(" if low_open else "["
            raise argparse.ArgumentTypeError(
                f"expected a number in {lo}{low:g}, {high:g}]; got {text!r}"
            )
        return v

    return parse


def _scale_arg(text: str) -> float | str:
    """``--penalty-scale``: a positive number, or ``auto``."""
    return "auto" if text.strip().lower() == "auto" else _number_arg(0.0, float("inf"))(text)


def _antialias_arg(text: str) -> int:
    """``--antialias K``: K x K samples per pixel, 1 to 16 (0 and 1 are off)."""
    try:
        v = int(text)
    except ValueError:
        v = -1
    if not 0 <= v <= 16:
        raise argparse.ArgumentTypeError(
            f"expected a sample count per axis in [0, 16] (0 or 1: off, 3: 3 x 3); got {text!r}"
        )
    return max(v, 1)


def _add_antialias(p, *, default: int | None = 1) -> None:
    """The one meaning of ``--antialias K`` in every command: ``K x K`` samples per pixel
    (a value is always required, so the option never swallows a file name)."""
    p.add_argument(
        "--antialias",
        type=_antialias_arg,
        default=default,
        metavar="K",
        help="K x K supersampling per pixel (3 is smooth; 0 or 1: off)"
        + (" (default: the scene's, else off)" if default is None else " (off)"),
    )


def _background_arg(text: str):
    """``--background``: one value or comma-separated channel values in [0, 1], or 'source'."""
    if text == "source":
        return "source"
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if not vals or len(vals) > 4 or not all(0.0 <= v <= 1.0 for v in vals):
        raise argparse.ArgumentTypeError(
            "expected one value or 1 to 4 comma-separated channel values in [0, 1] (e.g. 0.5 or "
            f"1,1,1), or 'source' (the source image as backdrop); got {text!r}"
        )
    return vals[0] if len(vals) == 1 else vals


def _add_background(p, *, default) -> None:
    p.add_argument(
        "--background",
        type=_background_arg,
        default=default,
        metavar="C",
        help="background: one value, comma-separated channel values in [0, 1], or 'source' "
        "(the source image as backdrop)"
        + (" (default: the scene's, else 0)" if default is None else f" ({default})"),
    )


@contextlib.contextmanager
def _fold_warnings(name: str):
    """Print each :class:`~diffffd.FoldWarning` raised inside as one ``warning:`` line."""
    import warnings

    from diffffd._errors import FoldWarning

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", FoldWarning)
        yield
    for w in caught:
        if issubclass(w.category, FoldWarning):
            print(f"diffffd {name}: warning: {w.message}", file=sys.stderr)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)


def _check_output(path: str, *, suffixes=None, what: str, option: str = "-o", folder=False):
    from diffffd._atomic import check_output

    return check_output(path, suffixes=suffixes, what=what, option=option, folder=folder)


def _set_interrupt_hint(args, text: str) -> None:
    """What to print after 'interrupted' (e.g. how to resume)."""
    args._interrupt_hint = text


# --- mesh, show (diffffd._authoring, diffffd._io.meshfile, diffffd._plot) ------------------------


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
    if not all(abs(v) < float("inf") for v in vals):
        raise argparse.ArgumentTypeError(f"a cut needs finite coordinates; got {text!r}")
    return [(vals[i], vals[i + 1]) for i in range(0, len(vals), 2)]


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
    p.add_argument(
        "--points", type=_positive_int, default=500, metavar="N", help="about N control points"
    )
    p.add_argument(
        "--pin-border",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="tag border vertices interpolating (default) or fit the border instead",
    )
    p.add_argument(
        "--threshold",
        type=_number_arg(0.0, 1.0, low_open=False),
        default=None,
        metavar="T",
        help="threshold in [0, 1] on alpha (default 0.5) or gray level (default: Otsu)",
    )
    p.add_argument("--dark", action="store_true", help="the object is darker than the background")
    what = p.add_mutually_exclusive_group()
    what.add_argument(
        "--whole",
        dest="whole",
        action="store_const",
        const=True,
        default=None,
        help="mesh the whole picture, its frame pinned (default for photographs: pictures "
        "without alpha whose background is not plain)",
    )
    what.add_argument(
        "--object",
        dest="whole",
        action="store_const",
        const=False,
        help="mesh the object's cut-out (default for pictures with alpha or a plain "
        "background, and with --threshold or --dark)",
    )
    p.add_argument(
        "--cut",
        type=_polyline_arg,
        action="append",
        default=[],
        metavar="x0,y0,x1,y1[,...]",
        help="cut a slit along this polyline (pixels); repeat for several cuts",
    )
    p.add_argument(
        "--levels", type=_levels_arg, default=3, metavar="L", help="subdivision levels (3)"
    )
    p.add_argument(
        "--smooth",
        type=_number_arg(0.0, 1e4, low_open=False),
        default=None,
        metavar="PX",
        help="mask smoothing (px)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the interior point jitter")
    p.add_argument(
        "--overlay", metavar="PNG", default=None, help="also draw the mesh over the image"
    )
    return p


def _run_mesh(args) -> int:
    _check_output(args.output, suffixes=(".json",), what="a mesh file (JSON)")
    if args.overlay:
        _check_output(args.overlay, suffixes=_FIGURE_SUFFIXES, what="a figure", option="--overlay")
    from diffffd._authoring import OutlineOptions
    from diffffd._commands.mesh import write_mesh_from_image

    outline = OutlineOptions(threshold=args.threshold, dark=args.dark, smooth=args.smooth)
    _, report = write_mesh_from_image(
        args.image,
        args.output,
        overlay=args.overlay,
        n_points=args.points,
        outline=outline,
        pin_border=args.pin_border,
        cuts=args.cut,
        levels=args.levels,
        seed=args.seed,
        whole=args.whole,
    )
    print(report.summary())
    print(f"wrote {args.output}")
    if args.overlay:
        print(f"wrote {args.overlay}")
    return 0


def _add_show(sub):
    p = sub.add_parser(
        "show",
        help="draw a mesh (or a scene's pose) over its image",
        description=(
            "Draw the control mesh of MESH (a diffffd-mesh or diffffd-scene file), its limit "
            "border, ghost points and interpolating vertices over an image, to a PNG/PDF/SVG. "
            "With --pose I, draw the scene's pose I (its control points, over the image "
            "rendered in that pose)."
        ),
    )
    p.add_argument("mesh", metavar="MESH", help="mesh or scene file (JSON)")
    p.add_argument("-o", "--output", required=True, metavar="OVERLAY.png", help="figure to write")
    p.add_argument("--image", default=None, help="image to draw under (default: the scene's)")
    p.add_argument("--pose", type=int, default=None, metavar="I", help="draw the scene's pose I")
    p.add_argument(
        "--levels", type=_levels_arg, default=None, metavar="L", help="levels (scene's or 3)"
    )
    p.add_argument("--indices", action="store_true", help="label control points with indices")
    p.add_argument("--no-ghosts", action="store_true", help="do not draw ghost points")
    p.add_argument(
        "--width", type=_number_arg(0.0, 100.0), default=6.0, help="figure width in inches (6)"
    )
    p.add_argument(
        "--dpi", type=_number_arg(0.0, 1200.0), default=150.0, help="figure resolution (150)"
    )
    return p


def _run_show(args) -> int:
    _check_output(args.output, suffixes=_FIGURE_SUFFIXES, what="a figure")
    from diffffd._commands.show import write_overlay
    from diffffd._plot import OverlayStyle

    style = OverlayStyle(show_indices=args.indices, show_ghosts=not args.no_ghosts)
    with _fold_warnings("show"):
        warning = write_overlay(
            args.mesh,
            args.output,
            image=args.image,
            pose=args.pose,
            levels=args.levels,
            width=args.width,
            dpi=args.dpi,
            style=style,
        )
    if warning:
        print(f"diffffd show: warning: {warning}", file=sys.stderr)
    print(f"wrote {args.output}")
    return 1 if warning else 0


_COMMANDS.append(("mesh", _add_mesh, _run_mesh))
_COMMANDS.append(("show", _add_show, _run_show))

# --- animate (diffffd._animate, diffffd._io.film) -----------------------------------------


def _animation_output(path: str, frames_dir: str | None):
    """Check an animation output (and its frames folder) before any work; its kind."""
    import os
    from pathlib import Path

    from diffffd._errors import OutputError

    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in (".gif", ".mp4"):
        _check_output(path, suffixes=(suffix,), what=f"a {suffix} animation")
        frames = Path(frames_dir) if frames_dir else p.with_name(p.name + ".frames")
        _check_output(str(frames), folder=True, what="the PNG frames folder", option="--frames-dir")
        return suffix[1:], frames
    if path.endswith(("/", os.sep)) or p.is_dir() or suffix == "":
        _check_output(path, folder=True, what="a folder of PNG frames")
        return "png", p
    raise OutputError(
        f"-o {path}: the suffix {p.suffix!r} is not an animation format; use a .gif or .mp4 "
        "file, or a folder (ending in '/') for PNG frames."
    )


def _add_animate(sub):
    p = sub.add_parser(
        "animate",
        help="render a scene's keyframed poses as GIF, MP4 or PNG frames",
        description=(
            "Interpolate the poses of SCENE (a diffffd-scene file with times) as keyframes and "
            "render its image deformed through them, as the scene's playback says (frame rate, "
            "frame count or duration, background, antialiasing; version 1.1 scenes record it, "
            "e.g. the demo's) or as the options below override, to a .gif, a .mp4 or a folder "
            "of PNG frames. Frames are kept as PNGs with a manifest while rendering, so an "
            "interrupted render continues with --resume."
        ),
    )
    p.add_argument(
        "scene", metavar="SCENE", nargs="?", help="scene file (JSON) with an image and poses"
    )
    p.add_argument(
        "-o",
        "--output",
        metavar="OUT",
        help="out.gif, out.mp4 or outdir/ (required without --batch)",
    )
    p.add_argument(
        "--fps",
        type=_number_arg(0.0, 1000.0),
        default=None,
        help="frames per second (default: the scene's, else 24); the film keeps its length "
        "(a recorded frame count is rescaled)",
    )
    p.add_argument(
        "--frames",
        type=_positive_int,
        default=None,
        metavar="N",
        help="number of frames, 1/fps apart from the first key (default: the scene's)",
    )
    p.add_argument(
        "--duration",
        type=_number_arg(0.0, 1e7, low_open=False),
        default=None,
        metavar="S",
        help="seconds to render from the first key (default: the scene's, else to the last "
        "key); poses without times are spread evenly over it (default 1 s apart)",
    )
    p.add_argument(
        "--method",
        choices=("cubic", "linear"),
        default=None,
        help="interpolation after every pose that names none (a pose's own method wins; "
        "default: the scene's playback, else cubic)",
    )
    _add_background(p, default=None)
    _add_antialias(p, default=None)
    p.add_argument("--resume", action="store_true", help="reuse frames of an interrupted render")
    p.add_argument(
        "--image", default=None, metavar="IMAGE", help="render this picture on the mesh instead"
    )
    p.add_argument(
        "--batch-size", type=_positive_int, default=8, metavar="N", help="frames per batch (8)"
    )
    p.add_argument(
        "--frames-dir", default=None, metavar="DIR", help="PNG frames folder (OUT.frames)"
    )
    p.add_argument("--keep-frames", action="store_true", help="keep the PNG frames of a GIF/MP4")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_batch_options(p, "SCENES.csv", "scene,output[,image]")
    return p


def _run_animate(args) -> int:
    if args.batch:
        return _run_animate_batch(args)
    _require_single(args, (("SCENE", "scene"), ("-o", "output")))
    kind, frames = _animation_output(args.output, args.frames_dir)
    from diffffd._animate import RenderSettings
    from diffffd._commands.film import (
        film_keyframes,
        keys_past_film,
        playback_with,
        write_scene_animation,
    )
    from diffffd._io.film import FilmOptions
    from diffffd._io.meshfile import load_scene
    from diffffd._io.puppetfile import is_puppet_file, load_puppet

    scene = load_puppet(args.scene) if is_puppet_file(args.scene) else load_scene(args.scene)
    changes = {k: v for k in _PLAYBACK_OPTIONS if (v := getattr(args, k)) is not None}
    playback = playback_with(scene, **changes)
    poses = getattr(scene, "poses", None)  # (a puppet keys its parts)
    note = keys_past_film(film_keyframes(scene, playback), playback) if poses else None
    _set_interrupt_hint(
        args,
        f"the finished frames are kept in {frames}; run the same command with --resume to "
        "continue.",
    )
    picture = {"image": args.image}
    if not hasattr(scene, "mesh"):  # a puppet (scene format 2.0): its parts hold their pictures
        from diffffd._commands.puppet import write_puppet_animation as write_scene_animation

        if args.image is not None:
            raise DiffffdError(
                f"{args.scene} is a puppet scene (format 2.0): its parts name their own "
                "pictures; drop --image."
            )
        picture = {}
    result = write_scene_animation(
        args.output,
        scene,
        **picture,
        playback=playback,
        render=RenderSettings(batch_size=args.batch_size),
        film=FilmOptions(
            resume=args.resume, frames_dir=args.frames_dir, keep_frames=args.keep_frames
        ),
        progress=not args.no_progress,
    )
    print(
        f"wrote {result.path}: {result.n_frames} frames at {playback.fps:g} fps "
        f"({result.rendered} rendered, {result.reused} reused)"
    )
    if result.padded is not None:
        print(
            f"note: the MP4 is {result.padded[1]} x {result.padded[0]} pixels: H.264 needs even "
            "sizes, so the odd frame size was padded with the background."
        )
    if note:
        print(f"note: {note}")
    return 0


# The `animate` options that override a field of the scene's playback (None: not given).
_PLAYBACK_OPTIONS = ("fps", "frames", "duration", "method", "background", "antialias")


_COMMANDS.append(("animate", _add_animate, _run_animate))


# --- export (diffffd._commands.export, diffffd._io.gltf) ---------------------------------------


def _add_export(sub):
    p = sub.add_parser(
        "export",
        help="bake a scene's film into a glTF 2.0 file (.glb) that engines play",
        description=(
            "Play the poses of SCENE as `diffffd animate` does (the scene's playback, or the "
            "options below) and write the textured finest mesh with every frame as a morph "
            "target and a weights animation, as a glTF 2.0 binary file (.glb): three.js, "
            "Blender and game engines play it."
        ),
    )
    p.add_argument("scene", metavar="SCENE", help="scene file (JSON) with an image and poses")
    p.add_argument("-o", "--output", required=True, metavar="OUT.glb", help="the .glb file")
    p.add_argument(
        "--fps", type=_number_arg(0.0, 1000.0), default=None, help="frames per second (scene's)"
    )
    p.add_argument("--frames", type=_positive_int, default=None, metavar="N", help="frame count")
    p.add_argument(
        "--duration",
        type=_number_arg(0.0, 1e7, low_open=False),
        default=None,
        metavar="S",
        help="seconds from the first key (default: the scene's, else to the last key)",
    )
    return p


def _run_export(args) -> int:
    _check_output(args.output, suffixes=(".glb",), what="a glTF binary file")
    from diffffd._commands.export import write_scene_gltf
    from diffffd._commands.film import film_keyframes, keys_past_film, playback_with
    from diffffd._io.meshfile import load_scene

    scene = load_scene(args.scene)
    changes = {k: v for k in ("fps", "frames", "duration") if (v := getattr(args, k)) is not None}
    playback = playback_with(scene, **changes)
    poses = getattr(scene, "poses", None)  # (a puppet keys its parts)
    note = keys_past_film(film_keyframes(scene, playback), playback) if poses else None
    result = write_scene_gltf(args.output, scene, playback=playback)
    print(
        f"wrote {result.path}: {result.n_frames} frames at {playback.fps:g} fps as morph "
        f"targets of {result.n_vertices} vertices"
    )
    if note:
        print(f"note: {note}")
    return 0


_COMMANDS.append(("export", _add_export, _run_export))


# --- render (diffffd._render) -----------------------------------------------------------------


def _add_render(sub):
    p = sub.add_parser(
        "render",
        help="render a mesh or scene pose as an image",
        description=(
            "Deform the image of MESH_OR_SCENE (a diffffd-scene file, or a diffffd-mesh file with "
            "--image) to one of its poses and write the picture. Without poses, the rest pose "
            "is rendered (which reproduces the image inside the object)."
        ),
    )
    p.add_argument("scene", metavar="MESH_OR_SCENE", help="scene or mesh file (JSON)")
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="output image (.png, ...)")
    p.add_argument("--image", default=None, help="source image (default: the scene's)")
    p.add_argument("--pose", type=int, default=None, metavar="I", help="pose index (default: last)")
    p.add_argument(
        "--levels", type=_levels_arg, default=None, help="subdivision levels (scene's, or 3)"
    )
    _add_antialias(p, default=1)
    _add_background(p, default=None)
    p.add_argument("--bits", type=int, choices=(8, 16), default=8, help="bits per channel (8)")
    p.add_argument(
        "--time",
        type=float,
        default=None,
        metavar="S",
        help="a puppet scene (format 2.0): the time to render (default: its first frame)",
    )
    return p


def _run_render(args) -> int:
    _check_output(args.output, suffixes=_IMAGE_SUFFIXES, what="an image")
    if args.bits == 16 and not args.output.lower().endswith(".png"):
        from diffffd._errors import OutputError

        raise OutputError(f"-o {args.output}: --bits 16 needs a .png output.")
    from diffffd._animate import RenderSettings
    from diffffd._commands.render import write_scene_render
    from diffffd._io.meshfile import load_scene_or_mesh
    from diffffd._io.puppetfile import is_puppet_file, load_puppet

    if is_puppet_file(args.scene):  # a puppet (scene format 2.0): rendered at --time
        from diffffd._commands.puppet import write_puppet_render

        if args.pose is not None or args.image is not None:
            raise DiffffdError(
                f"{args.scene} is a puppet scene (format 2.0): its parts name their own "
                "pictures and it has no pose indices; give --time S instead of --pose/--image."
            )
        settings = RenderSettings(background=args.background, antialias=args.antialias)
        puppet = load_puppet(args.scene)
        if args.levels is not None:
            import dataclasses

            puppet = dataclasses.replace(puppet, levels=args.levels)
        with _fold_warnings("render"):
            write_puppet_render(
                puppet,
                args.output,
                time=args.time,
                render=settings,
                bits=args.bits,
            )
        print(f"wrote {args.output}")
        return 0
    if args.time is not None:
        raise DiffffdError(
            "--time is for puppet scenes (format 2.0); choose a pose of this scene with --pose I."
        )
    scene = load_scene_or_mesh(args.scene)
    try:
        scene.pose(args.pose)  # checks --pose before any work
    except DiffffdError as exc:
        raise type(exc)(f"--pose: {exc}") from None
    with _fold_warnings("render"):
        write_scene_render(
            scene,
            args.output,
            image=args.image,
            pose=args.pose,
            levels=args.levels,
            render=RenderSettings(background=args.background, antialias=args.antialias),
            bits=args.bits,
        )
    print(f"wrote {args.output}")
    return 0


_COMMANDS.append(("render", _add_render, _run_render))


# --- demo (diffffd._demo) ---------------------------------------------------------------------


def _add_demo(sub):
    p = sub.add_parser(
        "demo",
        help="animate the bundled astronaut portrait (the paper's Figure 6)",
        description=(
            "Build a control mesh over the face in scikit-image's astronaut portrait (pinned "
            "border, interpolating points around the eyes and at the nose, a slit between upper "
            "lip and nose), key a few poses with tension and normal changes, and write into "
            "OUTDIR: deformed.png, overlay.png (control mesh at rest and posed), "
            "contact_sheet.png, animation.gif (and .mp4 with --mp4), and scene.json + "
            "astronaut.png: `diffffd animate OUTDIR/scene.json -o replay.gif` replays the "
            "animation frame for frame. All files or none are written."
        ),
    )
    p.add_argument("-o", "--outdir", default="diffffd-demo", help="output folder (diffffd-demo)")
    p.add_argument("--levels", type=_levels_arg, default=3, help="subdivision levels (3)")
    p.add_argument(
        "--fps", type=_number_arg(0.0, 1000.0), default=12.0, help="frames per second (12)"
    )
    p.add_argument(
        "--duration", type=_number_arg(0.0, 3600.0), default=4.0, help="seconds of animation (4)"
    )
    p.add_argument("--mp4", action="store_true", help="also write animation.mp4")
    p.add_argument("--no-animation", action="store_true", help="only the still pictures")
    _add_antialias(p, default=1)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--puppet",
        action="store_true",
        help="the layered demo instead: character.ora, puppet.json (scene 2.0), puppet.gif",
    )
    return p


def _run_demo(args) -> int:
    from diffffd._demo import check_demo_options, write_demo

    check_demo_options(
        levels=args.levels, fps=args.fps, duration=args.duration, antialias=args.antialias
    )
    _check_output(args.outdir, folder=True, what="the demo's files")
    if args.puppet:
        from diffffd._commands.puppet_demo import write_puppet_demo

        for path in write_puppet_demo(
            args.outdir,
            levels=args.levels,
            fps=args.fps,
            duration=args.duration,
            progress=not args.no_progress,
        ):
            print(f"wrote {path}")
        return 0
    written, surface = write_demo(
        args.outdir,
        levels=args.levels,
        fps=args.fps,
        duration=args.duration,
        animation=not args.no_animation,
        mp4=args.mp4,
        antialias=args.antialias,
        progress=not args.no_progress,
    )
    print(f"diffffd demo: {surface}")
    for path in written:
        print(f"wrote {path}")
    return 0


_COMMANDS.append(("demo", _add_demo, _run_demo))


# --- fit (diffffd._fit, diffffd._io.meshfile, diffffd._io.images) -------------------------------


def _add_fit(sub):
    p = sub.add_parser(
        "fit",
        help="fit a control mesh so that a source image, deformed, matches a target image",
        description=(
            "Register SOURCE onto TARGET by deforming the control mesh of MESH (a diffffd mesh "
            "or scene file whose rest pose lives in SOURCE), coarse to fine over an image "
            "pyramid, optionally with landmark pairs. Writes the fitted scene OUT (the rest mesh, "
            "SOURCE as its image, and two poses: the rest pose at time 0 and the fitted pose at "
            "time 1, with the fit report in metadata), the warped source OUT_STEM.warped.png "
            "(push render of the fitted pose, on the target's grid) and the absolute difference "
            "to the target OUT_STEM.diff.png (amplified x4, clipped at 1). Exit code 1 if the solver did not succeed (the "
            "files are still written), 2 on bad input."
        ),
    )
    p.add_argument(
        "--mesh",
        metavar="MESH",
        help="mesh or scene file (JSON); without it, diffffd.register makes the mesh (a grid "
        "over SOURCE, slit along motion boundaries, refined where the residual stays high)",
    )
    p.add_argument(
        "--spacing", type=_number_arg(2.0, 1e6), default=None, metavar="PX",
        help="without --mesh: control point spacing in px (default: from the image size)",
    )  # fmt: skip
    p.add_argument(
        "--initial", choices=("auto", "dis", "search", "none"), default="auto",
        help="without --mesh: the fast initial estimate (auto: OpenCV DIS if installed, else "
        "diffffd's own coarse-to-fine search)",
    )  # fmt: skip
    p.add_argument(
        "--source", metavar="A.png", help="source image (rest pose) (required without --batch)"
    )
    p.add_argument("--target", metavar="B.png", help="target image (required without --batch)")
    p.add_argument(
        "--landmarks",
        metavar="PAIRS.csv",
        help="optional landmark pairs, one per line: source_x,source_y,target_x,target_y "
        "(pixels; a header line is allowed)",
    )
    p.add_argument(
        "--levels", type=_positive_int, default=3, metavar="L", help="pyramid levels (3)"
    )
    p.add_argument(
        "--subdiv",
        type=_levels_arg,
        default=None,
        metavar="S",
        help="subdivision levels (default: the scene's, 3 for a mesh file)",
    )
    p.add_argument("--solver", choices=("lm", "gn", "bfgs"), default="lm", help="solver (lm)")
    p.add_argument(
        "--max-steps",
        type=_positive_int,
        default=None,
        metavar="N",
        help="steps per level (100 for lm/gn, 30 for bfgs)",
    )
    weight = _number_arg(0.0, float("inf"), low_open=False)
    p.add_argument("--smoothness", type=weight, default=1e-4, help="smoothness weight (1e-4)")
    p.add_argument("--rigidity", type=weight, default=0.0, help="as-rigid-as-possible weight (0)")
    p.add_argument("--foldover", type=weight, default=1e-3, help="fold-over barrier weight (1e-3)")
    p.add_argument(
        "--landmark-weight", type=weight, default=1e-3, help="landmark term weight (1e-3)"
    )
    p.add_argument(
        "--penalty",
        choices=("l2", "charbonnier", "huber", "cauchy"),
        default="l2",
        help="photometric penalty: l2, or robust charbonnier/huber (convex) or cauchy "
        "(redescending: occluders pull least) for occlusions (l2)",
    )
    p.add_argument(
        "--penalty-scale",
        type=_scale_arg,
        default=0.05,
        metavar="S",
        help="the robust penalty's scale (an intensity: where it leaves the quadratic), or "
        "'auto': four robust standard deviations of the residuals, per pyramid level (0.05)",
    )
    p.add_argument("--fit-tension", action="store_true", help="also fit tensions")
    p.add_argument("--fit-normal", action="store_true", help="also fit normals")
    p.add_argument(
        "--part", action="append", metavar="NAME",
        help="a puppet scene (format 2.0) as MESH: fit this part's pose (repeat for more; "
        "default: every part); a puppet needs no --source (its parts hold their pictures)",
    )  # fmt: skip
    p.add_argument(
        "--time", type=float, default=None, metavar="S",
        help="a puppet scene as MESH: the time whose pose is fitted and keyed (default: its "
        "first frame)",
    )  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--no-compile-cache",
        action="store_true",
        help="do not use the persistent compilation cache (as DIFFFFD_NO_COMPILE_CACHE=1)",
    )
    p.add_argument(
        "--field",
        metavar="FIELD.npz",
        help="also write the dense displacement field (both directions) as .npz",
    )
    p.add_argument(
        "-o", "--output", metavar="OUT", help="fitted scene (.json) (required without --batch)"
    )
    _add_batch_options(p, "PAIRS.csv", "source,target,output[,mesh][,landmarks]")
    return p


def _check_fit_outputs(args) -> None:
    """Every output path of ``fit``, checked before any work (a bad path must not cost a fit)."""
    from diffffd._commands.fit import fit_output_paths

    _, *pictures = fit_output_paths(args.output)
    _check_output(args.output, suffixes=(".json",), what="the fitted scene (JSON)")
    for extra in pictures:
        _check_output(str(extra), suffixes=(".png",), what="an image", option="-o (derived)")
    if args.field:
        what = "the displacement field"
        _check_output(args.field, suffixes=(".npz",), what=what, option="--field")


def _run_fit(args) -> int:
    if args.no_compile_cache:
        import os

        from diffffd._cache import configure

        os.environ["DIFFFFD_NO_COMPILE_CACHE"] = "1"
        configure()
    if args.batch:
        return _run_fit_batch(args)
    if _fit_puppet_wanted(args):
        return _run_fit_puppet(args)
    single = (("--source", "source"), ("--target", "target"), ("-o", "output"))
    _require_single(args, single)
    _check_fit_outputs(args)
    import dataclasses
    import warnings

    from diffffd._commands.fit import FitSettings, fit_scene, read_landmark_pairs, write_fit
    from diffffd._errors import FitWarning
    from diffffd._io.meshfile import load_scene_or_mesh

    if args.mesh is None:
        return _run_register(args)
    scene = load_scene_or_mesh(args.mesh)
    fields = dataclasses.fields(FitSettings)
    settings = FitSettings(**{f.name: getattr(args, f.name) for f in fields})
    landmarks = read_landmark_pairs(args.landmarks) if args.landmarks else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FitWarning)  # printed below from result.warnings
        result = fit_scene(
            scene, args.source, args.target, landmarks=landmarks, settings=settings,
            levels=args.subdiv, progress=not args.no_progress,
        )  # fmt: skip
    written = write_fit(
        args.output, scene, result, source=args.source, target=args.target, field=args.field,
        settings=settings,
    )  # fmt: skip
    print(f"wrote {', '.join(map(str, written))}")
    print(result.summary())
    if not result.success:
        print(f"diffffd fit: the fit did not succeed: {result.message}", file=sys.stderr)
        return 1
    return 0


def _fit_puppet_wanted(args) -> bool:
    """Whether ``fit``'s MESH is a puppet scene (format 2.0); --part/--time need one."""
    from diffffd._errors import FitError
    from diffffd._io.puppetfile import is_puppet_file

    if args.mesh is not None and is_puppet_file(args.mesh):
        return True
    if args.part or args.time is not None:
        raise FitError("--part and --time are for a puppet scene (format 2.0) given as --mesh.")
    return False


def _run_fit_puppet(args) -> int:
    """``diffffd fit --mesh PUPPET.json --target B.png -o OUT.json [--part NAME] [--time S]``."""
    from diffffd._commands.puppet import write_puppet_fit
    from diffffd._errors import FitError
    from diffffd._io.puppetfile import load_puppet
    from diffffd._puppet_fit import PuppetFitSettings

    _require_single(args, (("--target", "target"), ("-o", "output")))
    for flag, name in (("--source", "source"), ("--landmarks", "landmarks"), ("--field", "field")):
        if getattr(args, name) is not None:
            raise FitError(
                f"{flag} is not for a puppet scene: its parts hold their pictures; fit against "
                "--target alone."
            )
    _check_fit_outputs(args)
    puppet = load_puppet(args.mesh)
    if args.subdiv is not None:
        import dataclasses

        puppet = dataclasses.replace(puppet, levels=args.subdiv)
    settings = PuppetFitSettings(max_steps=args.max_steps or 40, smoothness=args.smoothness)
    result, written = write_puppet_fit(
        args.output, puppet, args.target, parts=args.part, time=args.time, settings=settings
    )
    print(f"wrote {', '.join(map(str, written))}")
    print(f"fit of {', '.join(args.part or puppet.names)} at {result.time:g} s: {result.message}")
    if not result.success:
        print(f"diffffd fit: the fit did not succeed: {result.message}", file=sys.stderr)
        return 1
    return 0


def _run_register(args) -> int:
    """``diffffd fit`` without ``--mesh``: :func:`diffffd.register` makes the mesh."""
    import warnings

    from diffffd._commands.fit import register_pictures, write_fit
    from diffffd._errors import FitError, FitWarning
    from diffffd._fit import RegisterSettings

    if args.landmarks:
        raise FitError("--landmarks needs --mesh (register fits images only); add --mesh MESH.")
    keywords = {"initial": args.initial}
    if args.spacing is not None:
        keywords["spacing"] = args.spacing
    if args.subdiv is not None:
        keywords["subdivision"] = args.subdiv
    if args.max_steps is not None:
        keywords["max_steps"] = args.max_steps
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FitWarning)  # printed below from result.warnings
        result = register_pictures(args.source, args.target, settings=RegisterSettings(**keywords))
    written = write_fit(
        args.output, None, result, source=args.source, target=args.target, field=args.field
    )
    print(f"wrote {', '.join(map(str, written))}")
    print(result.summary())
    if not result.success:
        print(f"diffffd fit: the solver did not succeed: {result.message}", file=sys.stderr)
        return 1
    return 0


_COMMANDS.append(("fit", _add_fit, _run_fit))


# --- track (diffffd._commands.track) ------------------------------------------------------------


def _add_track(sub):
    p = sub.add_parser(
        "track",
        help="track a film into an editable, animatable scene",
        description=(
            "Track the control mesh through FILM (a video, an animated GIF or a folder of "
            "numbered pictures): every frame is registered to the reference frame's texture "
            "from a prediction of the frames before, robustly (occluders, brightness changes). "
            "Writes a scene whose keys replay the track within --tolerance pixels at the film's "
            "frame rate (diffffd edit / animate open it) and, as its picture, the reference "
            "frame (OUT_STEM.reference.png). A checkpoint after every frame lets an "
            "interrupted run continue with --resume."
        ),
    )
    p.add_argument(
        "film", metavar="FILM", nargs="?", help="video file, animated .gif or folder of frames"
    )
    p.add_argument(
        "-o", "--output", metavar="SCENE.json", help="scene to write (required without --batch)"
    )
    p.add_argument(
        "--mesh",
        default=None,
        metavar="MESH.json",
        help="mesh on the reference frame (default: one made there, as `diffffd mesh` does)",
    )
    p.add_argument("--reference", type=int, default=0, metavar="I", help="reference frame (0)")
    p.add_argument("--keys", choices=("auto", "all"), default="auto", help="keys to keep (auto)")
    p.add_argument(
        "--tolerance",
        type=_number_arg(0.0, 1e4),
        default=0.25,
        metavar="PX",
        help="largest playback error of --keys auto, pixels (0.25)",
    )
    p.add_argument(
        "--method", choices=("cubic", "linear"), default="cubic", help="key interpolation"
    )
    p.add_argument("--fps", type=_number_arg(0.0, 1000.0), default=None, help="frame rate")
    p.add_argument(
        "--levels", type=_levels_arg, default=2, metavar="L", help="subdivision levels (2)"
    )
    p.add_argument(
        "--points", type=_positive_int, default=200, metavar="N", help="points of a mesh made"
    )
    p.add_argument(
        "--image",
        default=None,
        metavar="IMAGE",
        help="the scene's picture (default: the reference)",
    )
    p.add_argument("--resume", action="store_true", help="continue an interrupted run")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_batch_options(p, "FILMS.csv", "film,output[,mesh][,image]")
    return p


def _track_job(args, mesh):
    from diffffd._commands.track import TrackJob

    return TrackJob(
        mesh=mesh,
        reference=args.reference,
        keys=args.keys,
        tolerance=args.tolerance,
        method=args.method,
        levels=args.levels,
        points=args.points,
        fps=args.fps,
        resume=args.resume,
    )


def _run_track(args) -> int:
    from pathlib import Path

    from diffffd._commands.track import track_output_paths, write_track

    if args.batch:
        return _run_track_batch(args)
    _require_single(args, (("FILM", "film"), ("-o", "output")))

    out, texture, checkpoint = track_output_paths(args.output)
    _check_output(args.output, suffixes=(".json",), what="a scene file (JSON)")
    if args.image is None:
        _check_output(str(texture), suffixes=(".png",), what="the reference frame")
    elif not Path(args.image).is_file():
        raise FileNotFoundError(2, "no such file", args.image)
    _check_output(str(checkpoint), what="the checkpoint")
    if args.mesh is not None and not Path(args.mesh).is_file():
        raise FileNotFoundError(2, "no such file", args.mesh)
    _set_interrupt_hint(
        args,
        f"the frames done are kept in {checkpoint}; run the same command with --resume to "
        "continue.",
    )
    job = _track_job(args, args.mesh)
    result, scene, path = write_track(
        args.film, args.output, job, image=args.image, progress=not args.no_progress
    )
    print(f"{result.message}; {len(scene.poses)} keys of {result.n_frames} frames")
    print(f"wrote {path}" + ("" if args.image else f" and {texture}"))
    if not result.success:
        print(f"diffffd track: some frames failed: {result.message}", file=sys.stderr)
        return 1
    return 0


_COMMANDS.append(("track", _add_track, _run_track))


# --- batches: fit --batch, animate --batch (diffffd._commands.batch, on Dask) -------------------


def _add_batch_options(p, metavar: str, columns: str) -> None:
    p.set_defaults(_parser=p)
    g = p.add_argument_group(
        "batch",
        f"run one job per row of a CSV (header {columns}; relative paths from the CSV's "
        "folder) on Dask workers (pip install 'diffffd[batch]'); the other options apply to "
        "every row. Rows done before (recorded in the results CSV, outputs present, same "
        "inputs and settings) are skipped; a failing row is reported and the others still "
        "run; exit 1 unless every row succeeded",
    )
    g.add_argument("--batch", metavar=metavar, default=None, help="the batch CSV")
    g.add_argument(
        "--workers",
        type=int,
        default=1,
        metavar="N",
        help="local Dask worker processes (1); 0: a plain loop in this process, no Dask",
    )
    g.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        default=None,
        help="a running Dask scheduler (tcp://host:8786) instead of a local cluster; its "
        "workers need diffffd and the files at the same paths",
    )
    g.add_argument(
        "--results",
        metavar="RESULTS.csv",
        default=None,
        help="results per row: status, success, seconds, message (STEM.results.csv beside "
        "the batch CSV)",
    )
    g.add_argument("--redo", action="store_true", help="run every row again, even those done")


def _require_single(args, needed) -> None:
    """Without --batch, a single job's options are required (argparse's usage error)."""
    missing = [flag for flag, name in needed if getattr(args, name) is None]
    if missing:
        args._parser.error(
            f"the following arguments are required: {', '.join(missing)} (or --batch CSV)"
        )


def _batch_settings(args, per_row):
    """BatchSettings of the options; a single job's options are refused with --batch."""
    from diffffd._commands.batch import BatchSettings
    from diffffd._errors import BatchError

    given = [flag for flag, name in per_row if getattr(args, name) not in (None, False)]
    if given:
        raise BatchError(
            f"--batch {args.batch}: {', '.join(given)} name a single job; with --batch every "
            "row of the CSV names its own (see --help)."
        )
    if args.workers < 0:
        raise BatchError(f"--workers {args.workers}: expected 0 (a loop) or more workers.")
    return BatchSettings(
        workers=args.workers,
        scheduler=args.scheduler,
        resume=not args.redo,
        results=args.results,
        progress=not args.no_progress,
    )


def _report_batch(name: str, report) -> int:
    for item in report.failures:
        print(f"diffffd {name}: line {item.line} ({item.output}): {item.message}", file=sys.stderr)
    print(report.summary())
    if report.results is not None:
        print(f"wrote {report.results}")
    return 0 if report.ok else 1


def _batch_hint(args, results) -> None:
    _set_interrupt_hint(
        args,
        f"finished rows are recorded in {results}; run the same command again to continue "
        "(rows done are skipped).",
    )


def _run_fit_batch(args) -> int:
    import dataclasses

    from diffffd._commands.batch import batch_fit, results_path
    from diffffd._commands.fit import FitSettings

    per_row = (("--mesh", "mesh"), ("--source", "source"), ("--target", "target"))
    per_row += (("-o", "output"), ("--landmarks", "landmarks"), ("--field", "field"))
    batch = _batch_settings(args, per_row)
    fields = dataclasses.fields(FitSettings)
    settings = FitSettings(**{f.name: getattr(args, f.name) for f in fields})
    _batch_hint(args, args.results or results_path(args.batch))
    report = batch_fit(args.batch, settings=settings, batch=batch, subdiv=args.subdiv)
    return _report_batch("fit", report)


def _run_animate_batch(args) -> int:
    from diffffd._commands.batch import AnimateSettings, batch_animate, results_path

    per_row = (("SCENE", "scene"), ("-o", "output"), ("--frames-dir", "frames_dir"))
    batch = _batch_settings(args, per_row)
    settings = AnimateSettings(
        **{k: getattr(args, k) for k in _PLAYBACK_OPTIONS},
        batch_size=args.batch_size,
        keep_frames=args.keep_frames,
        resume_frames=args.resume,
    )
    _batch_hint(args, args.results or results_path(args.batch))
    report = batch_animate(args.batch, settings=settings, batch=batch)
    return _report_batch("animate", report)


def _run_track_batch(args) -> int:
    from diffffd._commands.batch import batch_track, results_path

    per_row = (("FILM", "film"), ("-o", "output"), ("--mesh", "mesh"), ("--image", "image"))
    batch = _batch_settings(args, per_row)
    _batch_hint(args, args.results or results_path(args.batch))
    report = batch_track(args.batch, job=_track_job(args, None), batch=batch)
    return _report_batch("track", report)


# --- edit (diffffd._editor; parsing lives there, the server is imported when it runs) -----------

from diffffd._editor.cli import add_edit_parser as _add_edit  # noqa: E402
from diffffd._editor.cli import run_edit as _run_edit  # noqa: E402

_COMMANDS.append(("edit", _add_edit, _run_edit))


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


class _Terminated(BaseException):
    """Raised in the main thread by SIGTERM (like KeyboardInterrupt for SIGINT), so that the
    same cleanup runs: temporary files removed, no partial output."""


def _on_sigterm(signum, frame):
    raise _Terminated()


def main(argv: list[str] | None = None) -> int:
    """Run ``diffffd`` with ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    import signal
    import threading

    parser = _build_parser()
    args = parser.parse_args(argv)
    name = args._name
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _on_sigterm) if in_main else None
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        hint = getattr(args, "_interrupt_hint", None) or "nothing was written."
        print(f"diffffd {name}: interrupted; {hint}", file=sys.stderr)
        return 130
    except _Terminated:
        hint = getattr(args, "_interrupt_hint", None) or "nothing was written."
        print(f"diffffd {name}: terminated; {hint}", file=sys.stderr)
        return 143
    except DiffffdError as exc:
        print(f"diffffd {name}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except FileNotFoundError as exc:
        print(f"diffffd {name}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except OSError as exc:
        from diffffd._atomic import os_error_message

        print(f"diffffd {name}: error: {os_error_message(exc)}", file=sys.stderr)
        return 2
    except MemoryError:
        print(
            f"diffffd {name}: error: out of memory; use smaller inputs or settings (fewer "
            "points, levels, frames or a smaller image).",
            file=sys.stderr,
        )
        return 2
    finally:
        if in_main:
            signal.signal(signal.SIGTERM, previous)


def _one_line(exc: BaseException) -> str:
    text = str(exc)
    if isinstance(exc, FileNotFoundError) and exc.filename is not None and exc.strerror:
        text = f"{exc.filename}: no such file"
    return " ".join(text.split())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
