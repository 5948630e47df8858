"""The ``diffffd mesh`` job: a control mesh for the object in an image file, written with its
overlay figure (both or neither)."""

from __future__ import annotations

import os
from typing import Any

from diffffd._atomic import OutputSet
from diffffd._authoring import mesh_from_image
from diffffd._io.figures import save_figure
from diffffd._io.images import read_image
from diffffd._io.meshfile import save_mesh
from diffffd._plot import mesh_overlay_figure
from diffffd._surface import Surface

__all__ = ["write_mesh_from_image"]


def write_mesh_from_image(
    image: str | os.PathLike,
    path: str | os.PathLike,
    *,
    overlay: str | os.PathLike | None = None,
    levels: int = 3,
    **options: Any,
):
    """Build a control mesh for the object in an image file and write it (what ``diffffd mesh``
    does): the mesh file ``path`` and, optionally, a figure of the mesh over the image at
    ``overlay`` -- both or neither (nothing is written if anything fails).

    Args:
        image: image file path.
        path: mesh file (JSON) to write.
        overlay: optional figure path (.png, .pdf, .svg, .jpg).
        levels: subdivision levels (of the border check and the overlay).
        options: passed to :func:`diffffd.mesh_from_image`.

    Returns:
        ``(mesh, report)`` as :func:`diffffd.mesh_from_image`.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import numpy as np
        >>> from diffffd import load_mesh, write_image
        >>> disc = np.zeros((48, 48, 4))
        >>> yy, xx = np.mgrid[:48, :48]
        >>> disc[(xx - 24) ** 2 + (yy - 24) ** 2 < 18**2] = 1.0
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     picture = write_image(Path(folder) / "disc.png", disc)
        ...     mesh, report = write_mesh_from_image(picture, Path(folder) / "disc.json",
        ...                                          n_points=40, levels=1)
        ...     load_mesh(Path(folder) / "disc.json").n_points == mesh.n_points
        True
    """
    picture = read_image(image)
    mesh, report = mesh_from_image(picture, levels=levels, **options)
    with OutputSet() as outputs:
        save_mesh(outputs.stage(path), mesh)
        if overlay is not None:
            fig = mesh_overlay_figure(mesh, image=picture, surface=Surface(mesh, levels=levels))
            save_figure(fig, outputs.stage(overlay))
    return mesh, report
