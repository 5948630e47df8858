"""The ``diffffd animate`` job and the editor's export: a scene's poses played as keyframes by
its :class:`~diffffd._scene.Playback` and written as a film."""

from __future__ import annotations

import dataclasses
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

__all__ = ["write_scene_animation", "playback_with"]

_PLAYBACK_FIELDS = tuple(f.name for f in dataclasses.fields(Playback))


def playback_with(scene: Scene | Puppet, **changes) -> Playback:
    """The scene's (or puppet's) playback (or the defaults) with some fields changed; a new ``duration``
    without ``frames`` also drops the playback's frame count (the duration decides it).

    Examples:
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Playback, Scene
        >>> mesh = ControlMesh([[0, 0], [9, 0], [0, 9]], [[0, 1, 2]])
        >>> scene = Scene(mesh, playback=Playback(fps=12, frames=48, background="source"))
        >>> pb = playback_with(scene, duration=2.0)
        >>> pb.fps, pb.frames, pb.duration, pb.background
        (12.0, None, 2.0, 'source')
    """
    unknown = sorted(set(changes) - set(_PLAYBACK_FIELDS))
    if unknown:
        raise KeyframeError(f"unknown playback fields {unknown}; expected {_PLAYBACK_FIELDS}.")
    base = scene.playback if scene.playback is not None else Playback()
    if "duration" in changes and "frames" not in changes:
        changes["frames"] = None
    return dataclasses.replace(base, **changes)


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
    n_poses = len(scene.poses)
    spacing = 1.0
    if pb.duration is not None and n_poses > 1 and pb.duration > 0:
        spacing = pb.duration / (n_poses - 1)
    keys = scene.keyframes(method=pb.method, spacing=spacing)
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
