"""The data terms of the general fit :func:`diffffd.fit` (docs/method.md §Fitting energies).

Each is a small immutable description (what to compare, and its weight); the fit turns it into
residual modules (:mod:`diffffd._fit.residuals`) for the surface and pyramid level at hand.
Weights multiply the term's *mean* squared residual, so they do not depend on how many
landmarks, vertices or pixels the term has.
"""

from __future__ import annotations

import dataclasses
from typing import Any

__all__ = ["LandmarkTerm", "PoseTerm", "ImageTerm"]


@dataclasses.dataclass(frozen=True, eq=False)
class LandmarkTerm:
    """Deformed source landmarks should hit target points.

    Attributes:
        source_points: ``(P, 2)`` points on the object in the source (rest) image, pixels.
        target_points: ``(P, 2)`` where each should go, pixels.
        weight: weight of the mean squared landmark error (px^2).
        weights: optional ``(P,)`` non-negative per-landmark weights.
    """

    source_points: Any
    target_points: Any
    weight: float | int = 1.0
    weights: Any = None


@dataclasses.dataclass(frozen=True, eq=False)
class PoseTerm:
    """Finest limit positions should match a target pose.

    Attributes:
        target_positions: ``(V, 2)`` target positions (pixels) of ``vertices``.
        vertices: ``(V,)`` finest vertex indices (default: all, in order).
        weight: weight of the mean squared position error (px^2).
        weights: optional ``(V,)`` per-vertex weights.
    """

    target_positions: Any
    vertices: Any = None
    weight: float | int = 1.0
    weights: Any = None


@dataclasses.dataclass(frozen=True, eq=False)
class ImageTerm:
    """The source image, pulled back through the deformation, should match the target.

    Attributes:
        source, target: float images ``(H, W)`` or ``(H, W, C)`` in [0, 1] (each in its own
            pixel grid; they may differ in size).
        weight: weight of the mean photometric penalty (intensity^2).
        penalty: ``"l2"`` (least squares), ``"charbonnier"`` or ``"huber"`` (robust: an
            outlier pixel -- occluded, changed -- pulls with a force bounded by
            ``penalty_scale`` instead of its residual), or ``"cauchy"`` (redescending: an
            outlier's force falls as its residual grows; recommended for occlusions, with
            ``penalty_scale="auto"``); see :func:`diffffd._fit.residuals.robust_residual`.
        penalty_scale: where the robust penalty leaves its quadratic part (intensity), or
            ``"auto"`` (host solvers): four robust standard deviations of the residuals at the
            start of each pyramid level (``4 * 1.4826 * median``).
        pixel_weights: optional ``(H, W)`` non-negative weights on the source grid (0 ignores a
            pixel), multiplied with ``source_alpha``.
        source_alpha, target_alpha: optional ``(H, W)`` alpha images in [0, 1]. With
            ``source_alpha``, pixels are weighted by it; with both, a silhouette term
            ``mask * mean_p (target_alpha(q_p) - source_alpha_p)^2`` pulls the object inside
            the target silhouette.
        mask: weight of the silhouette term.
        image_gradient: ``"central"`` (the Jacobian interpolates central-difference image
            gradients, continuous in position) or ``"bilinear"`` (the exact derivative of the
            bilinear samples).
    """

    source: Any
    target: Any
    weight: float | int = 1.0
    penalty: str = "l2"
    penalty_scale: float | int | str = 0.05
    pixel_weights: Any = None
    source_alpha: Any = None
    target_alpha: Any = None
    mask: float | int = 1.0
    image_gradient: str = "central"
