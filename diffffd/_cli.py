"""Command-line interface: ``diffffd SUBCOMMAND ...``.

Exit codes: 0 success, 1 the job ran but did not succeed (e.g. a fit whose solver
failed), 2 bad input (any :class:`diffffd._errors.DiffffdError`, bad arguments).
Only this module (and :mod:`diffffd._io`) touches argv, stdout and exit codes.

Each subcommand is a pair ``_add_NAME(subparsers)`` / ``_run_NAME(args) -> int``
registered in ``_COMMANDS``.
"""

from __future__ import annotations

import argparse
import sys

from diffffd._errors import DiffffdError

# --- subcommands -----------------------------------------------------------------------------
# (each section below is owned by the module it drives; keep them independent)

_COMMANDS: list = []  # (name, add_parser, run)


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
    return [(vals[i], vals[i + 1]) for i in range(0, len(vals), 2)]


def _read_image_file(path: str):
    from diffffd._io.images import read_image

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
    from diffffd._authoring import mesh_from_image
    from diffffd._io.meshfile import save_mesh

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
        from diffffd._io.figures import save_figure
        from diffffd._plot import mesh_overlay_figure
        from diffffd._surface import Surface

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
    from diffffd._io.figures import save_figure
    from diffffd._io.meshfile import load_scene_or_mesh
    from diffffd._plot import mesh_overlay_figure
    from diffffd._surface import Surface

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

# --- animate (diffffd._animate, diffffd._io.animation) -----------------------------------------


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
    from diffffd._animate import frame_times, keyframes_from_scene
    from diffffd._errors import FileFormatError
    from diffffd._io.animation import write_animation
    from diffffd._io.images import read_image
    from diffffd._io.meshfile import load_scene
    from diffffd._surface import Surface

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
    p.add_argument("--levels", type=int, default=None, help="subdivision levels (scene's, or 3)")
    p.add_argument("--antialias", type=int, default=0, metavar="K", help="K x K supersampling")
    p.add_argument(
        "--background",
        default="0",
        metavar="C",
        help="background: one value, comma-separated channel values, or 'source' (0)",
    )
    p.add_argument("--bits", type=int, choices=(8, 16), default=8, help="bits per channel (8)")
    return p


def _run_render(args) -> int:
    import numpy as np

    from diffffd._io.images import read_image, write_image
    from diffffd._io.meshfile import load_scene_or_mesh
    from diffffd._render import Renderer
    from diffffd._surface import Surface

    scene = load_scene_or_mesh(args.scene)
    image_path = args.image or scene.image
    if image_path is None:
        raise DiffffdError(f"{args.scene} names no image; pass --image PATH.")
    image = read_image(image_path)
    mesh = scene.mesh
    points, tension, normal = mesh.points, None, None
    if scene.poses:
        i = len(scene.poses) - 1 if args.pose is None else args.pose
        if not -len(scene.poses) <= i < len(scene.poses):
            raise DiffffdError(
                f"--pose {i} is out of range: the scene has {len(scene.poses)} poses."
            )
        pose = scene.poses[i]
        points = mesh.points if pose.points is None else pose.points
        tension, normal = pose.tension, pose.normal
    elif args.pose not in (None, 0):
        raise DiffffdError(f"--pose {args.pose}: {args.scene} has no poses.")
    surface = Surface(mesh, levels=scene.levels if args.levels is None else args.levels)
    if args.background == "source":
        background = image
    else:
        try:
            background = np.array([float(v) for v in args.background.split(",")])
        except ValueError:
            raise DiffffdError(
                f"--background must be numbers separated by commas or 'source'; got {args.background!r}."
            ) from None
        background = background[0] if background.size == 1 else background
    renderer = Renderer.from_surface(surface, shape=image.shape[:2])
    positions = surface.evaluate(points, tension=tension, normal=normal)
    out = renderer(positions, image, background=background, antialias=args.antialias or False)
    write_image(args.output, np.asarray(out), bits=args.bits)
    print(f"wrote {args.output} ({surface})")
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
            "astronaut.png for `diffffd animate`."
        ),
    )
    p.add_argument("-o", "--outdir", default="diffffd-demo", help="output folder (diffffd-demo)")
    p.add_argument("--levels", type=int, default=3, help="subdivision levels (3)")
    p.add_argument("--fps", type=float, default=12.0, help="frames per second (12)")
    p.add_argument("--duration", type=float, default=4.0, help="seconds of animation (4)")
    p.add_argument("--mp4", action="store_true", help="also write animation.mp4")
    p.add_argument("--no-animation", action="store_true", help="only the still pictures")
    p.add_argument("--antialias", action="store_true", help="antialias edges (3 x 3 supersampling)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _run_demo(args) -> int:
    from pathlib import Path

    import numpy as np

    from diffffd._animate import render_frames
    from diffffd._demo import (
        astronaut_face_rig,
        astronaut_image,
        contact_sheet_figure,
        overlay_figure,
    )
    from diffffd._io.animation import write_animation
    from diffffd._io.figures import save_figure
    from diffffd._io.images import write_image
    from diffffd._io.meshfile import Scene, ScenePose, save_scene
    from diffffd._surface import Surface

    if not args.duration > 0 or not args.fps > 0:
        raise DiffffdError("--duration and --fps must be positive.")
    out = Path(args.outdir)
    out.mkdir(parents=True, exist_ok=True)
    image = astronaut_image()
    rig = astronaut_face_rig(duration=args.duration)
    surface = Surface(rig.mesh, levels=args.levels)
    keys = rig.keyframes
    progress = not args.no_progress

    write_image(out / "astronaut.png", image)
    poses = [
        ScenePose(time=float(t), points=p.points, tension=p.tension, normal=p.normal)
        for t, p in zip(keys.times, (keys(t) for t in keys.times), strict=True)
    ]
    save_scene(
        out / "scene.json",
        Scene(rig.mesh, image=out / "astronaut.png", levels=args.levels, poses=tuple(poses)),
    )

    # Stills: the most expressive key, the control mesh at rest and posed, a contact sheet.
    sheet_times = np.linspace(0.0, args.duration, 8, endpoint=False)
    sheet = keys.sample(sheet_times)
    frames = dict(
        render_frames(
            surface, image, sheet, background=image, antialias=args.antialias, progress=False
        )
    )
    key = keys.sample([keys.times[1]])
    ((_, deformed),) = render_frames(
        surface, image, key, background=image, antialias=args.antialias, progress=False
    )
    write_image(out / "deformed.png", deformed)
    save_figure(overlay_figure(surface, image, deformed, key[0]), out / "overlay.png")
    save_figure(
        contact_sheet_figure(
            [frames[i] for i in range(len(sheet_times))], sheet_times, surface, sheet, mesh_on=2
        ),
        out / "contact_sheet.png",
    )
    written = ["astronaut.png", "scene.json", "deformed.png", "overlay.png", "contact_sheet.png"]
    if not args.no_animation:
        # A loop: the last key is the rest pose again, so stop one frame before it.
        times = np.arange(max(1, round(args.duration * args.fps))) / args.fps
        batch = keys.sample(times)
        targets = ["animation.gif"] + (["animation.mp4"] if args.mp4 else [])
        for name in targets:
            write_animation(
                out / name,
                surface,
                image,
                batch,
                fps=args.fps,
                background=image,
                antialias=args.antialias,
                progress=progress,
            )
            written.append(name)
    print(f"diffffd demo: {surface}")
    for name in written:
        print(f"wrote {out / name}")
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
            "to the target OUT_STEM.diff.png. Exit code 1 if the solver did not succeed (the "
            "files are still written), 2 on bad input."
        ),
    )
    p.add_argument("--mesh", required=True, metavar="MESH", help="mesh or scene file (JSON)")
    p.add_argument("--source", required=True, metavar="A.png", help="source image (rest pose)")
    p.add_argument("--target", required=True, metavar="B.png", help="target image")
    p.add_argument(
        "--landmarks",
        metavar="PAIRS.csv",
        help="optional landmark pairs, one per line: source_x,source_y,target_x,target_y "
        "(pixels; a header line is allowed)",
    )
    p.add_argument("--levels", type=int, default=3, metavar="L", help="pyramid levels (3)")
    p.add_argument(
        "--subdiv",
        type=int,
        default=None,
        metavar="S",
        help="subdivision levels (default: the scene's, 3 for a mesh file)",
    )
    p.add_argument("--solver", choices=("lm", "gn", "bfgs"), default="lm", help="solver (lm)")
    p.add_argument("--max-steps", type=int, default=30, metavar="N", help="steps per level (30)")
    p.add_argument("--smoothness", type=float, default=1e-4, help="smoothness weight (1e-4)")
    p.add_argument("--rigidity", type=float, default=0.0, help="as-rigid-as-possible weight (0)")
    p.add_argument(
        "--landmark-weight", type=float, default=1e-3, help="landmark term weight (1e-3)"
    )
    p.add_argument("--fit-tension", action="store_true", help="also fit tensions")
    p.add_argument("--fit-normal", action="store_true", help="also fit normals")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="fitted scene (.json)")
    return p


def _read_landmark_pairs(path: str):
    """``(source (P, 2), target (P, 2))`` from a CSV of ``sx,sy,tx,ty`` rows."""
    from pathlib import Path

    import numpy as np

    from diffffd._errors import FitError

    text = Path(path).read_text().splitlines()
    rows = []
    for i, line in enumerate(text, start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = [f.strip() for f in line.replace(";", ",").split(",")]
        try:
            vals = [float(f) for f in fields]
        except ValueError:
            if not rows and i == 1:
                continue  # a header line
            raise FitError(
                f"{path}:{i}: expected four numbers sx,sy,tx,ty; got {line!r}."
            ) from None
        if len(vals) != 4 or not np.all(np.isfinite(vals)):
            raise FitError(f"{path}:{i}: expected four finite numbers sx,sy,tx,ty; got {line!r}.")
        rows.append(vals)
    if not rows:
        raise FitError(f"{path}: no landmark pairs found.")
    a = np.asarray(rows, dtype=np.float64)
    return a[:, :2], a[:, 2:]


def _split_alpha(image):
    """``(colour (H, W, c), alpha (H, W) or None)`` of a read image (gray+alpha, RGBA)."""
    import numpy as np

    a = np.asarray(image, dtype=np.float64)
    if a.ndim == 2:
        return a[:, :, None], None
    if a.shape[2] in (2, 4):
        return a[:, :, :-1], a[:, :, -1]
    return a, None


def _run_fit(args) -> int:
    from pathlib import Path

    import numpy as np

    from diffffd._fit import fit_image
    from diffffd._io.images import read_image, write_image
    from diffffd._io.meshfile import Scene, ScenePose, load_scene_or_mesh, save_scene
    from diffffd._render import render
    from diffffd._surface import Surface

    scene = load_scene_or_mesh(args.mesh)
    source_image = read_image(args.source)
    target_image = read_image(args.target)
    src, src_alpha = _split_alpha(source_image)
    tgt, tgt_alpha = _split_alpha(target_image)
    if src.shape[2] != tgt.shape[2]:  # gray against colour: compare luminance
        from skimage.color import rgb2gray

        src, tgt = (rgb2gray(x) if x.shape[2] == 3 else x[:, :, 0] for x in (src, tgt))
    landmarks = _read_landmark_pairs(args.landmarks) if args.landmarks else None
    levels = scene.levels if args.subdiv is None else args.subdiv
    surface = Surface(scene.mesh, levels=levels)
    result = fit_image(
        surface,
        src,
        tgt,
        levels=args.levels,
        solver=args.solver,
        max_steps=args.max_steps,
        smoothness=args.smoothness,
        rigidity=args.rigidity,
        source_alpha=src_alpha,
        target_alpha=tgt_alpha,
        landmarks=landmarks,
        landmark_weight=args.landmark_weight,
        fit_tension=args.fit_tension,
        fit_normal=args.fit_normal,
        progress=not args.no_progress,
    )

    out = Path(args.output)
    report = {
        "success": result.success,
        "message": result.message,
        "steps": result.steps,
        "cost": result.cost,
        "residuals": result.residuals,
        "source": str(Path(args.source).resolve()),
        "target": str(Path(args.target).resolve()),
        "levels": args.levels,
        "solver": args.solver,
    }
    fitted = Scene(
        mesh=scene.mesh,
        image=Path(args.source).resolve(),
        levels=levels,
        poses=(
            ScenePose(time=0.0),
            ScenePose(time=1.0, points=result.points, tension=result.tension, normal=result.normal),
        ),
        metadata={**scene.metadata, "fit": report},
    )
    save_scene(out, fitted)

    finest = surface.evaluate(result.points, tension=result.tension, normal=result.normal)
    h, w = target_image.shape[:2]
    warped = np.asarray(render(surface, finest, source_image, shape=(h, w)))
    warped = np.clip(np.nan_to_num(warped), 0.0, 1.0)
    stem = out.with_suffix("")
    warped_path = write_image(f"{stem}.warped.png", warped)
    wc, _ = _split_alpha(warped)
    tc, _ = _split_alpha(target_image)
    if wc.shape[2] != tc.shape[2]:
        wc, tc = wc.mean(axis=2, keepdims=True), tc.mean(axis=2, keepdims=True)
    diff = np.clip(np.abs(wc - tc), 0.0, 1.0)
    diff_path = write_image(f"{stem}.diff.png", diff[:, :, 0] if diff.shape[2] == 1 else diff)

    res = ", ".join(f"{k} {v:.4g}" for k, v in result.residuals.items())
    print(f"wrote {out}, {warped_path} and {diff_path}")
    print(f"fit: {result.message} ({result.steps} steps; residual norms: {res})")
    if not result.success:
        print(f"diffffd fit: the solver did not succeed: {result.message}", file=sys.stderr)
        return 1
    return 0


_COMMANDS.append(("fit", _add_fit, _run_fit))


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
