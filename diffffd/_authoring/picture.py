"""The whole picture as the object: a control mesh over the full image rectangle whose border
(every border vertex, the four corners included) is pinned, so that the rest pose covers every
pixel -- no black corners -- and a pose moves the picture inside a fixed frame.

This is the mesh a photograph wants (its "object" is everything in it); the object cut-out of
:func:`~diffffd._authoring.image.mesh_from_image` is for pictures with alpha or a plain
background. :func:`plain_background` tells the two apart.
"""

from __future__ import annotations

import math

import numpy as np

from diffffd._authoring.points import mesh_from_points
from diffffd._authoring.tagging import set_interpolating
from diffffd._errors import ImageError, MeshError
from diffffd._mesh import ControlMesh

__all__ = ["mesh_from_picture", "plain_background"]


def _spacing(w: int | float, h: int | float, n_points: int) -> float:
    """Lattice spacing ``s`` with about ``n_points`` points: ``w h / (0.866 s^2)`` inside and
    ``2 (w + h) / s`` on the border."""
    a, b = w * h / (math.sqrt(3) / 2), 2.0 * (w + h)
    u = (-b + math.sqrt(b * b + 4 * a * n_points)) / (2 * a)
    return 1.0 / u


def mesh_from_picture(shape, *, n_points: int = 500, seed: int = 0) -> ControlMesh:
    """A control mesh over a whole picture with a pinned frame.

    The border runs along the picture's rectangle ``(-0.5, -0.5)`` to ``(W - 0.5, H - 0.5)``
    (pixel edges), sampled evenly with the four corners among the samples; interior points lie
    on a jittered hexagonal lattice at least half a spacing from the border; every border
    vertex is interpolating, so the rest limit surface is the rectangle and covers every
    pixel.

    Args:
        shape: the picture's ``(H, W[, C])``, or the picture itself.
        n_points: about this many control points (>= 8).
        seed: seed of the lattice jitter.

    Raises:
        ImageError: a shape smaller than 2 x 2 pixels. MeshError: ``n_points`` < 8.

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> mesh = diffffd.mesh_from_picture((40, 50), n_points=60)
        >>> corners = [[-0.5, -0.5], [49.5, -0.5], [49.5, 39.5], [-0.5, 39.5]]
        >>> all(int(np.flatnonzero((mesh.points == c).all(axis=1))[0]) in mesh.interpolating
        ...     for c in corners)
        True
    """
    dims = np.shape(shape) if np.ndim(shape) > 1 else tuple(shape)
    h, w = (int(v) for v in dims[:2])
    if h < 2 or w < 2:
        raise ImageError(f"the picture is too small to mesh: {w} x {h} pixels.")
    if isinstance(n_points, bool) or not isinstance(n_points, int) or n_points < 8:
        raise MeshError(f"`n_points` must be an integer >= 8; got {n_points!r}.")
    s = _spacing(w, h, n_points)
    x0, y0, x1, y1 = -0.5, -0.5, w - 0.5, h - 0.5
    nx, ny = max(1, round(w / s)), max(1, round(h / s))
    xs, ys = np.linspace(x0, x1, nx + 1), np.linspace(y0, y1, ny + 1)
    border = (
        [(x, y0) for x in xs[:-1]]
        + [(x1, y) for y in ys[:-1]]
        + [(x, y1) for x in xs[:0:-1]]
        + [(x0, y) for y in ys[:0:-1]]
    )
    rng = np.random.default_rng(seed)
    dy = s * math.sqrt(3) / 2
    inner = []
    for j, y in enumerate(np.arange(y0 + dy, y1 - 0.5 * s + 1e-9, dy)):
        for x in np.arange(x0 + (s if j % 2 == 0 else 0.5 * s), x1 - 0.5 * s + 1e-9, s):
            inner.append((x, y) + rng.uniform(-0.15, 0.15, 2) * s)
    points = np.array(border + inner, dtype=np.float64).reshape(-1, 2)
    mesh = mesh_from_points(points)
    return set_interpolating(mesh, list(range(len(border))))


def plain_background(image, *, threshold: float | None = None, dark: bool = False) -> bool:
    """Whether a picture shows an object on a plain background (a cut-out of it makes
    sense): it has alpha, or the pixels outside its :func:`object_mask` vary little (standard
    deviation of their grey level under 0.05) and the mask is one piece. A photograph, whose
    threshold mask falls apart and whose background is textured, is not.

    Examples:
        >>> import numpy as np
        >>> yy, xx = np.mgrid[:40, :40]
        >>> disk = np.where((xx - 20) ** 2 + (yy - 20) ** 2 < 15**2, 0.8, 0.0)
        >>> plain_background(disk), plain_background(np.random.default_rng(0).random((40, 40)))
        (True, False)
    """
    from scipy import ndimage

    from diffffd._authoring.image import object_mask

    img = np.asarray(image)
    if img.dtype == bool or (img.ndim == 3 and img.shape[2] in (2, 4)):
        return True
    a = img.astype(np.float64)
    if np.issubdtype(img.dtype, np.integer):
        a = a / np.iinfo(img.dtype).max
    grey = a if a.ndim == 2 else a[..., :3].mean(axis=2) if a.shape[2] >= 3 else a[..., 0]
    try:
        mask = object_mask(img, threshold=threshold, dark=dark)
    except ImageError:
        return False
    outside = grey[~mask]
    if outside.size == 0:
        return False
    _, parts = ndimage.label(mask)
    return bool(outside.std() < 0.05 and parts == 1)
