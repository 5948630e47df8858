"""The ``diffffd animate`` job and the editor's export: a scene's poses played as keyframes by
its :class:`~diffffd._scene.Playback` and written as a film."""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable

import numpy as np

from diffffd._animate import RenderSettings
from diffffd._errors import FileFormatError, KeyframeError
from diffffd._io.film import AnimationResult, FilmOptions, write_animation
from diffffd._io.images import read_image
from diffffd._puppet import Puppet
from diffffd._scene import Playback, Scene, playback_times
from diffffd._surface import Surface

__all__ = [
    "write_scene_animation",
    "playback_with",
    "changed_playback",
    "keys_past_film",
    "film_keyframes",
]

_PLAYBACK_FIELDS = tuple(f.name for f in dataclasses.fields(Playback))


def changed_playback(base: Playback, **changes) -> Playback:
    """``base`` with some fields changed, keeping the film's length where only the rate
    changes: a new ``fps`` without ``frames`` rescales a frame count (``frames / fps``
    seconds stay the same, so ``--fps 24`` on a 48-frame 12 fps film gives 96 frames, not 2 s
    of it); a new ``duration`` without ``frames`` drops the frame count (the duration decides
    it). ``None`` values in ``changes`` are the playback's own fields set to nothing (e.g.
    ``frames=None``: up to the duration or the last key).

    Examples:
        >>> from diffffd import Playback
        >>> pb = changed_playback(Playback(fps=12, frames=48), fps=24)
        >>> pb.fps, pb.frames
        (24.0, 96)
        >>> changed_playback(Playback(fps=12, frames=48), fps=6, frames=10).frames
        10
    """
    unknown = sorted(set(changes) - set(_PLAYBACK_FIELDS))
    if unknown:
        raise KeyframeError(f"unknown playback fields {unknown}; expected {_PLAYBACK_FIELDS}.")
    if "duration" in changes and "frames" not in changes:
        changes["frames"] = None
    if "fps" in changes and "frames" not in changes and base.frames is not None:
        fps = changes["fps"]
        if isinstance(fps, int | float) and fps > 0:  # (else Playback names the bad value)
            changes["frames"] = max(1, round(base.frames * float(fps) / base.fps))
    return dataclasses.replace(base, **changes)


def playback_with(scene: Scene | Puppet, **changes) -> Playback:
    """The scene's (or puppet's) playback (or the defaults) with some fields changed, as
    :func:`changed_playback` changes them (a new ``fps`` keeps the film's length).

    Examples:
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Playback, Scene
        >>> mesh = ControlMesh([[0, 0], [9, 0], [0, 9]], [[0, 1, 2]])
        >>> scene = Scene(mesh, playback=Playback(fps=12, frames=48, background="source"))
        >>> pb = playback_with(scene, duration=2.0)
        >>> pb.fps, pb.frames, pb.duration, pb.background
        (12.0, None, 2.0, 'source')
    """
    base = scene.playback if scene.playback is not None else Playback()
    return changed_playback(base, **changes)


def keys_past_film(keys, playback: Playback) -> str | None:
    """One line saying that the keys run past the end of the film ``playback`` gives (its
    frame count or duration stops before the last key), or ``None`` when they do not.

    Examples:
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Keyframes, Playback, Pose
        >>> mesh = ControlMesh([[0, 0], [9, 0], [0, 9]], [[0, 1, 2]])
        >>> keys = Keyframes(mesh, [Pose(time=0.0), Pose(time=3.0)])
        >>> keys_past_film(keys, Playback(fps=2, frames=4))
        'the keys run to 3 s but the film ends at 1.5 s (4 frames at 2 fps): the last 1.5 s are not played; 7 frames (--frames 7) or a 3 s duration (--duration 3) play them all.'
        >>> keys_past_film(keys, Playback(fps=2)) is None
        True
    """
    times = playback_times(keys, playback)
    last_key, end = float(keys.times[-1]), float(times[-1])
    if last_key <= end + 1e-9:
        return None
    t0 = float(keys.times[0])
    need = math.floor((last_key - t0) * playback.fps + 1e-9) + 1
    if t0 + (need - 1) / playback.fps < last_key - 1e-9:
        need += 1
    return (
        f"the keys run to {last_key:g} s but the film ends at {end:g} s ({len(times)} frames "
        f"at {playback.fps:g} fps): the last {last_key - end:g} s are not played; {need} frames "
        f"(--frames {need}) or a {last_key - t0:g} s duration (--duration {last_key - t0:g}) "
        "play them all."
    )


def film_keyframes(scene: Scene, playback: Playback):
    """The keyframes a film of ``scene`` plays (its poses; poses without times spread evenly
    over ``playback.duration``, else 1 s apart).

    Examples:
        >>> from diffffd import ControlMesh, Playback, Scene
        >>> mesh = ControlMesh([[0, 0], [9, 0], [0, 9]], [[0, 1, 2]])
        >>> scene = Scene(mesh, poses=[{}, {}, {}])
        >>> film_keyframes(scene, Playback(duration=4.0)).times.tolist()
        [0.0, 2.0, 4.0]
    """
    n_poses = len(scene.poses)
    spacing = 1.0
    if playback.duration is not None and n_poses > 1 and playback.duration > 0:
        spacing = playback.duration / (n_poses - 1)
    return scene.keyframes(method=playback.method, spacing=spacing)


def write_scene_animation(
    path: str | os.PathLike,
    scene: Scene,
    *,
    image=None,
    playback: Playback | None = None,
    render: RenderSettings | None = None,
    film: FilmOptions | None = None,
    progress: bool = True,
    on_frame: Callable[[int], None] | None = None,
) -> AnimationResult:
    """Play a scene's poses as keyframes and write the film (what ``diffffd animate`` and the
    editor's export do).

    ``playback`` (default: the scene's, else :class:`~diffffd._scene.Playback`'s defaults:
    24 fps up to the last pose, black, no antialiasing, cubic) decides the frame times, the
    background (``"source"``: the scene's picture behind), antialiasing, interpolation and fps.

    Args:
        path: ``*.gif``, ``*.mp4`` or a folder (see :func:`~diffffd._io.film.write_animation`).
        scene: a scene with poses (and an image unless ``image`` is given).
        image: the source image, an array or a path (default: read from ``scene.image``).
        playback: how the poses play (see :func:`playback_with` to change a few fields).
        render: batch size and ``vmap`` (its shape, background and antialias are the
            playback's).
        film: resume, frames folder, GIF/MP4 options (its ``fps`` is the playback's).
        progress, on_frame: as :func:`~diffffd._io.film.write_animation`.

    Raises:
        FileFormatError: the scene names no image and none is given.
        KeyframeError: no poses, bad times, a playback value out of range, too many frames.
        ImageError, DiffffdError: as :func:`~diffffd._io.film.write_animation`.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Playback, Pose, Scene
        >>> points = np.array([[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]])
        >>> mesh = ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> scene = Scene(mesh, levels=1, poses=[Pose(time=0.0), Pose(points + 2.0, time=1.0)],
        ...               playback=Playback(fps=3))
        >>> picture = np.linspace(0, 1, 256).reshape(16, 16)
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     result = write_scene_animation(Path(folder) / "a.gif", scene, image=picture,
        ...                                    progress=False)
        ...     result.n_frames
        4
    """
    pb = playback if playback is not None else (scene.playback or Playback())
    if image is None:
        if scene.image is None:
            raise FileFormatError("the scene names no image to animate; give it an image path.")
        image = scene.image
    if not hasattr(image, "shape"):
        image = read_image(image)
    image_np = np.asarray(image)
    keys = film_keyframes(scene, pb)
    poses = keys.sample(playback_times(keys, pb))
    render = render if render is not None else RenderSettings()
    render = dataclasses.replace(render, background=pb.background, antialias=pb.antialias)
    film = dataclasses.replace(film if film is not None else FilmOptions(), fps=pb.fps)
    surface = Surface(scene.mesh, levels=scene.levels)
    return write_animation(
        path,
        surface,
        image_np,
        poses,
        render=render,
        film=film,
        progress=progress,
        on_frame=on_frame,
    )
