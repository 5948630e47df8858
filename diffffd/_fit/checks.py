"""Whether an image fit did what it claims (docs/method.md §Results): checks of its inputs and
of its outcome, in plain words, made on the host after the solve.

A fit can converge (the solver stops with a small step) and still be nonsense: the warped
source folds over itself, the photometric error hardly fell, or the pictures and the mesh do
not belong together (another size, a mesh made for another picture). :func:`fit_checks` finds
these; :func:`fit_pyramid <diffffd._fit.image.fit_pyramid>` issues each as a
:class:`~diffffd.FitWarning`, lists it in ``FitResult.warnings`` and reports
``success=False``.

The photometric error is the mean absolute intensity difference, over the object's source
pixels (weighted by the source alpha), between a source pixel and the target sampled
bilinearly where the pose puts it -- the fit's own pull-warp residual, at the finest pyramid
level, before (the start pose) and after.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = [
    "fit_checks",
    "photometric_error",
    "IMPROVEMENT",
    "NOISE",
    "OFF_IMAGE",
    "BARELY_IMPROVED",
]

#: A fit whose photometric error fell by less than this fraction has "barely improved".
IMPROVEMENT = 0.1
#: ... unless its error at the start was below this (mean absolute intensity): already
#: aligned pictures have nothing to improve.
NOISE = 0.02
#: How the "barely improved" warning begins (a caller that judges the outcome by its own
#: measure, e.g. ``diffffd track`` from a predicted start, may set this one warning aside).
BARELY_IMPROVED = "the photometric error barely improved"
#: Rest control points beyond the source image by more than this fraction of its larger
#: side: a mesh made for another picture (a margin around the picture is not). A mesh whose
#: frame is exactly a whole picture of another size (``diffffd mesh`` of another picture:
#: corners at ``(-0.5, -0.5)`` and ``(W' - 0.5, H' - 0.5)``) is one too.
OFF_IMAGE = 0.5


def _finest(surface, points, tension, normal) -> np.ndarray:
    ext = surface.extended_points_numpy(points, tension=tension, normal=normal)
    return np.asarray(surface.limit_stencil.to_csr() @ ext, dtype=np.float64)


def photometric_error(level, points, tension, normal) -> tuple[float, float]:
    """``(error, on target)``: the mean absolute difference between the object's source
    pixels and the target where the
    pose ``(points, tension, normal)`` puts them, on one pyramid level (a
    :class:`~diffffd._fit.image.LevelData`), over the pixels it puts on the target (1 when
    it puts none there), and the (weighted) fraction of the pixels it puts there."""
    surface = level.setup.surface
    finest = _finest(surface, points, tension, normal)
    rows = level.rows
    xy = np.einsum("pk,pkd->pd", np.asarray(rows.weights), finest[np.asarray(rows.vertices)])
    q = (xy + 0.5) / level.scale - 0.5  # full-resolution target pixels -> this level's
    target = np.asarray(level.photometric.target, dtype=np.float64)
    h, w = target.shape[:2]
    coords = [q[:, 1], q[:, 0]]
    sampled = np.stack(
        [
            ndimage.map_coordinates(target[..., c], coords, order=1, mode="nearest")
            for c in range(target.shape[2])
        ],  # fmt: skip
        axis=1,
    )
    diff = np.abs(sampled - np.asarray(level.photometric.values)).mean(axis=1)
    inside = (q[:, 0] >= -0.5) & (q[:, 0] <= w - 0.5) & (q[:, 1] >= -0.5) & (q[:, 1] <= h - 0.5)
    weights = np.abs(np.asarray(level.photometric.weights, dtype=np.float64))
    on = weights * inside
    total = float(on.sum())
    error = float((on * diff).sum() / total) if total > 0 else 1.0
    return error, total / max(float(weights.sum()), 1e-300)


def _input_warnings(surface, source_shape, target_shape) -> list[str]:
    out = []
    if tuple(source_shape) != tuple(target_shape):
        out.append(
            f"the source is {source_shape[1]}x{source_shape[0]} px but the target "
            f"{target_shape[1]}x{target_shape[0]} px: pictures of one object to register have "
            "the same size (resize one, or crop both to the same frame)."
        )
    points = np.asarray(surface.mesh.points, dtype=np.float64)
    lo, hi = points.min(axis=0), points.max(axis=0)
    h, w = source_shape
    beyond = max(-0.5 - lo[0], -0.5 - lo[1], hi[0] - (w - 0.5), hi[1] - (h - 0.5))
    size = (round(hi[0] + 0.5), round(hi[1] + 0.5))
    frame = np.allclose(lo, -0.5, atol=1e-6) and np.allclose(hi + 0.5, size, atol=1e-6)
    other_frame = frame and size != (w, h)
    if other_frame or beyond > OFF_IMAGE * max(h, w):
        how = (
            f"the frame of a whole {size[0]}x{size[1]} px picture"
            if other_frame
            else f"{beyond:.1f} px beyond the source"
        )
        out.append(
            f"the mesh spans x {lo[0]:.1f}..{hi[0]:.1f}, y {lo[1]:.1f}..{hi[1]:.1f} ({how}) on "
            f"a {w}x{h} px source: it was made for another picture (or size); mesh this source "
            "(diffffd mesh SOURCE) or resize it to the mesh's."
        )
    return out


def fit_checks(finest_level, start, end, *, source_shape, target_shape) -> list[str]:
    """The plain-words reasons why a fit did not achieve what it claims (empty: none).

    Args:
        finest_level: the finest pyramid level of the fit
            (:class:`~diffffd._fit.image.LevelData`; its surface is the fitted one).
        start, end: ``(points, tension, normal)`` of the start pose and of the fitted pose.
        source_shape, target_shape: ``(H, W)`` of the full-resolution pictures.

    Returns:
        Messages about the inputs (sizes that differ, a mesh beyond the source) and the
        outcome (new folds, an error that hardly fell).
    """
    surface = finest_level.setup.surface
    out = _input_warnings(surface, source_shape, target_shape)
    rest_folds = set(surface.folds(np.asarray(surface.rest)).tolist())
    folds = [f for f in surface.folds(_finest(surface, *end)).tolist() if f not in rest_folds]
    if folds:
        parents = np.unique(np.asarray(surface.face_parent)[folds])
        out.append(
            f"the fitted pose folds the surface over itself ({len(folds)} finest triangles, in "
            f"control triangles {', '.join(map(str, parents[:8].tolist()))}"
            f"{' ...' if parents.size > 8 else ''}): the pictures may not show the same object; "
            "raise `foldover` or `smoothness`, or add landmarks."
        )
    e0, _ = photometric_error(finest_level, *start)
    e1, on = photometric_error(finest_level, *end)
    if on < 0.5:
        out.append(
            f"the fitted pose puts {100 * (1 - on):.0f} % of the object's pixels off the "
            "target picture: the pictures may not show the same object, or the start is too "
            "far off (add landmarks)."
        )
    if e0 > NOISE and e1 > (1.0 - IMPROVEMENT) * e0:
        change = (
            f"{100 * (1 - e1 / e0):.0f} % less" if e1 < e0 else f"{100 * (e1 / e0 - 1):.0f} % more"
        )
        out.append(
            f"{BARELY_IMPROVED} (mean absolute difference {e0:.3f} at the "
            f"start, {e1:.3f} fitted, {change}): the pictures may not show the same object, or "
            "the start is too far off (add landmarks, more pyramid levels)."
        )
    return out
