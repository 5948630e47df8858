"""The ``diffffd show`` job: a mesh, or one pose of a scene, drawn over its image."""

from __future__ import annotations

import os
import warnings

from diffffd._animate import render_scene
from diffffd._errors import DiffffdError, FoldWarning
from diffffd._io.figures import save_figure
from diffffd._io.images import read_image
from diffffd._io.meshfile import load_scene_or_mesh
from diffffd._plot import OverlayStyle, mesh_overlay_figure
from diffffd._scene import Scene
from diffffd._surface import Surface

__all__ = ["write_overlay"]


def write_overlay(
    source: Scene | str | os.PathLike,
    path: str | os.PathLike,
    *,
    image=None,
    pose: int | None = None,
    levels: int | None = None,
    width: float | int = 6.0,
    dpi: float | int = 150.0,
    style: OverlayStyle | None = None,
) -> str | None:
    """Draw a mesh or scene file (what ``diffffd show`` does) and write the figure to ``path``.

    Args:
        source: a mesh or scene file path, or a :class:`diffffd.Scene`.
        image: image path (or array) to draw under; default the scene's image.
        pose: draw the scene's pose ``pose`` (its control points over the image rendered in
            that pose); default the rest mesh over the image.
        levels: subdivision levels for the limit border and ghosts (default the scene's).
        width, dpi: figure width in inches and resolution.
        style: what to draw and how (:class:`~diffffd._plot.OverlayStyle`).

    Returns:
        ``None``, or a warning when the limit surface cannot be built (then only the control
        mesh is drawn, and the figure is still written).

    Raises:
        FileFormatError, ImageError, KeyframeError: bad file, image or pose index.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Scene
        >>> points = np.array([[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]])
        >>> mesh = ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     print(write_overlay(Scene(mesh, levels=1), Path(folder) / "mesh.png", dpi=30))
        ...     (Path(folder) / "mesh.png").is_file()
        None
        True
    """
    scene = source if isinstance(source, Scene) else load_scene_or_mesh(source)
    posed = None if pose is None else scene.pose(pose)  # checks the index before any work
    image = scene.image if image is None else image
    if image is not None and not hasattr(image, "shape"):
        image = read_image(image)
    levels = scene.levels if levels is None else levels
    warning = None
    try:
        surface = Surface(scene.mesh, levels=levels)
    except DiffffdError as exc:
        warning = f"no limit surface ({exc}); drawing the control mesh only."
        surface = None
    extra = {}
    if posed is not None:
        extra = dict(points=posed.points, tension=posed.tension, normal=posed.normal)
        if image is not None and surface is not None:
            image = render_scene(scene, image, pose=pose, levels=levels, background="source")
        elif surface is not None:
            limit = surface.evaluate(posed.points, tension=posed.tension, normal=posed.normal)
            folded = surface.fold_message(limit)
            if folded:
                warnings.warn(folded, FoldWarning, stacklevel=2)
    fig = mesh_overlay_figure(
        scene.mesh, image=image, surface=surface, width=width, dpi=dpi, style=style, **extra
    )
    save_figure(fig, path)
    return warning
