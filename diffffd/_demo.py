"""The bundled demo: the paper's Figure 6 on scikit-image's astronaut portrait.

A control mesh over the head with a pinned (interpolating) border, interpolating points around
the eyes and at the nose tip, and an explicit discontinuity (a slit) between the upper lip and
the nose; a few keyed poses (a smile with raised eyebrows, a head tilt with a normal change at
the nose, a wink with a tension change at an eye, an open mouth that leaves the nose alone).

:func:`write_demo` renders and writes every file of ``diffffd demo`` (the CLI only parses its
arguments), so Python users get the same outputs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from diffffd._authoring import cut, mesh_from_points
from diffffd._keyframes import Keyframes, Pose
from diffffd._mesh import ControlMesh

__all__ = [
    "DEMO_FILES",
    "write_demo",
    "FaceRig",
    "astronaut_face_rig",
    "astronaut_image",
    "contact_sheet_figure",
    "overlay_figure",
]

CENTRE = np.array([230.0, 102.0])

# Named control points (x, y) in the 512 x 512 astronaut image.
FEATURES = {
    "left_eye": (205, 104),
    "right_eye": (253, 104),
    "left_eye_outer": (192, 104),
    "left_eye_inner": (217, 105),
    "right_eye_inner": (241, 105),
    "right_eye_outer": (266, 104),
    "left_brow": (204, 92),
    "right_brow": (254, 92),
    "left_lid": (205, 114),
    "right_lid": (253, 114),
    "bridge": (229, 110),
    "nose_tip": (228, 126),
    "left_nostril": (216, 130),
    "right_nostril": (241, 130),
    "mouth_left": (204, 144),
    "mouth_right": (257, 144),
    "lower_lip": (231, 154),
    "mouth_centre": (231, 146),
    "chin": (232, 177),
    "left_cheek": (188, 138),
    "right_cheek": (273, 138),
    "left_jaw": (198, 165),
    "right_jaw": (265, 165),
    "forehead": (230, 72),
    "left_temple": (190, 80),
    "right_temple": (270, 80),
    "crown": (230, 38),
    "left_hair": (185, 48),
    "right_hair": (275, 48),
}
# The slit between upper lip and nose, from left to right (its middle vertices are split).
SLIT = [(210, 136), (222, 136), (234, 136), (248, 136)]
INTERPOLATING = ["left_eye", "right_eye", "left_brow", "right_brow", "nose_tip"]


@dataclass(frozen=True, eq=False)
class FaceRig:
    """The demo's control mesh, its named control points and its keyed animation."""

    mesh: ControlMesh
    index: dict  # feature name -> control point index (lip side of the slit: "lip:...")
    keyframes: Keyframes
    border: np.ndarray  # indices of the pinned border vertices


def astronaut_image() -> np.ndarray:
    """scikit-image's bundled astronaut portrait as float RGB in [0, 1], ``(512, 512, 3)``."""
    from skimage import data

    return data.astronaut().astype(np.float64) / 255.0


def _ellipse(n: int, radii, centre, phase: float = 0.0) -> np.ndarray:
    a = phase + 2 * np.pi * np.arange(n) / n
    return centre + np.stack([radii[0] * np.cos(a), radii[1] * np.sin(a)], axis=1)


def astronaut_face_rig(*, duration: float = 4.0) -> FaceRig:
    """Build the demo's control mesh and keyframes (host work, a few milliseconds)."""
    border = _ellipse(20, (84, 99), CENTRE)
    ring = _ellipse(14, (58, 72), CENTRE + [0, 6], phase=np.pi / 14)
    names = list(FEATURES)
    pts = np.concatenate([border, ring, np.array([FEATURES[k] for k in names], float), SLIT])
    tags = list(range(len(border))) + [
        len(border) + len(ring) + names.index(k) for k in INTERPOLATING
    ]
    mesh = mesh_from_points(pts, interpolating=tags)
    if mesh.n_points != len(pts):  # pragma: no cover - the layout above is fixed
        raise RuntimeError("demo mesh lost points during triangulation")
    mesh = cut(mesh, np.array(SLIT, float))
    index = {k: len(border) + len(ring) + i for i, k in enumerate(names)}
    # The cut appends one copy per split path vertex, for the faces below the slit (lip side).
    n0 = len(pts)
    index.update({f"lip:{j}": v for j, v in enumerate(range(n0, mesh.n_points))})
    keys = _keys(mesh, index, duration)
    return FaceRig(mesh=mesh, index=index, keyframes=keys, border=np.arange(len(border)))


def _keys(mesh: ControlMesh, index: dict, duration: float) -> Keyframes:
    P = mesh.points
    interp = list(mesh.interpolating)
    slot = {name: interp.index(index[name]) for name in INTERPOLATING}
    k = len(interp)
    lip_side = [index[n] for n in index if n.startswith("lip:")]
    lower_face = lip_side + [
        index[n] for n in ("mouth_left", "mouth_right", "lower_lip", "mouth_centre")
    ]

    def pose(moves: dict, *, tension=None, normal=None, rotate=0.0, pivot=(230, 120)):
        Q = P.copy()
        # A head tilt: turn the inner control points (not the pinned border) about a pivot, with
        # a falloff towards the border so the picture stays seamless.
        if rotate:
            d = Q - pivot
            r = np.hypot(d[:, 0] / 60, d[:, 1] / 72)
            ang = rotate * np.clip(1.2 - r, 0, 1)
            c, s = np.cos(ang), np.sin(ang)
            Q = pivot + np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]], 1)
            Q[:20] = P[:20]
        for name, delta in moves.items():
            ids = name if isinstance(name, tuple) else (index[name],)
            for i in ids:
                Q[i] += delta
        t = np.ones(k)
        a = np.zeros(k)
        for name, v in (tension or {}).items():
            t[slot[name]] = v
        for name, v in (normal or {}).items():
            a[slot[name]] = v
        return Q, t, a

    smile = pose(
        {
            "mouth_left": (-6, -9),
            "mouth_right": (6, -9),
            "left_cheek": (-2, -5),
            "right_cheek": (2, -5),
            "left_brow": (0, -8),
            "right_brow": (0, -8),
            "left_lid": (0, 1),
            "right_lid": (0, 1),
        },
        tension={"left_eye": 0.7, "right_eye": 0.7},
    )
    tilt = pose(
        {"left_brow": (0, -2), "right_brow": (0, -3)},
        normal={"nose_tip": 0.5, "left_eye": -0.2, "right_eye": -0.2},
        rotate=0.16,
    )
    wink_open = pose(
        {
            tuple(lower_face): (0, 8),
            "lower_lip": (0, 6),
            "chin": (0, 9),
            "left_jaw": (0, 3),
            "right_jaw": (0, 3),
            "right_brow": (0, 6),
            "right_lid": (0, -6),
        },
        tension={"right_eye": 3.0, "left_eye": 0.85},
        rotate=-0.05,
    )
    rest = (P.copy(), np.ones(k), np.zeros(k))
    times = np.linspace(0.0, duration, 5)
    poses = [rest, smile, tilt, wink_open, rest]
    return Keyframes(
        mesh,
        [Pose(p, ten, nor, time=float(t)) for t, (p, ten, nor) in zip(times, poses, strict=True)],
        method="cubic",
    )


# Head region of the portrait for the pictures: (x0, x1, y0, y1) in pixels.
VIEW = (135, 325, 0, 210)


def overlay_figure(surface, image, deformed, pose):
    """Side by side: the control mesh on the rest image, and the posed mesh on the deformed one."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    from diffffd._plot import draw_mesh_overlay

    # constrained layout keeps room for the titles above the equal-aspect panels (tight_layout
    # clipped them: it lays out before the aspect shrinks the panels)
    fig = Figure(figsize=(10, 5.9), dpi=120, layout="constrained")
    axes = fig.subplots(1, 2)
    draw_mesh_overlay(axes[0], surface.mesh, image=image, surface=surface)
    draw_mesh_overlay(axes[1], surface.mesh, image=deformed, surface=surface, points=pose.points)
    for ax, title in zip(
        axes, ("rest pose: control mesh, ghosts, limit border", "posed"), strict=True
    ):
        ax.set_xlim(VIEW[0], VIEW[1])
        ax.set_ylim(VIEW[3], VIEW[2])
        ax.set_title(title, fontsize=10)
        ax.set_xticks([])
        ax.set_yticks([])
    return fig


def contact_sheet_figure(frames, times, surface, poses, *, mesh_on: int = 2, columns: int = 4):
    """A grid of frames (cropped to the head) with the posed control mesh drawn on one of them."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    from diffffd._plot import OverlayStyle, draw_mesh_overlay

    rows = -(-len(frames) // columns)
    fig = Figure(figsize=(3.0 * columns, 3.3 * rows), dpi=110)
    axes = np.atleast_2d(fig.subplots(rows, columns))
    for i, ax in enumerate(axes.ravel()):
        ax.set_xticks([])
        ax.set_yticks([])
        if i >= len(frames):
            ax.set_axis_off()
            continue
        if i == mesh_on:
            draw_mesh_overlay(
                ax,
                surface.mesh,
                image=frames[i],
                surface=surface,
                points=poses.points[i],
                style=OverlayStyle(show_ghosts=False, linewidth=0.5, markersize=6.0),
            )
        else:
            ax.imshow(np.clip(frames[i], 0, 1), interpolation="nearest")
        ax.set_xlim(VIEW[0], VIEW[1])
        ax.set_ylim(VIEW[3], VIEW[2])
        ax.set_title(f"t = {times[i]:.2f} s", fontsize=9)
    fig.tight_layout()
    return fig


#: The files :func:`write_demo` writes (animation.gif unless ``animation=False``,
#: animation.mp4 with ``mp4=True``).
DEMO_FILES = (
    "astronaut.png",
    "scene.json",
    "deformed.png",
    "overlay.png",
    "contact_sheet.png",
    "animation.gif",
    "animation.mp4",
)


def check_demo_options(
    *, levels: int = 3, fps: float | int = 12.0, duration: float | int = 4.0, antialias: int = 1
) -> None:
    """Check the demo's settings before any work (raises a named ``KeyframeError`` /
    ``MeshError``)."""
    import math

    from diffffd._animate import check_frame_count
    from diffffd._errors import KeyframeError, MeshError

    if isinstance(levels, bool) or not isinstance(levels, int) or not 0 <= levels <= 8:
        raise MeshError(f"`levels` must be an integer in [0, 8]; got {levels!r}.")
    for name, v in (("fps", fps), ("duration", duration)):
        if not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
            raise KeyframeError(f"`{name}` must be a positive finite number; got {v!r}.")
    if fps > 1000:
        raise KeyframeError(f"`fps` must be at most 1000; got {fps!r}.")
    check_frame_count(max(1, round(duration * fps)), f"{duration:g} s at {fps:g} fps")
    if isinstance(antialias, bool) or not isinstance(antialias, int) or not 1 <= antialias <= 16:
        raise KeyframeError(
            f"`antialias` must be a sample count per axis in [1, 16] (1: off); got {antialias!r}."
        )


def write_demo(
    outdir: str | os.PathLike = "diffffd-demo",
    *,
    levels: int = 3,
    fps: float | int = 12.0,
    duration: float | int = 4.0,
    animation: bool = True,
    mp4: bool = False,
    antialias: int = 1,
    progress: bool = True,
) -> tuple[list[Path], object]:
    """Write the demo into ``outdir`` (created if missing): astronaut.png, scene.json,
    deformed.png, overlay.png, contact_sheet.png, animation.gif (and .mp4).

    All files or none: everything is written to temporary files first, which replace the
    targets only when all succeeded (an interrupt or error leaves ``outdir`` as it was).
    ``scene.json`` records the playback (fps, frame count, the source as backdrop,
    antialiasing), so ``diffffd animate scene.json -o replay.gif`` gives the same frames.

    Returns:
        ``(paths written, surface)``.

    Raises:
        KeyframeError, MeshError: bad settings (checked before any work);
        OutputError: ``outdir`` cannot be written.
    """
    from diffffd._atomic import check_output

    check_demo_options(levels=levels, fps=fps, duration=duration, antialias=antialias)
    fps, duration = float(fps), float(duration)
    out = check_output(outdir, folder=True, what="the demo's files")
    created = not out.exists()
    out.mkdir(exist_ok=True)
    try:
        return _write_demo_files(
            out, _names_for(animation, mp4), levels, fps, duration, antialias, progress
        )
    except BaseException:
        if created:  # leave no empty folder behind either
            try:
                out.rmdir()
            except OSError:
                pass
        raise


def _names_for(animation: bool, mp4: bool) -> list[str]:
    """The file names :func:`write_demo` writes for these options."""
    names = list(DEMO_FILES[:5])
    if animation:
        names.append("animation.gif")
        if mp4:
            names.append("animation.mp4")
    return names


def _write_demo_files(out: Path, names, levels, fps, duration, antialias, progress):
    from diffffd._animate import RenderSettings, render_frames
    from diffffd._atomic import OutputSet
    from diffffd._commands.film import write_scene_animation
    from diffffd._io.figures import save_figure
    from diffffd._io.film import FilmOptions
    from diffffd._io.images import write_image
    from diffffd._io.meshfile import save_scene
    from diffffd._scene import Playback, Scene
    from diffffd._surface import Surface

    animation = "animation.gif" in names
    image = astronaut_image()
    rig = astronaut_face_rig(duration=duration)
    surface = Surface(rig.mesh, levels=levels)
    keys = rig.keyframes
    # A loop: the last key is the rest pose again, so stop one frame before it.
    n_frames = max(1, round(duration * fps))
    playback = Playback(
        fps=fps, frames=n_frames, background="source", antialias=antialias, method=keys.method
    )
    with OutputSet() as outputs:
        staged = {name: outputs.stage(out / name) for name in names}
        write_image(staged["astronaut.png"], image)
        poses = [Pose(k.points, k.tension, k.normal, time=k.time) for k in keys.keys]
        scene = Scene(
            rig.mesh, image=out / "astronaut.png", levels=levels, poses=poses, playback=playback
        )
        save_scene(staged["scene.json"], scene)

        # Stills: the most expressive key, the control mesh at rest and posed, a contact sheet.
        sheet_times = np.linspace(0.0, duration, 8, endpoint=False)
        sheet = keys.sample(sheet_times)
        look = RenderSettings(background="source", antialias=antialias)
        frames = dict(render_frames(surface, image, sheet, render=look, progress=False))
        key = keys.sample([keys.times[1]])
        ((_, deformed),) = render_frames(surface, image, key, render=look, progress=False)
        write_image(staged["deformed.png"], deformed)
        save_figure(overlay_figure(surface, image, deformed, key[0]), staged["overlay.png"])
        save_figure(
            contact_sheet_figure(
                [frames[i] for i in range(len(sheet_times))], sheet_times, surface, sheet, mesh_on=2
            ),
            staged["contact_sheet.png"],
        )
        if animation:  # the film `diffffd animate scene.json` replays, by the same job
            scratch = outputs.scratch(out)
            for name in names[5:]:
                write_scene_animation(
                    staged[name],
                    scene,
                    image=image,
                    film=FilmOptions(frames_dir=scratch / name),
                    progress=progress,
                )
    return [out / name for name in names], surface
