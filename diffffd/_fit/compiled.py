"""The compiled problem the optimistix solvers see (docs/method.md §Fitting): the parameter
map and the weighted residuals as equinox modules, the solver's gain, the regulariser terms.

Split from :mod:`diffffd._fit.problem` (the host setup: parameters, start pose, caches) so that
a fit solved on the host never imports JAX; :mod:`~diffffd._fit.problem` still answers these
names (importing this module then).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from diffffd._fit.linear_maps import laplacian_matrix, rigidity_arrays
from diffffd._fit.options import Regularisation
from diffffd._fit.problem import cached, regulariser_scales
from diffffd._fit.residuals import (
    Foldover,
    PoseState,
    Rigidity,
    Smoothness,
    SurfaceArrays,
    finest_positions,
)
from diffffd._mesh import signed_areas
from diffffd._surface import Surface

__all__ = [
    "_PoseMap",
    "_Problem",
    "_weighted_residuals",
    "_jacobian_gain",
    "_half_cost",
    "_report",
    "regulariser_terms",
]


# --- parameters ------------------------------------------------------------------------------


class _PoseMap(eqx.Module):
    """Parameters ``y`` -> full control pose; everything not in ``y`` stays at ``base_*``."""

    base_points: Array
    base_tension: Array
    base_normal: Array
    free: Array
    tension_slots: Array
    normal_slots: Array

    def __call__(self, y: dict):
        points, tension, normal = self.base_points, self.base_tension, self.base_normal
        if "displacement" in y:
            points = points.at[self.free].add(y["displacement"])
        if "log_tension" in y:
            tension = tension.at[self.tension_slots].set(jnp.exp(y["log_tension"]))
        if "normal" in y:
            normal = normal.at[self.normal_slots].set(y["normal"])
        return points, tension, normal


class _Problem(eqx.Module):
    pose_map: _PoseMap
    surface: SurfaceArrays
    terms: dict
    scales: dict
    gain: Array = eqx.field(default_factory=lambda: jnp.ones(()))

    def pose(self, y) -> PoseState:
        points, tension, normal = self.pose_map(y)
        return PoseState(
            points, tension, normal, finest_positions(self.surface, points, tension, normal)
        )


def _weighted_residuals(y, problem: _Problem):
    pose = problem.pose(y)
    g = problem.gain
    return {name: term(pose) * (problem.scales[name] * g) for name, term in problem.terms.items()}


def _jacobian_gain(y0, problem: _Problem, probes: int = 4):
    """``1 / sqrt(mean diag(J^T J))`` at ``y0`` (Hutchinson estimate, Rademacher probes).

    The objective is multiplied by this constant before solving. It does not move the
    minimiser; it makes the Gauss-Newton matrix O(1), so that Levenberg-Marquardt's initial
    damping (1), BFGS's initial Hessian (I) and the step-based termination are meaningful
    whatever the image size, intensity scale or weights.
    """
    _, lin = jax.linearize(lambda y: _weighted_residuals(y, problem), y0)
    leaves, treedef = jax.tree_util.tree_flatten(y0)
    keys = jax.random.split(jax.random.PRNGKey(0), len(leaves))
    vs = [
        jax.random.rademacher(k, (probes, *x.shape), dtype=x.dtype)
        for k, x in zip(keys, leaves, strict=True)
    ]
    out = jax.vmap(lambda *v: lin(jax.tree_util.tree_unflatten(treedef, v)))(*vs)
    trace = sum(jnp.sum(o**2) for o in jax.tree_util.tree_leaves(out)) / probes
    n_par = sum(x.size for x in leaves)
    mean_diag = trace / n_par
    ok = jnp.isfinite(mean_diag) & (mean_diag > 0)
    return jnp.where(ok, jax.lax.rsqrt(jnp.where(ok, mean_diag, 1.0)), 1.0)


def _half_cost(y, problem: _Problem):
    r = _weighted_residuals(y, problem)
    return 0.5 * sum(jnp.sum(v**2) for v in jax.tree_util.tree_leaves(r))


def _report(y, problem: _Problem):
    """Raw 2-norm of every term and the weighted cost (without the solver's gain)."""
    pose = problem.pose(y)
    raw = {name: term(pose) for name, term in problem.terms.items()}
    norms = {name: jnp.sqrt(jnp.sum(v**2)) for name, v in raw.items()}
    cost = sum(jnp.sum((v * problem.scales[name]) ** 2) for name, v in raw.items())
    return norms, cost


def regulariser_terms(surface: Surface, reg: Regularisation, dtype):
    """Smoothness / rigidity / fold-over terms with their ``sqrt(weight / count)`` scales.

    ``reg.rigidity_model`` selects how rigidity is measured; ``"triangles"`` is the
    as-rigid-as-possible term on control triangles. Another model adds its term here under
    the name ``"rigidity"``.
    """
    mesh = surface.mesh
    smoothness, rigidity, foldover = reg.smoothness, reg.rigidity, reg.foldover
    fraction = reg.foldover_fraction
    terms, scales = {}, regulariser_scales(surface, reg)
    if smoothness > 0:
        L = cached(
            surface,
            "laplacian",
            lambda: laplacian_matrix(mesh.triangles, mesh.n_points, mesh.points),
        )
        coo = L.tocoo()
        terms["smoothness"] = Smoothness(
            jnp.asarray(coo.row, jnp.int32),
            jnp.asarray(coo.col, jnp.int32),
            jnp.asarray(coo.data, dtype),
            jnp.asarray(mesh.points, dtype),
        )
    if rigidity > 0:
        inv, sqa = cached(surface, "rigidity", lambda: rigidity_arrays(mesh.points, mesh.triangles))
        terms["rigidity"] = Rigidity(
            jnp.asarray(mesh.triangles, jnp.int32),
            jnp.asarray(inv, dtype),
            jnp.asarray(sqa, dtype),
        )
    if foldover > 0:
        rest_area = cached(
            surface, "rest_area", lambda: signed_areas(surface.rest, surface.triangles)
        )
        terms["foldover"] = Foldover(
            jnp.asarray(surface.triangles, jnp.int32),
            jnp.asarray(1.0 / rest_area, dtype),
            jnp.asarray(fraction, dtype),
        )
    return terms, scales
