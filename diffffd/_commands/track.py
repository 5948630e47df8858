"""The ``diffffd track`` job and :func:`diffffd.track`: a film tracked into a scene.

:func:`track` is the public entry point: it takes frames as arrays (passed on to
:func:`diffffd._track.core.track_frames`, layer 6, which never touches files) or a film path
(read here with :func:`diffffd._io.frames.read_film`, layer 7), which is why it lives in the
command layer. :func:`write_track` is what ``diffffd track`` runs: it reads the film, makes a
mesh on the reference frame when none is given, tracks with a checkpoint after every frame
(``OUT.track.npz``, so Ctrl-C keeps the frames done and ``--resume`` continues them), and
writes the scene and its texture (the reference frame, ``OUT_STEM.reference.png``), both or
neither.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from diffffd._atomic import OutputSet, atomic_path
from diffffd._errors import ResumeError
from diffffd._io.frames import Film, read_film
from diffffd._io.images import write_image
from diffffd._io.meshfile import load_mesh, mesh_to_json, save_scene
from diffffd._mesh import ControlMesh
from diffffd._scene import Scene
from diffffd._surface import Surface
from diffffd._track.core import TrackResult, TrackSettings, check_frames, track_frames

__all__ = ["track", "write_track", "track_output_paths", "TrackJob"]


def _film(frames):
    if isinstance(frames, str | os.PathLike):
        film = read_film(frames)
        return film.frames, film.fps
    if isinstance(frames, Film):
        return frames.frames, frames.fps
    return frames, None


def _bar(total: int, enabled: bool, on_frame):
    from tqdm.auto import tqdm

    bar = tqdm(total=total, desc="track", unit="frame", disable=not enabled)

    def step(t: int, partial: TrackResult) -> None:
        bar.update(1)
        bar.set_postfix_str(f"frame {t}: {partial.messages[t][:30]}")
        if on_frame is not None:
            on_frame(t, partial)

    return bar, step


def track(
    surface: Surface,
    frames,
    *,
    reference: int = 0,
    settings: TrackSettings | None = None,
    fps: float | int | None = None,
    start: TrackResult | None = None,
    progress: bool = True,
    on_frame: Callable[[int, TrackResult], None] | None = None,
) -> TrackResult:
    """Track the mesh of ``surface`` through a film: one pose per frame, every frame registered
    to the reference frame's texture from a constant-velocity prediction, with a temporal
    term, a robust penalty, brightness compensation and a per-frame confidence
    (:mod:`diffffd._track.core`).

    Args:
        surface: the surface whose mesh's rest pose lies on frame ``reference``.
        frames: ``(F, H, W[, C])`` float array in [0, 1], a list of images, a
            :class:`~diffffd._io.frames.Film`, or a film path (video, animated GIF or folder of
            numbered pictures; :func:`diffffd.read_film`).
        reference: the frame whose pixels are the texture.
        settings: :class:`~diffffd.TrackSettings`.
        fps: the film's frame rate (default: the file's, for a path).
        start: a partial result of the same film to continue.
        progress: a tqdm bar over the frames.
        on_frame: called as ``on_frame(frame, result_so_far)`` after every frame.

    Returns:
        A :class:`~diffffd.TrackResult`; ``result.scene(image=...)`` is its scene.

    Raises:
        ImageError: a film that cannot be read, fewer than two frames, frames of different
            sizes. FitError: a bad reference or settings.

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> yy, xx = np.mgrid[0:32, 0:32]
        >>> def picture(dx):  # a smooth texture moved right by dx pixels
        ...     return 0.5 + 0.4 * np.sin((xx - dx) / 3.0) * np.cos(yy / 4.0)
        >>> frames = np.stack([picture(0.3 * i) for i in range(4)])
        >>> mesh = diffffd.ControlMesh([[-4, -4], [36, -4], [-4, 36], [36, 36]],
        ...                            [[0, 1, 3], [0, 3, 2]])
        >>> result = diffffd.track(diffffd.Surface(mesh, levels=1), frames, fps=10,
        ...                        settings=diffffd.TrackSettings(levels=1), progress=False)
        >>> result.success, result.points.shape
        (True, (4, 4, 2))
        >>> bool(np.allclose(result.points[3] - mesh.points, [0.9, 0.0], atol=0.05))
        True
        >>> scene = result.scene(keys="auto", tolerance=0.25)
        >>> scene.playback.fps, len(scene.poses)  # a straight motion: two keys suffice
        (10.0, 2)
    """
    frames, file_fps = _film(frames)
    frames = check_frames(frames)
    done = 0 if start is None else int(start.done.sum())
    bar, step = _bar(frames.shape[0] - max(done, 1), progress, on_frame)
    try:
        return track_frames(
            surface,
            frames,
            reference=reference,
            settings=settings,
            fps=fps if fps is not None else file_fps,
            start=start,
            on_frame=step,
        )
    finally:
        bar.close()


@dataclasses.dataclass(frozen=True)
class TrackJob:
    """What ``diffffd track`` was asked, beyond the film and the output.

    Attributes:
        mesh: a mesh file whose rest pose lies on the reference frame, or ``None`` (one is
            made on the reference frame, as ``diffffd mesh`` does, with ``points`` points).
        reference: the reference frame.
        keys: ``"auto"`` or ``"all"`` (:meth:`~diffffd.TrackResult.keys`).
        tolerance: the key tolerance (px).
        method: the scene's interpolation.
        levels: the subdivision levels of the surface.
        points: control points of a mesh made here.
        fps: the frame rate (default: the film's, else 24).
        resume: continue the checkpoint of an interrupted run.
        settings: :class:`~diffffd.TrackSettings`.
    """

    mesh: str | os.PathLike | None = None
    reference: int = 0
    keys: str = "auto"
    tolerance: float | int = 0.25
    method: str = "cubic"
    levels: int = 2
    points: int = 200
    fps: float | int | None = None
    resume: bool = False
    settings: TrackSettings = dataclasses.field(default_factory=TrackSettings)


def track_output_paths(path: str | os.PathLike) -> tuple[Path, Path, Path]:
    """``(scene, texture, checkpoint)``: the scene, the reference frame written beside it as
    its image, and the checkpoint of an interrupted run.

    Examples:
        >>> [p.name for p in track_output_paths("out/walk.json")]
        ['walk.json', 'walk.reference.png', 'walk.json.track.npz']
    """
    out = Path(path)
    return out, Path(f"{out.with_suffix('')}.reference.png"), Path(f"{out}.track.npz")


def _digest(frames: np.ndarray, mesh: ControlMesh, job: TrackJob) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(frames).tobytes())
    h.update(str(frames.shape).encode())
    h.update(json.dumps(mesh_to_json(mesh), sort_keys=True).encode())
    h.update(repr((job.reference, job.levels, job.settings)).encode())
    return h.hexdigest()


def _save_checkpoint(path: Path, partial: TrackResult, digest: str) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(
            fh,
            digest=np.array(digest),
            points=partial.points,
            tension=partial.tension,
            normal=partial.normal,
            residual=partial.residual,
            confidence=partial.confidence,
            success=partial.frame_success,
            done=partial.done,
            gain=partial.gain,
            messages=np.array(json.dumps(list(partial.messages))),
        )


def _load_checkpoint(path: Path, digest: str, surface, job: TrackJob, fps) -> TrackResult | None:
    if not path.exists():
        return None
    try:
        with np.load(path) as z:
            if str(z["digest"]) != digest:
                raise ResumeError(
                    f"{path} is the checkpoint of another film, mesh or settings; run without "
                    "--resume to start afresh (it is then replaced)."
                )
            arrays = {k: np.array(z[k]) for k in z.files}
    except ResumeError:
        raise
    except (OSError, ValueError, KeyError) as exc:
        raise ResumeError(f"{path}: unreadable checkpoint ({exc}); run without --resume.") from None
    return TrackResult(
        surface, arrays["points"], arrays["tension"], arrays["normal"], arrays["residual"],
        arrays["confidence"], arrays["success"].astype(bool), arrays["done"].astype(bool),
        arrays["gain"], tuple(json.loads(str(arrays["messages"]))), job.reference, fps,
        job.settings,
    )  # fmt: skip


def _mesh_on(reference: np.ndarray, job: TrackJob) -> ControlMesh:
    if job.mesh is not None:
        return load_mesh(job.mesh)
    from diffffd._authoring import mesh_from_image

    picture = reference[:, :, 0] if reference.shape[2] == 1 else reference
    mesh, _ = mesh_from_image(picture, n_points=job.points, levels=job.levels)
    return mesh


def write_track(
    film: str | os.PathLike,
    path: str | os.PathLike,
    job: TrackJob | None = None,
    *,
    image: str | os.PathLike | None = None,
    progress: bool = True,
) -> tuple[TrackResult, Scene, Path]:
    """Track a film file and write its scene (what ``diffffd track`` does).

    Writes ``path`` (the scene: keys per :class:`TrackJob`, playback at the film's fps) and,
    unless ``image`` names the scene's texture, the reference frame beside it
    (:func:`track_output_paths`), both or neither; while tracking, a checkpoint after every
    frame, removed at the end.

    Returns:
        ``(result, scene, scene_path)``.

    Raises:
        ImageError: an unreadable film, one frame, frames of different sizes.
        ResumeError: ``job.resume`` with the checkpoint of another film or settings.
        FitError: a bad reference or settings.
    """
    job = TrackJob() if job is None else job
    out, texture, checkpoint = track_output_paths(path)
    read = read_film(film)
    frames = check_frames(read.frames)
    if not 0 <= job.reference < frames.shape[0]:
        from diffffd._errors import FitError

        raise FitError(
            f"--reference {job.reference} is not a frame of {film} (0..{frames.shape[0] - 1})."
        )
    reference = frames[job.reference].astype(np.float64)
    mesh = _mesh_on(reference, job)
    surface = Surface(mesh, levels=job.levels)
    fps = job.fps or read.fps
    digest = _digest(frames, mesh, job)
    start = _load_checkpoint(checkpoint, digest, surface, job, fps) if job.resume else None
    result = track(
        surface,
        frames,
        reference=job.reference,
        settings=job.settings,
        fps=fps,
        start=start,
        progress=progress,
        on_frame=lambda t, partial: _save_checkpoint(checkpoint, partial, digest),
    )
    picture = Path(image).resolve() if image is not None else texture.resolve()
    scene = result.scene(image=picture, keys=job.keys, tolerance=job.tolerance, method=job.method)
    with OutputSet() as outputs:
        save_scene(outputs.stage(out), scene)
        if image is None:
            ref = reference[:, :, 0] if reference.shape[2] == 1 else reference
            write_image(outputs.stage(texture), ref)
    checkpoint.unlink(missing_ok=True)
    return result, scene, out
