"""The ``diffffd export`` job and the editor's Export to a ``.glb``: a scene's film (its poses
played by its :class:`~diffffd._scene.Playback`, the frames ``diffffd animate`` renders) baked
into a glTF 2.0 file (:mod:`diffffd._io.gltf`) that engines play."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from diffffd._errors import FileFormatError
from diffffd._io.gltf import write_gltf
from diffffd._io.images import read_image
from diffffd._scene import Playback, Scene, playback_times
from diffffd._surface import Surface

__all__ = ["GltfResult", "finest_frames", "write_scene_gltf"]


@dataclasses.dataclass(frozen=True)
class GltfResult:
    """What :func:`write_scene_gltf` wrote.

    Attributes:
        path: the ``.glb`` file.
        n_frames: frames baked (morph targets).
        times: ``(T,)`` their times in seconds (as the scene's keys count them).
        n_vertices: finest vertices of the mesh.
    """

    path: Path
    n_frames: int
    times: np.ndarray
    n_vertices: int


def finest_frames(surface: Surface, poses, on_frame: Callable[[int], None] | None = None):
    """``(T, N, 2)`` finest positions of a :class:`~diffffd.PoseBatch` on the host (the
    surface's limit stencil times the ghost-extended control points: the map
    :meth:`~diffffd.Surface.evaluate` applies, without compiling anything)."""
    csr = surface.limit_stencil.to_csr()
    out = np.empty((len(poses), surface.n_vertices, 2), dtype=np.float64)
    for i in range(len(poses)):
        ext = surface.extended_points_numpy(
            poses.points[i], tension=poses.tension[i], normal=poses.normal[i]
        )
        out[i] = csr @ ext
        if on_frame is not None:
            on_frame(i)
    return out


def write_scene_gltf(
    path: str | os.PathLike,
    scene: Scene,
    *,
    image=None,
    playback: Playback | None = None,
    on_frame: Callable[[int], None] | None = None,
) -> GltfResult:
    """Bake the film of ``scene`` into a ``.glb`` (what ``diffffd export`` and the editor's
    Export to a ``.glb`` do): the frames ``diffffd animate`` renders (same keys, times and
    surface), as morph targets of the textured finest mesh with a ``weights`` animation.

    Args:
        path: the ``.glb`` file (written atomically).
        scene: a scene with poses (and an image unless ``image`` is given).
        image: the picture, an array or a path (default: ``scene.image``).
        playback: how the poses play (default: the scene's, else the defaults); its
            background and antialiasing are the engine's business and not stored.
        on_frame: called with each frame's index once its positions are computed.

    Raises:
        FileFormatError: the scene names no image and none is given.
        KeyframeError: no poses, bad times, too many frames.
        OutputError: ``path`` is not a ``.glb``.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Playback, Pose, Scene
        >>> points = np.array([[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]])
        >>> mesh = ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> scene = Scene(mesh, levels=1, poses=[Pose(time=0.0), Pose(points + 2.0, time=1.0)],
        ...               playback=Playback(fps=3))
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     result = write_scene_gltf(Path(folder) / "film.glb", scene, image=np.ones((16, 16)))
        >>> result.n_frames, result.times.tolist()[:2]
        (4, [0.0, 0.3333333333333333])
    """
    from diffffd._commands.film import film_keyframes

    pb = playback if playback is not None else (scene.playback or Playback())
    if image is None:
        if scene.image is None:
            raise FileFormatError("the scene names no image to export; give it an image path.")
        image = scene.image
    if not hasattr(image, "shape"):
        image = read_image(image)
    keys = film_keyframes(scene, pb)
    times = playback_times(keys, pb)
    surface = Surface(scene.mesh, levels=scene.levels)
    frames = finest_frames(surface, keys.sample(times), on_frame)
    out = write_gltf(path, surface, np.asarray(image), frames, times)
    return GltfResult(out, len(times), np.asarray(times), surface.n_vertices)
