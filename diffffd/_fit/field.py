"""Dense displacement fields of a fitted pose, for other tools (docs/method.md §Pull warp).

A fit moves every rest (source) point ``p`` to ``phi(p)`` (the deformed limit surface). On pixel
grids, with the pixel-centre convention (pixel ``(i, j)`` is the point ``(x, y) = (j, i)``):

- ``source_to_target (H, W, 2)``: ``phi(p) - p`` at each source pixel ``p`` inside the rest
  surface (``source_valid``);
- ``target_to_source (Ht, Wt, 2)``: ``phi^-1(q) - q`` at each target pixel ``q`` inside the
  deformed surface (``target_valid``; where deformed triangles overlap, the lowest finest
  triangle index wins, and folded triangles are skipped).

:meth:`DisplacementField.inverse_map` is the callable ``skimage.transform.warp`` takes as
``inverse_map`` (output ``(col, row)`` -> input ``(col, row)``), so
``warp(source, field.inverse_map, output_shape=target.shape)`` resamples the source onto the
target grid like the fitted render; :meth:`DisplacementField.to_sitk` gives the same map as a
SimpleITK ``DisplacementFieldTransform`` (target points -> source points, what
``sitk.Resample(source, target_grid, transform)`` expects).
"""

from __future__ import annotations

import dataclasses
import functools
import os

import numpy as np
from jaxtyping import Bool, Float, Real

from diffffd._errors import FitError
from diffffd._locate import locate_pixels, pixel_rows
from diffffd._surface import Surface
from diffffd._typing import AnyArray, ArrayInput

__all__ = ["DisplacementField", "displacement_field"]


def _nearest_filled(d: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``d`` with invalid pixels set to the nearest valid pixel's value (zero if none)."""
    if valid.all():
        return d
    if not valid.any():
        return np.zeros_like(d)
    from scipy.ndimage import distance_transform_edt

    _, (ii, jj) = distance_transform_edt(~valid, return_indices=True)
    return d[ii, jj]


def _bilinear(field: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``field (H, W, 2)`` at ``(x, y)``, border extended."""
    h, w = field.shape[:2]
    x = np.clip(x, 0.0, w - 1.0)
    y = np.clip(y, 0.0, h - 1.0)
    x0 = np.clip(np.floor(x), 0, max(w - 2, 0)).astype(np.int64)
    y0 = np.clip(np.floor(y), 0, max(h - 2, 0)).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    top = field[y0, x0] + fx * (field[y0, x1] - field[y0, x0])
    bottom = field[y1, x0] + fx * (field[y1, x1] - field[y1, x0])
    return top + fy * (bottom - top)


@dataclasses.dataclass(frozen=True, eq=False)
class DisplacementField:
    """The displacement of a fitted pose on the source and target pixel grids.

    Attributes:
        source_to_target: ``(H, W, 2)`` ``phi(p) - p`` (pixels, ``(dx, dy)``), 0 where invalid.
        source_valid: ``(H, W)`` bool, source pixels inside the rest surface.
        target_to_source: ``(Ht, Wt, 2)`` ``phi^-1(q) - q``, 0 where invalid.
        target_valid: ``(Ht, Wt)`` bool, target pixels inside the deformed surface.

    Made by :func:`diffffd.displacement_field` or :meth:`diffffd.FitResult.field`.

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> mesh = diffffd.ControlMesh(
        ...     [[-4.0, -4.0], [12.0, -4.0], [-4.0, 12.0], [12.0, 12.0]], [[0, 1, 3], [0, 3, 2]]
        ... )
        >>> surface = diffffd.Surface(mesh, levels=1)
        >>> field = diffffd.displacement_field(surface, mesh.points + [1.0, 0.0], shape=(8, 8))
        >>> bool(field.source_valid.all()), bool(field.target_valid[:, 1:].all())
        (True, True)
        >>> np.round(field.inverse_map([[5.0, 4.0]]), 3).tolist()  # target -> source points
        [[4.0, 4.0]]
    """

    source_to_target: Float[np.ndarray, "H W 2"]
    source_valid: Bool[np.ndarray, "H W"]
    target_to_source: Float[np.ndarray, "Ht Wt 2"]
    target_valid: Bool[np.ndarray, "Ht Wt"]

    @functools.cached_property
    def _inverse_filled(self) -> np.ndarray:
        return _nearest_filled(self.target_to_source, self.target_valid)

    def inverse_map(self, coords: Real[AnyArray, "K 2"] | ArrayInput) -> Float[np.ndarray, "K 2"]:
        """Target ``(x, y)`` = ``(col, row)`` points ``(K, 2)`` -> source points ``(K, 2)``.

        The callable ``skimage.transform.warp(source, field.inverse_map)`` wants. The
        displacement is interpolated bilinearly between target pixel centres; outside the
        deformed surface it is extended from the nearest valid pixel.
        """
        c = np.asarray(coords, dtype=np.float64)
        return c + _bilinear(self._inverse_filled, c[:, 0], c[:, 1])

    def to_sitk(self):
        """A SimpleITK ``DisplacementFieldTransform`` (target points -> source points).

        Physical point ``(x, y)`` is pixel ``(row y, col x)`` (origin 0, spacing 1). Use it
        with ``sitk.Resample(source_image, target_image, transform, sitk.sitkLinear)``.
        Needs SimpleITK (``pip install SimpleITK``).
        """
        try:
            import SimpleITK as sitk
        except ImportError:  # pragma: no cover - depends on the environment
            raise FitError("to_sitk() needs SimpleITK: pip install SimpleITK") from None
        img = sitk.GetImageFromArray(self._inverse_filled.astype(np.float64), isVector=True)
        return sitk.DisplacementFieldTransform(img)

    def save(self, path: str | os.PathLike) -> None:
        """Write the field as ``.npz`` (atomically): the four arrays plus ``convention``."""
        import io

        from diffffd._atomic import write_bytes_atomic

        buf = io.BytesIO()
        np.savez_compressed(
            buf,
            source_to_target=self.source_to_target,
            source_valid=self.source_valid,
            target_to_source=self.target_to_source,
            target_valid=self.target_valid,
            convention=np.asarray(
                "displacements (dx, dy) in pixels; pixel (i, j) is the point (x, y) = (j, i); "
                "source_to_target[i, j] = phi(p) - p, target_to_source[i, j] = phi^-1(q) - q"
            ),
        )
        write_bytes_atomic(path, buf.getvalue(), error=FitError)


def displacement_field(
    surface: Surface,
    points: Real[AnyArray, "n 2"] | ArrayInput,
    *,
    tension: Real[AnyArray, " k"] | ArrayInput | None = None,
    normal: Real[AnyArray, " k"] | ArrayInput | None = None,
    shape: tuple[int, ...],
    target_shape: tuple[int, ...] | None = None,
) -> DisplacementField:
    """The :class:`DisplacementField` of the pose ``(points, tension, normal)`` of ``surface``.

    Args:
        surface: the rest surface (rest pose in source pixels).
        points, tension, normal: the pose (e.g. a :class:`FitResult`'s).
        shape: ``(H, W)`` of the source grid.
        target_shape: ``(Ht, Wt)`` of the target grid (default ``shape``).

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> mesh = diffffd.ControlMesh(
        ...     [[-4.0, -4.0], [12.0, -4.0], [-4.0, 12.0], [12.0, 12.0]], [[0, 1, 3], [0, 3, 2]]
        ... )
        >>> surface = diffffd.Surface(mesh, levels=1)
        >>> field = diffffd.displacement_field(surface, mesh.points + [1.0, 0.0], shape=(8, 8))
        >>> field.source_to_target.shape, field.target_to_source.shape
        ((8, 8, 2), (8, 8, 2))
        >>> np.round(field.source_to_target[3, 5], 3).tolist()  # (dx, dy) px
        [1.0, 0.0]
    """
    shape = tuple(int(s) for s in tuple(shape)[:2])
    target_shape = shape if target_shape is None else tuple(int(s) for s in target_shape[:2])
    finest = surface.evaluate_numpy(points, tension=tension, normal=normal)  # host, no JAX
    rest = np.asarray(surface.rest, np.float64)
    tri = np.asarray(surface.triangles)
    pix, vertices, w_ = pixel_rows(rest, tri, shape)
    fwd = np.zeros((shape[0] * shape[1], 2))
    valid = np.zeros(shape[0] * shape[1], bool)
    fwd[pix] = np.einsum("pk,pkd->pd", w_, finest[vertices])
    fwd[pix] -= np.stack([pix % shape[1], pix // shape[1]], axis=1).astype(np.float64)
    valid[pix] = True
    # Inverse: locate target pixel centres in the deformed mesh (unfolded triangles only).
    x = finest[tri]
    e1, e2 = x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]
    keep = (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) > 0
    ok = np.all(np.isfinite(finest))
    inv = np.zeros((target_shape[0] * target_shape[1], 2))
    tvalid = np.zeros(target_shape[0] * target_shape[1], bool)
    if ok and keep.any():
        kept = tri[keep]
        loc = locate_pixels(target_shape, finest, kept)
        p = np.flatnonzero(loc.inside)
        src = np.einsum("pk,pkd->pd", loc.barycentric[p], rest[kept[loc.triangle[p]]])
        q = np.stack([p % target_shape[1], p // target_shape[1]], axis=1).astype(np.float64)
        inv[p] = src - q
        tvalid[p] = True
    return DisplacementField(
        fwd.reshape(*shape, 2),
        valid.reshape(shape),
        inv.reshape(*target_shape, 2),
        tvalid.reshape(target_shape),
    )
