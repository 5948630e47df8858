"""The ``diffffd mesh`` job: a control mesh for the object in an image file, written with its
overlay figure (both or neither)."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from diffffd._atomic import OutputSet
from diffffd._authoring import mesh_from_image, mesh_from_picture
from diffffd._authoring.picture import plain_background
from diffffd._io.figures import save_figure
from diffffd._io.images import read_image
from diffffd._io.meshfile import save_mesh
from diffffd._plot import mesh_overlay_figure
from diffffd._surface import Surface

__all__ = ["write_mesh_from_image", "auto_mesh", "meshes_whole", "PictureMeshReport"]


class PictureMeshReport:
    """What :func:`auto_mesh` built when it meshed the whole picture (a photograph)."""

    def __init__(self, mesh):
        self.n_points, self.n_triangles = mesh.n_points, mesh.n_triangles
        self.pinned = len(mesh.interpolating)

    def summary(self) -> str:
        return (
            f"{self.n_points} control points, {self.n_triangles} triangles over the whole "
            f"picture; its frame pinned ({self.pinned} border vertices, the corners included). "
            "For the object alone: --object (with --threshold / --dark)."
        )


def meshes_whole(picture, whole: bool | None, pin_border: bool | None = None, *, outline=None):
    """Whether :func:`auto_mesh` meshes ``picture`` whole: ``whole`` when given, else a
    photograph (no alpha, a background that is not plain) unless a cut-out is asked for (a
    threshold or ``dark`` object in ``outline``, or ``pin_border=False``).

    Examples:
        >>> import numpy as np
        >>> meshes_whole(np.random.default_rng(0).random((32, 40)), None)
        True
        >>> drawing = np.ones((32, 40))  # a dark box on a plain white background
        >>> drawing[8:24, 10:30] = 0.2
        >>> meshes_whole(drawing, None), meshes_whole(drawing, True)
        (False, True)
    """
    if whole is not None:
        return bool(whole)
    asked = outline is not None and (outline.threshold is not None or outline.dark)
    asked = asked or pin_border is False  # (a fitted, unpinned border)
    kw = {"threshold": outline.threshold, "dark": outline.dark} if outline else {}
    return not asked and not plain_background(picture, **kw)


def auto_mesh(picture, *, whole: bool | None = None, levels: int = 3, **options: Any):
    """``(mesh, report)`` for a picture, as ``diffffd mesh`` and the editor's Auto-mesh make
    it: the whole picture with a pinned frame (:func:`diffffd.mesh_from_picture`) for a
    photograph, the object's cut-out (:func:`diffffd.mesh_from_image`) for a picture with
    alpha or a plain background (:func:`~diffffd._authoring.picture.plain_background`), or
    as ``whole`` says (``False``: the cut-out, e.g. with a threshold or ``dark`` object).

    Examples:
        >>> import numpy as np
        >>> photo = np.random.default_rng(0).random((32, 40))
        >>> mesh, report = auto_mesh(photo, n_points=40)
        >>> type(report).__name__, float(mesh.points.max(axis=0)[0])
        ('PictureMeshReport', 39.5)
    """
    if meshes_whole(picture, whole, options.get("pin_border"), outline=options.get("outline")):
        mesh = mesh_from_picture(
            np.shape(picture), n_points=options.get("n_points", 500), seed=options.get("seed", 0)
        )
        if options.get("cuts"):
            from diffffd._authoring import cut

            for polyline in options["cuts"]:
                mesh = cut(mesh, polyline)
        return mesh, PictureMeshReport(mesh)
    return mesh_from_image(picture, levels=levels, **options)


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
        options: passed to :func:`auto_mesh` (``whole``) and :func:`diffffd.mesh_from_image`.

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
    mesh, report = auto_mesh(picture, levels=levels, **options)
    with OutputSet() as outputs:
        save_mesh(outputs.stage(path), mesh)
        if overlay is not None:
            fig = mesh_overlay_figure(mesh, image=picture, surface=Surface(mesh, levels=levels))
            save_figure(fig, outputs.stage(overlay))
    return mesh, report
