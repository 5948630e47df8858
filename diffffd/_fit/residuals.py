"""Residual terms of the fits (docs/method.md §Fitting energies), and the linear maps behind the
linear fits.

Every term is a small :class:`equinox.Module` holding static topology as arrays (built once
on the host) and returning its *raw* residual from a :class:`PoseState` (control points, tensions,
normals and the finest limit positions they give). :mod:`diffffd._fit.problem` multiplies each term by
``sqrt(weight / count)``, so that the objective is a weighted sum of **mean** squared residuals
and weights do not depend on the number of pixels, landmarks or control points:

    cost = sum_t weight_t * mean_t ||r_t||^2      (each term's mean over its elements)

Terms (shapes for ``P`` landmarks / pixels, ``n`` control points, ``m`` control triangles,
``M`` finest triangles, ``C`` channels):

- :class:`Landmarks` ``(P, 2)`` px: deformed source landmarks (fixed barycentric rows over
  finest vertices) minus targets. PoseState residuals are the same term with one vertex per row.
- :class:`Photometric` ``(P, C)`` intensity: the target image sampled bilinearly at the deformed
  positions of the source object's pixels minus the source values (the pull warp, docs/method.md §Pull warp); optionally through a robust penalty
  (Charbonnier or Huber, :func:`robust_residual`) that limits the pull of outliers (occlusions).
- :class:`Smoothness` ``(n, 2)`` px: graph Laplacian of the control displacement
  ``u = points - reference`` over control edges, ``u_i - sum_{j ~ i} w_ij u_j`` with
  affine-precise weights (:func:`laplacian_matrix`): zero for any affine displacement.
- :class:`Rigidity` ``(m, 4)`` px: as-rigid-as-possible, ``sqrt(area_f) (J_f - R(J_f))`` with
  ``J_f`` the deformation gradient of control triangle ``f`` from its reference shape and
  ``R(J)`` the closest rotation (polar factor).
- :class:`Foldover` ``(M,)``: a smooth barrier on the signed area of finest triangles,
  ``max(0, tau - a/a_rest)^2 / tau`` (zero above the fraction ``tau`` of the rest area, C1,
  finite gradients everywhere, growing quadratically through fold-over).

All terms are differentiable in the control points, tensions and normals (through
:func:`finest_positions`); the bilinear sampling has a piecewise-constant gradient in the
sample position (exact inside pixel cells).

Host helpers build the *linear* maps used when a fit is linear (positions only, quadratic
terms): :func:`extended_point_map` (control points to control-plus-ghost points for fixed
tension and normal, flattened ``x0, y0, x1, y1, ...``), :func:`observation_matrix` (control
points to any fixed barycentric combination of finest limit positions) and
:func:`laplacian_matrix`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from diffffd._errors import FitError
from diffffd._fit.linear_maps import (
    PENALTIES,
    extended_point_map,
    laplacian_matrix,
    observation_matrix,
    rigidity_arrays,
)
from diffffd._ghosts import ghost_positions
from diffffd._surface import Surface, _GhostArrays
from diffffd._warp import PullWarp, sample_bilinear

__all__ = [
    "PoseState",
    "SurfaceArrays",
    "finest_positions",
    "Landmarks",
    "Photometric",
    "Smoothness",
    "Rigidity",
    "Foldover",
    "PixelRows",
    "PENALTIES",
    "robust_residual",
    "extended_point_map",
    "observation_matrix",
    "laplacian_matrix",
    "rigidity_arrays",
]


class SurfaceArrays(eqx.Module):
    """Device copy of one surface's limit stencil and ghost layout (a pytree of arrays).

    Passed as an argument (not closed over) so that jitted fits compile once per shape.
    """

    rows: Int[Array, " nnz"]
    cols: Int[Array, " nnz"]
    weights: Float[Array, " nnz"]
    ghosts: _GhostArrays
    n_out: int = eqx.field(static=True)

    @classmethod
    def from_surface(cls, surface: Surface, dtype) -> SurfaceArrays:
        st = surface.limit_stencil
        lay = surface.layout
        gh = _GhostArrays(
            *(
                jnp.asarray(getattr(lay, f), dtype=dtype)
                if getattr(lay, f).dtype.kind == "f"
                else jnp.asarray(getattr(lay, f).astype(np.int32))
                for f in _GhostArrays._fields
            )
        )
        return cls(
            jnp.asarray(st.rows),
            jnp.asarray(st.cols),
            jnp.asarray(st.weights, dtype=dtype),
            gh,
            surface.n_vertices,
        )


def finest_positions(arrays: SurfaceArrays, points, tension, normal) -> Float[Array, "N 2"]:
    """Finest limit positions ``(N, 2)``; the same map as :meth:`Surface.evaluate`.

    Differentiable in ``points (n, 2)``, ``tension (k,)`` and ``normal (k,)``.
    """
    g = ghost_positions(arrays.ghosts, points, tension, normal, xp=jnp)
    x_ext = jnp.concatenate([points, g], axis=0)
    w = arrays.weights.astype(points.dtype)
    return jax.ops.segment_sum(
        w[:, None] * x_ext[arrays.cols],
        arrays.rows,
        num_segments=arrays.n_out,
        indices_are_sorted=True,
    )


class PoseState(eqx.Module):
    """What every residual term reads: control pose and its finest limit positions."""

    points: Float[Array, "n 2"]
    tension: Float[Array, " k"]
    normal: Float[Array, " k"]
    finest: Float[Array, "N 2"]


# --- residual terms ----------------------------------------------------------------------------


class Landmarks(eqx.Module):
    """``sum_k weights[p, k] * finest[vertices[p, k]] - target[p]``, ``(P, 2)`` px.

    Landmarks use ``K = 3`` (barycentric rows of a finest rest triangle); pose residuals use
    ``K = 1`` (the finest vertices themselves). ``row_scale (P,)`` holds per-row weights
    (square roots of the user's per-landmark weights).
    """

    vertices: Int[Array, "P K"]
    weights: Float[Array, "P K"]
    target: Float[Array, "P 2"]
    row_scale: Float[Array, " P"]

    def __call__(self, pose: PoseState) -> Float[Array, "P 2"]:
        pos = jnp.einsum("pk,pkd->pd", self.weights, pose.finest[self.vertices])
        return (pos - self.target) * self.row_scale[:, None]


def robust_residual(r: Float[Array, "P C"], penalty: str, scale) -> Float[Array, "P C"]:
    """Residual rows ``r_p`` rescaled so that ``||r~_p||^2 = rho(||r_p||)``.

    ``rho`` is the penalty of a pixel's residual vector (over its channels), with ``s`` =
    ``scale`` (intensity units):

    - ``"l2"``: ``rho(t) = t^2`` (``r~ = r``);
    - ``"charbonnier"``: ``rho(t) = 2 s^2 (sqrt(1 + t^2 / s^2) - 1)``, quadratic below ``s``
      and linear (``~ 2 s t``) above; ``r~ = r sqrt(2 / (1 + sqrt(1 + t^2 / s^2)))``, smooth
      everywhere;
    - ``"huber"``: ``rho(t) = t^2`` for ``t <= s``, ``2 s t - s^2`` above; ``r~ = r`` inside,
      ``r sqrt(2 s / t - s^2 / t^2)`` outside (C1);
    - ``"cauchy"`` (Lorentzian): ``rho(t) = s^2 log(1 + t^2 / s^2)``, quadratic below ``s`` and
      redescending above (the force ``rho'`` falls as ``1 / t``): occluded pixels stop pulling;
      ``r~ = r sqrt(log(1 + u) / u)``, ``u = t^2 / s^2``, smooth everywhere; not convex.

    A least-squares solver on ``r~`` minimises ``sum_p rho(||r_p||)``: the Gauss-Newton form of
    iteratively reweighted least squares. Outliers (occluded or changed pixels) then pull with
    a bounded force (``~ s``) instead of ``||r_p||``. Finite gradients everywhere (double
    ``where`` around the norm).
    """
    if penalty == "l2":
        return r
    t2 = jnp.sum(r * r, axis=-1, keepdims=True)
    s = jnp.asarray(scale, r.dtype)
    if penalty == "charbonnier":
        return r * jnp.sqrt(2.0 / (1.0 + jnp.sqrt(1.0 + t2 / (s * s))))
    if penalty == "huber":
        big = t2 > s * s
        t = jnp.sqrt(jnp.where(big, t2, 1.0))
        factor = jnp.where(big, jnp.sqrt(jnp.maximum(2.0 * s / t - (s / t) ** 2, 0.0)), 1.0)
        return r * factor
    if penalty == "cauchy":
        u = t2 / (s * s)
        small = u < 1e-6
        us = jnp.where(small, 1.0, u)
        factor = jnp.where(small, 1.0 - 0.25 * u, jnp.sqrt(jnp.log1p(us) / us))
        return r * factor
    raise FitError(
        f"`penalty` must be one of {PENALTIES}; got {penalty!r}. Use 'l2' for least squares, "
        "or a robust penalty ('cauchy' for occlusions; see diffffd.ImageTerm)."
    )


class PixelRows(eqx.Module):
    """The pull warp's barycentric rows without its image shape (no static fields).

    Two pyramid levels whose (padded) rows have equal sizes are then the same pytree
    structure, so one compiled solve serves both.
    """

    vertices: Int[Array, "P 3"]
    weights: Float[Array, "P 3"]

    def positions(self, positions: Float[Array, "N 2"]) -> Float[Array, "P 2"]:
        w = self.weights.astype(positions.dtype)
        return jnp.einsum("pk,pkd->pd", w, positions[self.vertices])


class Photometric(eqx.Module):
    """Pull-warp residual ``target(q_p) - source_p``, ``(P, C)`` (intensity units).

    ``q_p`` is the deformed position of source pixel ``p`` (fixed barycentric weights in a
    fixed finest rest triangle, :class:`diffffd._warp.PullWarp` or :class:`PixelRows`), in
    full-resolution pixels; it is mapped into the pixel grid of ``target`` by
    ``q_level = (q + 1/2) / scale - 1/2`` (``scale (2,)`` = full-resolution pixels per
    ``target`` pixel along x and y; docs/method.md §Conventions) and clamped to the image, so
    that off-image samples repeat the border (finite, continuous; zero gradient off the image).
    ``pixel_scale (P,)`` weighs each pixel (the source alpha times per-pixel weights, or 1;
    ``0`` for padding rows). ``extent (2,)``, when given, is the ``(W, H)`` of the image inside
    a padded ``target`` (padding repeats the border).

    ``penalty`` (``"l2"``, ``"charbonnier"``, ``"huber"``) and ``penalty_scale`` choose the
    robust penalty applied to each pixel's residual (:func:`robust_residual`).

    Derivatives in the sample position: with ``gradient=None`` the exact derivative of the
    bilinear interpolant (piecewise constant across pixel cells: Gauss-Newton models jump
    where a sample crosses a cell border); with ``gradient`` ``(H, W, C, 2)`` (the image's
    central-difference ``(d/dx, d/dy)``, as ITK's metrics use) its bilinear interpolation,
    which is continuous in position. The latter is a deliberate approximation of the
    Jacobian (exact for images that are linear in x and y), not the derivative of the sampled
    values, and ``target`` then carries no gradient.
    """

    warp: PixelRows | PullWarp
    source: Float[Array, "P C"]
    target: Float[Array, "H W C"]
    scale: Float[Array, " 2"]
    pixel_scale: Float[Array, " P"]
    gradient: Float[Array, "H W C 2"] | None = None
    extent: Float[Array, " 2"] | None = None
    penalty: str = eqx.field(default="l2", static=True)
    penalty_scale: Float[Array, ""] | float = 0.05

    def positions(self, pose: PoseState) -> Float[Array, "P 2"]:
        """Deformed pixel positions ``(P, 2)`` in the grid of ``target``."""
        q = (self.warp.positions(pose.finest) + 0.5) / self.scale - 0.5
        if self.extent is None:
            h, w = self.target.shape[0], self.target.shape[1]
            hi = jnp.asarray([w - 0.5, h - 0.5], q.dtype)
        else:
            hi = self.extent.astype(q.dtype) - 0.5
        return jnp.clip(q, -0.5, hi)

    def raw(self, pose: PoseState) -> Float[Array, "P C"]:
        """Intensity differences ``target(q_p) - source_p`` (no penalty, no pixel weight)."""
        q = self.positions(pose)
        if self.gradient is None:
            values, _ = sample_bilinear(self.target, q)
        else:
            values = _sample_with_gradient_image(self.target, self.gradient, q)
        return values - self.source

    def __call__(self, pose: PoseState) -> Float[Array, "P C"]:
        r = robust_residual(self.raw(pose), self.penalty, self.penalty_scale)
        return r * self.pixel_scale[:, None].astype(r.dtype)


@jax.custom_jvp
def _sample_with_gradient_image(image, gradient, xy):
    """Bilinear samples of ``image`` whose JVP in ``xy`` interpolates ``gradient``."""
    return sample_bilinear(image, xy)[0]


@_sample_with_gradient_image.defjvp
def _sample_with_gradient_image_jvp(primals, tangents):
    image, gradient, xy = primals
    _, _, dxy = tangents
    value = sample_bilinear(image, xy)[0]
    # the x and y derivative images one at a time: each has the image's C <= 4 channels
    grad = gradient.reshape(*gradient.shape[:2], image.shape[2], 2)
    gx, _ = sample_bilinear(grad[..., 0], xy)
    gy, _ = sample_bilinear(grad[..., 1], xy)
    return value, gx.reshape(value.shape) * dxy[:, :1] + gy.reshape(value.shape) * dxy[:, 1:]


class Smoothness(eqx.Module):
    """Graph Laplacian of the displacement ``u = points - reference``: ``(n, 2)`` px.

    ``(L u)_i = u_i - sum_{j in N(i)} w_ij u_j`` over the control edges; the COO triple
    ``(rows, cols, values)`` is :func:`laplacian_matrix` (affine-precise weights in the
    fits: zero for any affine displacement).
    """

    rows: Int[Array, " nnz"]
    cols: Int[Array, " nnz"]
    values: Float[Array, " nnz"]
    reference: Float[Array, "n 2"]

    def __call__(self, pose: PoseState) -> Float[Array, "n 2"]:
        u = pose.points - self.reference
        v = self.values.astype(u.dtype)[:, None] * u[self.cols]
        return jax.ops.segment_sum(v, self.rows, num_segments=u.shape[0])


def _safe_rotation(a, b, c, d):
    """Closest rotation ``(cos, sin)`` to ``[[a, b], [c, d]]`` with a finite gradient.

    ``(cos, sin)`` is ``(a + d, c - b)`` normalised; where that vanishes (a reflection-like
    or zero matrix, no unique rotation) the identity is used (double ``where``).
    """
    cx, sx = a + d, c - b
    n2 = cx * cx + sx * sx
    ok = n2 > jnp.finfo(n2.dtype).tiny * 1e6
    inv = jax.lax.rsqrt(jnp.where(ok, n2, 1.0))
    return jnp.where(ok, cx * inv, 1.0), jnp.where(ok, sx * inv, 0.0)


class Rigidity(eqx.Module):
    """As-rigid-as-possible on control triangles: ``(m, 4)`` px.

    ``J_f = D_f @ rest_inverse_f`` maps the reference edge vectors ``(x1 - x0, x2 - x0)`` of
    triangle ``f`` onto the current ones; the residual is ``sqrt(area_f) * (J_f - R_f)``
    flattened row-major, with ``R_f`` the rotation closest to ``J_f``.
    """

    triangles: Int[Array, "m 3"]
    rest_inverse: Float[Array, "m 2 2"]
    sqrt_area: Float[Array, " m"]

    def __call__(self, pose: PoseState) -> Float[Array, "m 4"]:
        x = pose.points[self.triangles]  # (m, 3, 2)
        D = jnp.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]], axis=-1)  # columns are edges
        J = D @ self.rest_inverse.astype(D.dtype)
        a, b, c, d = J[:, 0, 0], J[:, 0, 1], J[:, 1, 0], J[:, 1, 1]
        cos, sin = _safe_rotation(a, b, c, d)
        r = jnp.stack([a - cos, b + sin, c - sin, d - cos], axis=-1)
        return r * self.sqrt_area.astype(r.dtype)[:, None]


class Foldover(eqx.Module):
    """Fold-over barrier on finest triangles: ``max(0, tau - a / a_rest)^2 / tau``, ``(M,)``.

    ``a`` is the signed area of a finest triangle in the pose, ``a_rest`` its rest area and
    ``tau = fraction`` in (0, 1]. Zero while every triangle keeps at least ``tau`` of its rest
    area; smooth (C1 residual, C3 cost) with finite gradients everywhere.
    """

    triangles: Int[Array, "M 3"]
    inverse_rest_area: Float[Array, " M"]
    fraction: Float[Array, ""]

    def __call__(self, pose: PoseState) -> Float[Array, " M"]:
        x = pose.finest[self.triangles]
        e1, e2 = x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]
        area = 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        ratio = area * self.inverse_rest_area.astype(area.dtype)
        return jnp.maximum(self.fraction - ratio, 0.0) ** 2 / self.fraction


# --- host builders -----------------------------------------------------------------------------
