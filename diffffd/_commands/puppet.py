"""The puppet jobs of ``diffffd render`` and ``diffffd animate``: a 2.0 scene (a
:class:`~diffffd._puppet.Puppet`) rendered at one time, or played and written as a film."""

from __future__ import annotations

import dataclasses
import hashlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from diffffd._animate import RenderSettings
from diffffd._errors import OutputError
from diffffd._io.film import AnimationResult, FilmOptions, FrameJob, write_frames
from diffffd._io.images import write_image
from diffffd._puppet import Puppet, part_poses, puppet_times
from diffffd._rig import puppet_program_for, render_puppet
from diffffd._scene import Playback

__all__ = [
    "write_puppet_render",
    "write_puppet_animation",
    "puppet_render_settings",
    "write_puppet_fit",
    "open_puppet",
]


def puppet_render_settings(puppet: Puppet, render: RenderSettings | None) -> RenderSettings:
    """``render`` with the playback's background and antialias where it leaves them unset."""
    render = RenderSettings() if render is None else render
    pb = puppet.playback
    if pb is not None and render.background is None and pb.background is not None:
        render = dataclasses.replace(render, background=pb.background)
    return render


def write_puppet_render(
    puppet: Puppet,
    path: str | os.PathLike,
    *,
    time: float | None = None,
    render: RenderSettings | None = None,
    bits: int = 8,
) -> Path:
    """Render ``puppet`` at ``time`` (default: its first frame time) on its canvas and write
    it (what ``diffffd render`` does with a 2.0 scene).

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Part, Puppet, read_image
        >>> mesh = ControlMesh([[1, 1], [8, 1], [1, 8]], [[0, 1, 2]])
        >>> puppet = Puppet([Part("a", mesh, np.ones((10, 10)))], (10, 10), levels=1)
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     read_image(write_puppet_render(puppet, Path(folder) / "p.png")).shape
        (10, 10, 4)
    """
    path = Path(path)
    if bits == 16 and path.suffix.lower() != ".png":
        raise OutputError(f"{path}: 16 bits per channel need a .png output.")
    render = puppet_render_settings(puppet, render)
    t = float(puppet_times(puppet)[0]) if time is None else float(time)
    frame = next(iter(render_puppet(puppet, [t], render=render)))[1]
    if frame.shape[-1] == 4 and path.suffix.lower() in (".jpg", ".jpeg"):
        raise OutputError(f"{path}: JPEG cannot store alpha; write a .png or give a background.")
    return write_image(path, frame, bits=bits)


def _puppet_hash(puppet: Puppet, times: np.ndarray, render: RenderSettings, method: str) -> str:
    h = hashlib.sha256()
    for part in puppet.parts:
        h.update(
            repr(
                (part.name, part.offset, part.opacity, part.visible, part.parent, part.clip)
            ).encode()
        )
        for a in (
            part.mesh.points,
            part.mesh.triangles,
            part.mesh.tension,
            part.mesh.normal,
            part.mesh.layers,
            np.asarray(part.mesh.interpolating),
            part.image,
        ):
            a = np.ascontiguousarray(a)
            h.update(f"{a.dtype.str}{a.shape}".encode() + a.tobytes())
        for p in part.poses:
            h.update(repr((p.time, p.method)).encode())
            for a in (p.points, p.tension, p.normal):
                h.update(np.ascontiguousarray(a, np.float64).tobytes())
    h.update(repr([(k.time, k.order) for k in puppet.order_keys]).encode())
    h.update(
        repr((puppet.shape, puppet.levels, method, render.antialias, render.batch_size)).encode()
    )
    h.update(repr(np.asarray(render.background, dtype=object).tolist()).encode())
    h.update(np.ascontiguousarray(times, np.float64).tobytes())
    return h.hexdigest()


def write_puppet_animation(
    path: str | os.PathLike,
    puppet: Puppet,
    *,
    playback: Playback | None = None,
    render: RenderSettings | None = None,
    film: FilmOptions | None = None,
    progress: bool = True,
    on_frame: Callable[[int], None] | None = None,
) -> AnimationResult:
    """Play ``puppet`` by ``playback`` (default its own) and write the film (what
    ``diffffd animate`` does with a 2.0 scene): every part's keys interpolated, bound parts
    on their parents, the draw order switching at each order key.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Part, Playback, Pose, Puppet
        >>> mesh = ControlMesh([[1, 1], [8, 1], [1, 8]], [[0, 1, 2]])
        >>> part = Part("a", mesh, np.ones((10, 10)), poses=[Pose(time=0.0), Pose(mesh.points + 1, time=1.0)])
        >>> puppet = Puppet([part], (10, 10), levels=1, playback=Playback(fps=2))
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     write_puppet_animation(Path(folder) / "a.gif", puppet, progress=False).n_frames
        3
    """
    pb = playback if playback is not None else (puppet.playback or Playback())
    render = puppet_render_settings(puppet, render)
    render = dataclasses.replace(
        render,
        background=pb.background if pb.background is not None else render.background,
        antialias=pb.antialias,
    )
    film = dataclasses.replace(film if film is not None else FilmOptions(), fps=pb.fps)
    times = puppet_times(puppet, pb)
    program = puppet_program_for(puppet, [part_poses(p, times, pb.method) for p in puppet.parts])
    bg = render.background
    opaque = bg is not None and (
        np.size(bg) in (1, 3) or (np.size(bg) == 4 and np.asarray(bg)[3] >= 1)
    )
    pad = (
        np.round(np.clip(np.resize(np.asarray(bg, np.float64), 3), 0, 1) * 255).astype(np.uint8)
        if opaque
        else np.zeros(3, np.uint8)
    )
    digest = _puppet_hash(puppet, times, render, pb.method)

    def frames(todo):
        it = render_puppet(puppet, times[todo], render=render, program=program, method=pb.method)
        return ((todo[j], f) for j, f in it)

    job = FrameJob(len(times), digest, puppet.shape, pad)
    return write_frames(path, frames, job, film=film, progress=progress, on_frame=on_frame)


def write_puppet_fit(
    path: str | os.PathLike,
    puppet: Puppet,
    target: str | os.PathLike,
    *,
    parts: list[str] | None = None,
    time: float | None = None,
    settings: Any = None,
) -> tuple[Any, list[Path]]:
    """Fit ``puppet``'s pose of ``parts`` (default all) at ``time`` to the picture file
    ``target`` (:func:`diffffd.fit_puppet`) and write, all or none, the fitted 2.0 scene
    ``path`` (each fitted part keyed at that time; the fit's report in
    ``metadata["fit"]``), the fitted frame ``OUT_STEM.warped.png`` and its difference to the
    target ``OUT_STEM.diff.png`` (what ``diffffd fit --mesh PUPPET.json`` does). Returns the
    :class:`~diffffd.PuppetFitResult` and the paths written.
    """
    import warnings

    from diffffd._atomic import OutputSet
    from diffffd._commands.fit import _difference, fit_output_paths
    from diffffd._errors import FitWarning
    from diffffd._io.images import read_image
    from diffffd._io.puppetfile import save_puppet
    from diffffd._puppet_fit import fit_puppet

    picture = read_image(target)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FitWarning)  # the caller reports result.message
        result = fit_puppet(puppet, picture, parts=parts, time=time, settings=settings)
    report = {
        "target": str(Path(target).resolve()),
        "parts": [p.name for p in puppet.parts] if parts is None else list(parts),
        "time": result.time,
        "success": result.success,
        "steps": result.steps,
        "cost_start": result.cost_start,
        "cost": result.cost,
        "message": result.message,
    }
    fitted = dataclasses.replace(result.puppet, metadata={**puppet.metadata, "fit": report})
    background = None if picture.ndim == 3 and picture.shape[2] in (2, 4) else 0.0
    if settings is not None and getattr(settings, "background", None) is not None:
        background = settings.background
    render = puppet_render_settings(fitted, RenderSettings(background=background))
    frame = next(iter(render_puppet(fitted, [result.time], render=render)))[1]
    out, warped_path, diff_path = fit_output_paths(path)
    frame = np.clip(frame, 0.0, 1.0)
    with OutputSet() as outputs:  # the scene last (atomic itself: its pictures keep its stem)
        write_image(outputs.stage(warped_path), frame)
        write_image(outputs.stage(diff_path), _difference(frame, picture))
        save_puppet(out, fitted)
    return result, [out, warped_path, diff_path]


def open_puppet(path: str | os.PathLike, *, n_points: int = 120, levels: int = 3) -> Puppet:
    """The puppet of ``path``: a puppet scene (format 2.0, or a 1.x scene as a one-part
    puppet) loaded, or a layered picture (``.ora``, ``.psd``, a folder of pictures) made into
    one part per layer, meshed from its alpha (``n_points``, ``levels``: what
    :func:`~diffffd.puppet_from_layers` takes)."""
    from diffffd._io.layers import read_layers
    from diffffd._io.puppetfile import load_puppet
    from diffffd._puppet import puppet_from_layers

    path = Path(path)
    if path.suffix.lower() == ".json":
        return load_puppet(path)
    return puppet_from_layers(read_layers(path), n_points=n_points, levels=levels)
