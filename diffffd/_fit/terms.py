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

    :func:`diffffd.fit_landmarks` builds one from its ``source_points``, ``target_points`` and
    ``weights`` (``weight=1``); :func:`diffffd.fit_image` from ``landmarks=(source_points,
    target_points)`` with ``weight=landmark_weight``.

    Attributes:
        source_points: ``(P, 2)`` points on the object in the source (rest) image, pixels;
            located in the rest limit surface (texture coordinates) once, on the host (a point
            outside it is a :class:`~diffffd.FitError` naming the landmark).
        target_points: ``(P, 2)`` where each should go, pixels.
        weight: weight of the mean squared landmark error (px^2).
        weights: optional ``(P,)`` non-negative per-landmark weights (default 1).

    Examples:
        >>> import diffffd
        >>> mesh = diffffd.ControlMesh(
        ...     [[0.0, 0.0], [20.0, 0.0], [0.0, 20.0], [20.0, 20.0]], [[0, 1, 3], [0, 3, 2]]
        ... )
        >>> surface = diffffd.Surface(mesh, levels=1)
        >>> term = diffffd.LandmarkTerm([[5.0, 10.0], [15.0, 10.0]], [[6.0, 10.0], [16.0, 11.0]])
        >>> r = diffffd.fit(surface, [term], smoothness=0.0)
        >>> r.success, round(r.residuals["landmarks"], 6)
        (True, 0.0)
    """

    source_points: Any
    target_points: Any
    weight: float | int = 1.0
    weights: Any = None


@dataclasses.dataclass(frozen=True, eq=False)
class PoseTerm:
    """Finest limit positions should match a target pose.

    :func:`diffffd.fit_pose` builds one from its ``target_positions``, ``vertices`` and
    ``weights`` (``weight=1``).

    Attributes:
        target_positions: ``(V, 2)`` target positions (pixels) of ``vertices``.
        vertices: ``(V,)`` finest vertex indices (default: all ``N``, in order); finest vertex
            ``i < n`` is control vertex ``i``.
        weight: weight of the mean squared position error (px^2).
        weights: optional ``(V,)`` per-vertex weights (default 1).

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> mesh = diffffd.ControlMesh(
        ...     [[0.0, 0.0], [20.0, 0.0], [0.0, 20.0], [20.0, 20.0]], [[0, 1, 3], [0, 3, 2]]
        ... )
        >>> surface = diffffd.Surface(mesh, levels=1)
        >>> target = np.asarray(surface.rest) + [1.0, -2.0]  # every finest vertex moved
        >>> r = diffffd.fit(surface, [diffffd.PoseTerm(target)])
        >>> r.success, bool(np.allclose(r.points, mesh.points + [1.0, -2.0], atol=1e-6))
        (True, True)
    """

    target_positions: Any
    vertices: Any = None
    weight: float | int = 1.0
    weights: Any = None


@dataclasses.dataclass(frozen=True, eq=False)
class ImageTerm:
    """The source image, pulled back through the deformation, should match the target.

    The object is the set of source pixels inside the rest limit surface (the rest pose lives
    in the source image); the term is ``weight * mean_p rho(||target(q_p) - source_p||)``,
    ``q_p`` the deformed position of object pixel ``p`` (bilinear samples, the target's border
    extended off the image), ``rho`` the penalty. :func:`diffffd.fit_image` builds one from its
    keywords of the same names (``photometric`` is ``weight``).

    Attributes:
        source, target: float images ``(H, W)`` or ``(H, W, C)`` in [0, 1] (each in its own
            pixel grid; they may differ in size).
        weight: weight of the mean photometric penalty (intensity^2).
        penalty: ``"l2"`` (least squares), ``"charbonnier"`` or ``"huber"`` (robust: above
            ``penalty_scale`` they turn linear, so an outlier pixel -- occluded, changed --
            pulls with a bounded force instead of its residual), or ``"cauchy"`` (redescending
            above it: an outlier's force falls as its residual grows, occluded pixels stop
            pulling; recommended for occlusions, with ``penalty_scale="auto"``); see
            :func:`diffffd._fit.residuals.robust_residual`.
        penalty_scale: where the robust penalty leaves its quadratic part (intensity), or
            ``"auto"`` (host solvers): four robust standard deviations of the residuals at the
            start of each pyramid level (``4 * 1.4826 * median``).
        pixel_weights: optional ``(H, W)`` non-negative weights on the source grid (0 ignores a
            pixel), multiplied with ``source_alpha``.
        source_alpha, target_alpha: optional ``(H, W)`` alpha images in [0, 1]. With
            ``source_alpha``, pixels are weighted by it; with both, a silhouette term
            ``mask * mean_p (target_alpha(q_p) - source_alpha_p)^2`` pulls the object inside
            the target silhouette (``target_alpha`` alone is not used).
        mask: weight of the silhouette term.
        image_gradient: ``"central"`` (default: the Jacobian samples the central-difference
            gradient of each target level bilinearly, continuous in position, so LM/GN converge
            in a few steps; ITK's metrics do the same) or ``"bilinear"`` (the exact derivative
            of the bilinear samples).

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> yy, xx = np.mgrid[0:24, 0:24]
        >>> source = 0.5 + 0.4 * np.sin(xx / 3.0) * np.cos(yy / 4.0)
        >>> target = 0.5 + 0.4 * np.sin((xx - 1.0) / 3.0) * np.cos(yy / 4.0)  # moved right 1 px
        >>> mesh = diffffd.ControlMesh(
        ...     [[-4.0, -4.0], [28.0, -4.0], [-4.0, 28.0], [28.0, 28.0]], [[0, 1, 3], [0, 3, 2]]
        ... )
        >>> term = diffffd.ImageTerm(source, target, penalty="cauchy", penalty_scale="auto")
        >>> r = diffffd.fit(diffffd.Surface(mesh, levels=1), [term], levels=1, progress=False)
        >>> r.success, bool(np.allclose(r.points - mesh.points, [1.0, 0.0], atol=0.05))
        (True, True)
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
