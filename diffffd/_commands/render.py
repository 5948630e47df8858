"""The ``diffffd render`` job: one pose of a scene, rendered and written as an image."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from diffffd._animate import RenderSettings, render_scene
from diffffd._errors import DiffffdError, OutputError
from diffffd._io.images import read_image, write_image
from diffffd._scene import Scene

__all__ = ["write_scene_render", "scene_render_settings", "check_background_channels"]


def check_background_channels(background, channels: int, image_name: object) -> None:
    """Refuse a background of channel values that the image's channel count cannot take.

    Raises:
        DiffffdError: ``background`` is a tuple of neither 1 nor ``channels`` values.
    """
    if isinstance(background, tuple) and len(background) not in (1, channels):
        raise DiffffdError(
            f"the background has {len(background)} values but {image_name} has {channels} "
            f"channel(s); give 1 or {channels} values."
        )


def scene_render_settings(scene: Scene, render: RenderSettings | None) -> RenderSettings:
    """``render``, or the scene's playback look (background, antialias) when it has one.

    A field of ``render`` left at its default takes the playback's value, so a scene renders
    and animates on the same backdrop.
    """
    pb = scene.playback
    if render is None:
        render = RenderSettings()
    if pb is None:
        return render
    changes = {}
    if render.background is None and pb.background is not None:
        changes["background"] = pb.background
    return dataclasses.replace(render, **changes) if changes else render


def write_scene_render(
    scene: Scene,
    path: str | os.PathLike,
    *,
    image=None,
    pose: int | None = None,
    levels: int | None = None,
    render: RenderSettings | None = None,
    bits: int = 8,
) -> Path:
    """Render pose ``pose`` of ``scene`` (default the last; the rest pose without poses) on the
    image's grid and write it to ``path`` (what ``diffffd render`` does).

    Args:
        scene: the scene (its image is read unless ``image`` is given).
        image: the source image, a path or an array (default the scene's).
        pose: pose index (negative counts from the end).
        levels: subdivision levels (default the scene's).
        render: background and antialias (:class:`~diffffd._animate.RenderSettings`; a
            background left ``None`` takes the scene's playback background).
        bits: 8 or 16 (PNG only) bits per channel.

    Raises:
        KeyframeError: ``pose`` out of range (before any work).
        OutputError: 16 bits to a non-PNG path, or alpha to a JPEG.
        DiffffdError: the scene names no image; a background of the wrong channel count.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Pose, Scene, read_image
        >>> points = np.array([[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]])
        >>> mesh = ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> scene = Scene(mesh, levels=1, poses=[Pose(points + [2.0, 0.0])])
        >>> picture = np.linspace(0, 1, 256).reshape(16, 16)
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     out = write_scene_render(scene, Path(folder) / "posed.png", image=picture)
        ...     read_image(out).shape
        (16, 16)
    """
    path = Path(path)
    if bits == 16 and path.suffix.lower() != ".png":
        raise OutputError(f"{path}: 16 bits per channel need a .png output.")
    scene.pose(pose)  # checks the index before any work
    name = "the image" if image is not None else scene.image
    if image is None:
        if scene.image is None:
            raise DiffffdError("the scene names no image; pass --image PATH (image= in Python).")
        image = scene.image
    if not hasattr(image, "shape"):
        name, image = image, read_image(image)
    image = np.asarray(image)
    channels = 1 if image.ndim == 2 else image.shape[2]
    render = scene_render_settings(scene, render)
    check_background_channels(render.background, channels, name)
    if channels in (2, 4) and path.suffix.lower() in (".jpg", ".jpeg"):
        raise OutputError(
            f"{path}: JPEG cannot store the alpha channel of {name}; write a .png instead."
        )
    background = render.background
    if isinstance(background, tuple):
        background = np.asarray(background, dtype=np.float64)
    out = render_scene(
        scene, image, pose=pose, levels=levels, background=background, antialias=render.antialias
    )
    return write_image(path, out, bits=bits)
