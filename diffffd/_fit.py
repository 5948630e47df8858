"""Fitting control meshes to landmarks, target poses and target images (docs/method.md §Fitting).

Three entry points share one machinery:

- :func:`fit_landmarks` — source points (located once in the rest surface: barycentric rows over
  finest vertices) whose deformed positions should hit target points.
- :func:`fit_pose` — deformed positions of chosen finest vertices (or all) against a target pose.
- :func:`fit_image` — the pull warp (docs/method.md §Pull warp) of a target image against the
  source image, coarse to fine over an image pyramid (and optionally over subdivision levels).

**Parameters.** Any subset of the control points (``free``; the rest stay at their start
values), and optionally the tension and normal of chosen interpolating vertices. The solver sees
one pytree ``{"displacement": (n_free, 2), "log_tension": (k_t,), "normal": (k_n,)}`` (keys
present only when fitted). Points are optimised as displacements from the start pose, so the
step tolerance ``atol`` is in pixels wherever the image origin is. Tension is optimised as
``log(tension)``: it stays positive without bounds, and equal ratios (x2, /2) are equal steps,
which suits its multiplicative role in the ghost frames. Normals are angles in radians.

**Objective.** A weighted sum of *mean* squared residuals (see :mod:`diffffd._residuals`):
``cost = sum_t weight_t * mean_t ||r_t||^2``. Means make the weights independent of the number
of pixels, landmarks, control points and pyramid level. Units: landmark, pose and smoothness
residuals are pixels; the rigidity term is the area-weighted mean of ``||J_f - R_f||_F^2``
over control triangles (dimensionless); the fold-over barrier is the mean over finest
triangles; photometric residuals are intensities (images in [0, 1]), so an
image-fit regulariser weight of ``1e-4`` trades a mean squared intensity error of ``1e-4``
against a mean squared Laplacian of one pixel. The smoothness Laplacian is affine-precise
(:func:`diffffd._residuals.laplacian_matrix`): affine motions of the mesh cost nothing.

**Solvers.**

- *Linear*: with positions only and quadratic terms (landmarks/pose + smoothness), the residual
  is ``B u + c`` in the control displacement ``u``: ``B`` is built on the host in float64 from
  the limit stencil rows and the (linear) ghost map, and one sparse solve of the normal
  equations (LU of ``B^T B + eps I`` with iterated-Tikhonov refinement, which converges to the
  minimum-norm solution when the data leave directions free) gives the answer. No iterations,
  no compilation; per-surface topology (stencil CSR, ghost map, Laplacian, a triangle bucket
  grid for locating landmarks) is cached.
- *Nonlinear*: ``optx.LevenbergMarquardt`` (``solver="lm"``, default), ``optx.GaussNewton``
  (``"gn"``) or ``optx.BFGS`` (``"bfgs"``, on ``cost / 2``). Least-squares steps use a
  matrix-free linear solver for images — CG on the normal equations (``lx.Normal(lx.CG)``),
  whose Jacobian products are JAX JVPs/VJPs, so the pixels x parameters Jacobian is never
  stored — and, for landmark/pose problems, dense QR when the Jacobian is small. CG is
  truncated (an inexact Newton step: reaching ``cg_steps`` is not a failure; the trust region
  of LM judges the step). LM and GN also stop on MINPACK's step test (the next proposed step
  is shorter than ``atol``). Before solving, the objective is multiplied by a constant that
  makes the mean diagonal of ``J^T J`` one (estimated with four random probes), so the
  solvers' scale-dependent defaults (LM's initial damping, BFGS's initial Hessian) fit any
  image size or weight. Landmark/pose fits with tension, normal, rigidity or the fold-over
  barrier start from the linear solution.
- *Coarse to fine* (images): a Gaussian pyramid (``skimage.transform.pyramid_gaussian``); level
  ``l`` has pixel coordinates ``x_l = (x + 1/2) / s - 1/2`` (``s`` = full-resolution pixels per
  level pixel); the same parameters carry from level to level (and across subdivision levels
  with ``surface_levels``). Each level compiles one solve, reused by every later fit with the
  same shapes. By default the Jacobian of the photometric term interpolates central-difference
  image gradients (``image_gradient="central"``, as ITK does), which is continuous across
  pixel cells; ``"bilinear"`` uses the exact derivative of the bilinear samples.

**Results.** Every fit returns a :class:`FitResult`; ``success`` is False (with a ``message``)
when the optimistix result of the (finest) solve is not ``successful`` (max steps, divergence,
non-finite values), or when the fitted parameters or residuals are not finite. Coarse pyramid
levels are warm starts: their results are kept in ``history``. Nothing is printed; a tqdm bar
over the pyramid levels shows the progress of image fits (``progress=False`` hides it).
"""

from __future__ import annotations

import dataclasses
import weakref
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from jaxtyping import Array, Float

from diffffd._errors import FitError
from diffffd._locate import locate_points
from diffffd._mesh import ControlMesh, signed_areas
from diffffd._residuals import (
    Foldover,
    Landmarks,
    Photometric,
    PoseState,
    Rigidity,
    Smoothness,
    SurfaceArrays,
    extended_point_map,
    finest_positions,
    laplacian_matrix,
    observation_matrix,
    rigidity_arrays,
)
from diffffd._surface import Surface
from diffffd._warp import PullWarp

__all__ = ["FitResult", "fit_landmarks", "fit_pose", "fit_image"]

_SOLVERS = ("lm", "gn", "bfgs")
_GRADIENTS = ("central", "bilinear")
_DENSE_JACOBIAN_LIMIT = 4_000_000  # residuals x parameters for dense QR in "auto"


# --- result ------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class FitResult:
    """The fitted pose and a report.

    Attributes:
        points: ``(n, 2)`` fitted control points (pixels), NumPy float64.
        tension: ``(k,)`` fitted tensions (the start values where not fitted).
        normal: ``(k,)`` fitted normals in radians.
        result: the optimistix ``RESULTS`` item of the (last) solve; ``optx.RESULTS[result]``
            is its message. Linear fits give ``successful`` or ``nonfinite``.
        success: True only if the solve succeeded and everything is finite.
        steps: solver steps (summed over pyramid levels; 1 for a linear solve).
        residuals: final 2-norm of each term's *raw* residual (unweighted; pixels for
            landmarks, pose, smoothness, rigidity; intensity for photometric and mask).
        cost: final weighted objective ``sum_t weight_t mean_t ||r_t||^2``.
        message: why it failed, or a short success note.
        history: one dict per stage (pyramid level or linear/nonlinear stage) with its shape,
            steps, cost and message.

    ``surface.evaluate(r.points, tension=r.tension, normal=r.normal)`` is the fitted pose.
    """

    points: np.ndarray
    tension: np.ndarray
    normal: np.ndarray
    result: Any
    success: bool
    steps: int
    residuals: dict
    cost: float
    message: str
    history: tuple = ()

    def mesh(self, mesh: ControlMesh) -> ControlMesh:
        """``mesh`` with the fitted points, tensions and normals (validated; may raise
        :class:`~diffffd._errors.MeshError` if the fit folded a control triangle)."""
        return mesh.replace(points=self.points, tension=self.tension, normal=self.normal)


# --- host-side caches per surface (topology only) --------------------------------------------


_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _cached(surface: Surface, key, build):
    per = _CACHE.setdefault(surface, {})
    if key not in per:
        per[key] = build()
    return per[key]


def _dtype():
    return jnp.float64 if jax.config.read("jax_enable_x64") else jnp.float32


# --- input checks ------------------------------------------------------------------------------


def _check_surface(surface) -> Surface:
    if not isinstance(surface, Surface):
        raise FitError(f"`surface` must be a diffffd.Surface; got {type(surface).__name__}.")
    return surface


def _as_xy(name: str, value, rows: int | None = None) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise FitError(f"`{name}` must be a numeric array of shape (P, 2).") from None
    if a.ndim != 2 or a.shape[1] != 2:
        raise FitError(f"`{name}` must have shape (P, 2); got {a.shape}.")
    if rows is not None and a.shape[0] != rows:
        raise FitError(f"`{name}` must have shape ({rows}, 2); got {a.shape}.")
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise FitError(f"`{name}` row {i} is not finite: {tuple(a[i])}.")
    return a


def _as_weight(name: str, value) -> float:
    try:
        w = float(value)
    except (TypeError, ValueError):
        raise FitError(f"`{name}` must be a finite non-negative number; got {value!r}.") from None
    if not np.isfinite(w) or w < 0:
        raise FitError(f"`{name}` must be a finite non-negative number; got {value!r}.")
    return w


def _as_row_weights(value, p: int) -> np.ndarray:
    if value is None:
        return np.ones(p)
    w = np.asarray(value, dtype=np.float64)
    if w.shape != (p,):
        raise FitError(f"`weights` must have shape ({p},), one per landmark; got {w.shape}.")
    if not np.all(np.isfinite(w) & (w >= 0)):
        i = int(np.flatnonzero(~(np.isfinite(w) & (w >= 0)))[0])
        raise FitError(f"`weights[{i}]` = {w[i]} must be finite and non-negative.")
    return w


def _free_points(free, n: int) -> np.ndarray:
    if free is None:
        return np.arange(n)
    f = np.asarray(free)
    if f.dtype == bool:
        if f.shape != (n,):
            raise FitError(f"`free` as a mask must have shape ({n},); got {f.shape}.")
        return np.flatnonzero(f)
    if f.ndim != 1 or (f.size and not np.issubdtype(f.dtype, np.integer)):
        raise FitError("`free` must be None, a bool mask (n,) or control vertex indices (k,).")
    f = f.astype(np.int64)
    if f.size and (f.min() < 0 or f.max() >= n):
        bad = int(f[(f < 0) | (f >= n)][0])
        raise FitError(f"`free` holds control vertex {bad}, outside [0, {n}).")
    if np.unique(f).size != f.size:
        raise FitError("`free` repeats a control vertex index.")
    return np.sort(f)


def _tag_slots(name: str, value, mesh: ControlMesh) -> np.ndarray:
    k = len(mesh.interpolating)
    if value is False or value is None:
        return np.zeros(0, np.int64)
    if value is True:
        return np.arange(k)
    slot = {v: j for j, v in enumerate(mesh.interpolating)}
    out = []
    for v in np.asarray(value).ravel().tolist():
        if v not in slot:
            raise FitError(
                f"`{name}` names vertex {v}, which is not interpolating; tension and normal "
                f"exist only for mesh.interpolating = {list(mesh.interpolating)}."
            )
        out.append(slot[v])
    return np.asarray(sorted(set(out)), np.int64)


def _start(surface: Surface, points0, tension0, normal0):
    mesh = surface.mesh
    k = len(mesh.interpolating)
    p = mesh.points if points0 is None else np.asarray(points0, dtype=np.float64)
    t = mesh.tension if tension0 is None else np.asarray(tension0, dtype=np.float64)
    a = mesh.normal if normal0 is None else np.asarray(normal0, dtype=np.float64)
    if p.shape != (mesh.n_points, 2):
        raise FitError(f"`points0` must have shape ({mesh.n_points}, 2); got {p.shape}.")
    for name, v in (("tension0", t), ("normal0", a)):
        if v.shape != (k,):
            raise FitError(f"`{name}` must have shape ({k},); got {v.shape}.")
    # NaN starts are allowed on purpose: they give a non-finite *result*, not an exception.
    if np.any(np.isfinite(t) & (t <= 0)):
        raise FitError("`tension0` must be positive.")
    return p, t, a


def _solver_name(solver: str) -> str:
    if solver not in _SOLVERS:
        raise FitError(f"`solver` must be one of {_SOLVERS}; got {solver!r}.")
    return solver


def _max_steps(value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise FitError(f"`max_steps` must be a positive integer; got {value!r}.")
    return int(value)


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


class _TruncatedCG(lx.AbstractLinearSolver):
    """``lx.Normal(lx.CG)`` whose ``max_steps`` is a truncation, not a failure.

    An inexact (truncated-CG) Gauss-Newton / Levenberg-Marquardt step: the nonlinear solver
    judges the step, so stopping CG early is not an error. Other failures pass through.
    """

    inner: lx.AbstractLinearSolver

    def init(self, operator, options):
        return self.inner.init(operator, options)

    def compute(self, state, vector, options):
        sol, result, stats = self.inner.compute(state, vector, options)
        result = lx.RESULTS.where(
            result == lx.RESULTS.max_steps_reached, lx.RESULTS.successful, result
        )
        return sol, result, stats

    def transpose(self, state, options):
        return self.inner.transpose(state, options)

    def conj(self, state, options):
        return self.inner.conj(state, options)

    def assume_full_rank(self):
        return self.inner.assume_full_rank()


def _cg(cg_steps: int, dtype) -> lx.AbstractLinearSolver:
    tol = 1e-6 if dtype == jnp.float64 else 1e-4
    return _TruncatedCG(
        lx.Normal(lx.CG(rtol=tol, atol=0.0, norm=optx.two_norm, max_steps=cg_steps))
    )


def _step_small(solver, y, state):
    """MINPACK's ``xtol`` test: the step the solver proposes next is below ``atol``.

    After rejected steps, Levenberg-Marquardt proposes ever shorter steps from the best point
    so far; once the proposal is shorter than ``atol`` (max norm, parameter units: pixels of
    displacement, log-tension, radians) no step the model trusts can improve the fit, and the
    solve has converged at the last accepted point. (optimistix's own Cauchy test only looks
    at *accepted* steps, so near a kink of the bilinear objective it would wait for a tiny
    step to be accepted by chance.)
    """
    diff = jax.tree_util.tree_map(lambda a, b: a - b, state.y_eval, y)
    return jnp.invert(state.first_step) & (solver.norm(diff) < solver.atol)


class _LevenbergMarquardt(optx.LevenbergMarquardt):
    """``optx.LevenbergMarquardt`` that also stops on MINPACK's step test (:func:`_step_small`)."""

    def terminate(self, fn, y, args, options, state, tags):
        terminate, result = super().terminate(fn, y, args, options, state, tags)
        return terminate | _step_small(self, y, state), result


class _GaussNewton(optx.GaussNewton):
    """``optx.GaussNewton`` that also stops when its (full) step is below ``atol``."""

    def terminate(self, fn, y, args, options, state, tags):
        terminate, result = super().terminate(fn, y, args, options, state, tags)
        return terminate | _step_small(self, y, state), result


def _make_solver(name: str, linear: str, n_res: int, n_par: int, rtol, atol, cg_steps, dtype):
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    if linear == "auto":
        linear = "qr" if n_res * n_par <= _DENSE_JACOBIAN_LIMIT else "cg"
    if linear == "qr":
        ls = lx.QR()
    elif linear == "cg":
        ls = _cg(cg_steps, dtype)
    else:
        raise FitError(f"`linear_solver` must be 'auto', 'qr' or 'cg'; got {linear!r}.")
    if name == "lm":
        return _LevenbergMarquardt(rtol=rtol, atol=atol, linear_solver=ls)
    return _GaussNewton(rtol=rtol, atol=atol, linear_solver=ls)


@eqx.filter_jit
def _solve(solver, y0, problem: _Problem, max_steps: int):
    gain = jax.lax.stop_gradient(_jacobian_gain(y0, problem))
    problem = eqx.tree_at(lambda p: p.gain, problem, gain.astype(problem.gain.dtype))
    if isinstance(solver, optx.AbstractMinimiser):
        sol = optx.minimise(_half_cost, solver, y0, problem, max_steps=max_steps, throw=False)
    else:
        sol = optx.least_squares(
            _weighted_residuals, solver, y0, problem, max_steps=max_steps, throw=False
        )
    norms, cost = _report(sol.value, problem)
    return sol.value, sol.result, sol.stats["num_steps"], norms, cost


def _tree_finite(tree) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree_util.tree_leaves(tree))


# --- problem assembly --------------------------------------------------------------------------


class _Setup:
    """Host description of one fit: which parameters, start pose, regulariser weights."""

    def __init__(self, surface, free, fit_tension, fit_normal, points0, tension0, normal0):
        mesh = surface.mesh
        self.surface = surface
        self.free = _free_points(free, mesh.n_points)
        self.tension_slots = _tag_slots("fit_tension", fit_tension, mesh)
        self.normal_slots = _tag_slots("fit_normal", fit_normal, mesh)
        if not (self.free.size or self.tension_slots.size or self.normal_slots.size):
            raise FitError("nothing to fit: `free` is empty and no tension or normal is fitted.")
        self.points0, self.tension0, self.normal0 = _start(surface, points0, tension0, normal0)

    @property
    def linear_possible(self) -> bool:
        return not (self.tension_slots.size or self.normal_slots.size)

    def y0(self, points=None, tension=None, normal=None, dtype=None) -> dict:
        p = self.points0 if points is None else points
        t = self.tension0 if tension is None else tension
        a = self.normal0 if normal is None else normal
        y = {}
        if self.free.size:
            y["displacement"] = jnp.asarray(p[self.free] - self.points0[self.free], dtype)
        if self.tension_slots.size:
            with np.errstate(invalid="ignore", divide="ignore"):
                y["log_tension"] = jnp.asarray(np.log(t[self.tension_slots]), dtype)
        if self.normal_slots.size:
            y["normal"] = jnp.asarray(a[self.normal_slots], dtype)
        return y

    def pose_map(self, dtype) -> _PoseMap:
        return _PoseMap(
            jnp.asarray(self.points0, dtype),
            jnp.asarray(self.tension0, dtype),
            jnp.asarray(self.normal0, dtype),
            jnp.asarray(self.free, jnp.int32),
            jnp.asarray(self.tension_slots, jnp.int32),
            jnp.asarray(self.normal_slots, jnp.int32),
        )

    def unpack(self, y) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = self.points0.copy()
        t = self.tension0.copy()
        a = self.normal0.copy()
        if "displacement" in y:
            p[self.free] += np.asarray(y["displacement"], np.float64)
        if "log_tension" in y:
            t[self.tension_slots] = np.exp(np.asarray(y["log_tension"], np.float64))
        if "normal" in y:
            a[self.normal_slots] = np.asarray(y["normal"], np.float64)
        return p, t, a


def _regulariser_terms(surface: Surface, smoothness, rigidity, foldover, fraction, dtype):
    """Smoothness / rigidity / fold-over terms with their ``sqrt(weight / count)`` scales."""
    mesh = surface.mesh
    terms, scales = {}, {}
    if smoothness > 0:
        L = _cached(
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
        scales["smoothness"] = np.sqrt(smoothness / mesh.n_points)
    if rigidity > 0:
        inv, sqa = _cached(
            surface, "rigidity", lambda: rigidity_arrays(mesh.points, mesh.triangles)
        )
        # Normalise by the mean area so the weight is per triangle, in px^2 of displacement.
        mean_area = float(np.mean(sqa**2))
        terms["rigidity"] = Rigidity(
            jnp.asarray(mesh.triangles, jnp.int32),
            jnp.asarray(inv, dtype),
            jnp.asarray(sqa, dtype),
        )
        scales["rigidity"] = np.sqrt(rigidity / (mesh.n_triangles * mean_area))
    if foldover > 0:
        if not 0 < fraction <= 1:
            raise FitError(f"`foldover_fraction` must be in (0, 1]; got {fraction}.")
        rest_area = _cached(
            surface, "rest_area", lambda: signed_areas(surface.rest, surface.triangles)
        )
        terms["foldover"] = Foldover(
            jnp.asarray(surface.triangles, jnp.int32),
            jnp.asarray(1.0 / rest_area, dtype),
            jnp.asarray(fraction, dtype),
        )
        scales["foldover"] = np.sqrt(foldover / surface.triangles.shape[0])
    return terms, scales


def _finish(setup, solved, steps, history, prefix="") -> FitResult:
    y, result, _, norms, cost = solved
    p, t, a = setup.unpack(y)
    norms = {k: float(v) for k, v in norms.items()}
    cost = float(cost)
    return _result(p, t, a, result, int(steps), norms, cost, history, prefix)


def _result(p, t, a, result, steps, norms, cost, history, prefix="") -> FitResult:
    ok = bool(result == optx.RESULTS.successful)
    finite = _tree_finite((p, t, a)) and all(np.isfinite(v) for v in norms.values())
    if ok and not finite:
        result = optx.RESULTS.nonfinite
        ok = False
    if ok:
        message = f"{prefix}converged in {steps} step{'s' if steps != 1 else ''}"
    else:
        message = f"{prefix}{optx.RESULTS[result]}"
    return FitResult(
        points=p,
        tension=t,
        normal=a,
        result=result,
        success=ok,
        steps=steps,
        residuals=norms,
        cost=cost,
        message=message,
        history=tuple(history),
    )


# --- observation fits (landmarks, pose) ------------------------------------------------------


class _Observations:
    """Fixed combinations of finest vertices and their targets: ``rows @ finest ~ target``."""

    def __init__(self, name, rows: sp.csr_matrix, vertices, weights, target, row_weights):
        self.name = name
        self.rows = rows  # (P, N) host sparse
        self.vertices = vertices  # (P, K) int
        self.weights = weights  # (P, K)
        self.target = target  # (P, 2)
        self.row_weights = row_weights  # (P,)

    @property
    def count(self) -> int:
        return self.target.shape[0]

    def term(self, dtype) -> Landmarks:
        return Landmarks(
            jnp.asarray(self.vertices, jnp.int32),
            jnp.asarray(self.weights, dtype),
            jnp.asarray(self.target, dtype),
            jnp.asarray(np.sqrt(self.row_weights), dtype),
        )


class _TriangleBuckets:
    """Cached candidate lists: finest triangles whose rest bounding box meets a grid cell.

    Lets repeated landmark fits on one surface hand :func:`diffffd._locate.locate_points` only
    the few triangles near the query points instead of rebuilding its index over all of them.
    """

    def __init__(self, rest: np.ndarray, triangles: np.ndarray, per_cell: float = 4.0):
        corners = rest[triangles]
        lo, hi = corners.min(axis=1), corners.max(axis=1)
        self.origin = lo.min(axis=0)
        extent = np.maximum(hi.max(axis=0) - self.origin, 1e-12)
        self.cell = float(max(np.sqrt(extent[0] * extent[1] * per_cell / len(triangles)), 1e-12))
        self.shape = (np.floor(extent / self.cell).astype(np.int64) + 1)[::-1]  # (ny, nx)
        c0 = np.floor((lo - self.origin) / self.cell).astype(np.int64)
        c1 = np.minimum(
            np.floor((hi - self.origin) / self.cell).astype(np.int64), self.shape[::-1] - 1
        )
        wx, wy = c1[:, 0] - c0[:, 0] + 1, c1[:, 1] - c0[:, 1] + 1
        owner = np.repeat(np.arange(len(triangles)), wx * wy)
        local = np.arange(owner.size) - np.repeat(np.cumsum(wx * wy) - wx * wy, wx * wy)
        cells = (
            (c0[owner, 1] + local // wx[owner]) * self.shape[1] + c0[owner, 0] + local % wx[owner]
        )
        order = np.argsort(cells, kind="stable")
        self.tris = owner[order]
        self.starts = np.concatenate(
            [[0], np.cumsum(np.bincount(cells, minlength=int(np.prod(self.shape))))]
        )

    def candidates(self, points: np.ndarray) -> np.ndarray:
        """Sorted unique triangle indices whose cell lists cover ``points (P, 2)``."""
        c = np.floor((points - self.origin) / self.cell).astype(np.int64)
        ok = (c >= 0).all(axis=1) & (c[:, 0] < self.shape[1]) & (c[:, 1] < self.shape[0])
        cells = np.unique(c[ok, 1] * self.shape[1] + c[ok, 0])
        if cells.size == 0:
            return np.zeros(0, np.int64)
        parts = [self.tris[self.starts[k] : self.starts[k + 1]] for k in cells]
        return np.unique(np.concatenate(parts))


def _locate(surface: Surface, points: np.ndarray):
    """:func:`locate_points` in the finest rest triangles, with a per-surface candidate cache.

    Same answer as ``locate_points(points, surface.rest, surface.triangles)`` (triangle index,
    barycentric weights, inside mask; lowest-index tie rule, because candidates are sorted).
    """
    buckets = _cached(
        surface, "buckets", lambda: _TriangleBuckets(np.asarray(surface.rest), surface.triangles)
    )
    cand = buckets.candidates(points)
    if cand.size == 0:
        return locate_points(points, surface.rest, surface.triangles[:0])
    loc = locate_points(points, surface.rest, surface.triangles[cand])
    return dataclasses.replace(loc, triangle=np.where(loc.inside, cand[loc.triangle], 0))


class _BorderEdges:
    """Finest boundary edges ``(a, b)`` with the triangle that owns each (host, cached)."""

    def __init__(self, surface: Surface):
        tri = surface.triangles
        owner = {}
        for f, (i, j, k) in enumerate(tri.tolist()):
            owner[(i, j)] = owner[(j, k)] = owner[(k, i)] = f
        edges = []
        for loop in surface.boundary_loops:
            loop = list(loop)
            for a, b in zip(loop, loop[1:] + loop[:1], strict=True):
                f = owner.get((a, b), owner.get((b, a)))
                if f is not None:
                    edges.append((a, b, f))
        e = np.asarray(edges, dtype=np.int64).reshape(-1, 3)
        self.a, self.b, self.face = e[:, 0], e[:, 1], e[:, 2]


def _snap_to_border(surface: Surface, points: np.ndarray, loc, tol: float):
    """Treat points within ``tol`` px of the rest border (float rounding) as on it.

    A landmark placed exactly on a pinned border vertex or on the border line can land a
    rounding error outside the rest surface; such points get the barycentric weights of their
    projection onto the nearest boundary edge. Farther points stay outside.
    """
    out = np.flatnonzero(~loc.inside)
    if out.size == 0:
        return loc
    be = _cached(surface, "border_edges", lambda: _BorderEdges(surface))
    if be.a.size == 0:
        return loc
    rest = np.asarray(surface.rest)
    A, B = rest[be.a], rest[be.b]
    d = B - A
    tri, bary, inside = loc.triangle.copy(), loc.barycentric.copy(), loc.inside.copy()
    for i in out:
        p = points[i]
        t = np.clip(np.einsum("ed,ed->e", p - A, d) / np.maximum((d**2).sum(1), 1e-300), 0, 1)
        dist = np.linalg.norm(A + t[:, None] * d - p, axis=1)
        e = int(np.argmin(dist))
        if not dist[e] <= tol:
            continue
        f = int(be.face[e])
        w = np.zeros(3)
        corners = surface.triangles[f].tolist()
        w[corners.index(int(be.a[e]))] = 1.0 - t[e]
        w[corners.index(int(be.b[e]))] = t[e]
        tri[i], bary[i], inside[i] = f, w, True
    return dataclasses.replace(loc, triangle=tri, barycentric=bary, inside=inside)


def _landmark_observations(surface, source_points, target_points, row_weights, name):
    src = _as_xy("source_points", source_points)
    tgt = _as_xy("target_points", target_points, rows=src.shape[0])
    if src.shape[0] == 0:
        raise FitError("no landmarks: `source_points` is empty.")
    loc = _locate(surface, src)
    scale = max(1.0, float(np.ptp(np.asarray(surface.rest), axis=0).max()))
    loc = _snap_to_border(surface, src, loc, 1e-9 * scale)
    if not loc.inside.all():
        i = int(np.flatnonzero(~loc.inside)[0])
        raise FitError(
            f"landmark {i} at ({src[i, 0]:.6g}, {src[i, 1]:.6g}) lies outside the rest surface "
            f"({int((~loc.inside).sum())} of {len(src)} landmarks are outside); source landmarks "
            "must lie on the object (inside the rest limit surface), or extend the mesh."
        )
    verts = surface.triangles[loc.triangle]
    p = src.shape[0]
    rows = sp.csr_matrix(
        (loc.barycentric.ravel(), (np.repeat(np.arange(p), 3), verts.ravel())),
        shape=(p, surface.n_vertices),
    )
    return _Observations(name, rows, verts, loc.barycentric, tgt, _as_row_weights(row_weights, p))


def _observation_problem(setup, obs_list, weights, reg, dtype) -> _Problem:
    surface = setup.surface
    terms, scales = _regulariser_terms(surface, *reg, dtype)
    for obs, w in zip(obs_list, weights, strict=True):
        if w > 0:
            terms[obs.name] = obs.term(dtype)
            scales[obs.name] = np.sqrt(w / obs.count)
    scales = {k: jnp.asarray(v, dtype) for k, v in scales.items()}
    arrays = _cached(surface, ("arrays", dtype), lambda: SurfaceArrays.from_surface(surface, dtype))
    return _Problem(setup.pose_map(dtype), arrays, terms, scales)


def _linear_solve(setup: _Setup, obs_list, weights, smoothness):
    """Positions-only fit with quadratic terms: one sparse linear least-squares solve.

    Minimises ``sum_t w_t / count_t ||A_t u + b_t||^2`` over the free control displacement
    ``u`` (float64, host); returns the new control points, the raw residual norms and the
    cost. When the ghost map does not mix x and y (no interpolating vertex with a non-zero
    normal) the two coordinates share one ``(n, n)`` system with two right-hand sides;
    otherwise the flattened ``(2n, 2n)`` system is solved.
    """
    surface = setup.surface
    n = surface.n_control
    key = ("ext", setup.tension0.tobytes(), setup.normal0.tobytes())
    E = _cached(surface, key, lambda: extended_point_map(surface, setup.tension0, setup.normal0))
    E1 = _cached(surface, key + ("scalar",), lambda: _scalar_map(E))
    S = _cached(surface, "limit_csr", lambda: surface.limit_stencil.to_csr())
    L = None
    if smoothness > 0:
        L = _cached(
            surface,
            "laplacian",
            lambda: laplacian_matrix(surface.mesh.triangles, n, surface.mesh.points),
        )
    ref = surface.mesh.points
    if E1 is not None:  # coordinates decouple: X is (n, 2), matrices act on rows
        X0 = setup.points0.copy()
        cols = setup.free
        obs_mats = [sp.csr_matrix(obs.rows @ S @ E1) for obs in obs_list]
        targets = [obs.target for obs in obs_list]
        row_w = [np.sqrt(obs.row_weights) for obs in obs_list]
        Lm = L
    else:  # flattened (x0, y0, x1, y1, ...), X is (2n, 1)
        X0 = setup.points0.reshape(-1, 1).copy()
        cols = (2 * setup.free[:, None] + np.arange(2)).ravel()
        obs_mats = [observation_matrix(surface, obs.rows, E) for obs in obs_list]
        targets = [obs.target.reshape(-1, 1) for obs in obs_list]
        row_w = [np.repeat(np.sqrt(obs.row_weights), 2) for obs in obs_list]
        Lm = None if L is None else sp.kron(L, sp.identity(2), format="csr")
        ref = ref.reshape(-1, 1)
    terms = []  # (name, weight, count, matrix, offset, target, row weights)
    for obs, w, M, t, rw in zip(obs_list, weights, obs_mats, targets, row_w, strict=True):
        terms.append((obs.name, w, obs.count, M, 0.0, t, rw))
    if Lm is not None:
        terms.append(("smoothness", smoothness, n, Lm, ref, 0.0, np.ones(Lm.shape[0])))
    blocks, rhs = [], []
    for _, w, count, M, offset, t, rw in terms:
        sc = np.sqrt(w / count) * rw
        blocks.append(sp.diags(sc) @ M[:, cols])
        rhs.append(sc[:, None] * (M @ (X0 - offset) - t))
    u = _min_norm_least_squares(sp.vstack(blocks, format="csr"), -np.concatenate(rhs))
    X = X0.copy()
    X[cols] += u
    norms, cost = {}, 0.0
    for name, w, count, M, offset, t, rw in terms:
        r = rw[:, None] * (M @ (X - offset) - t)
        norms[name] = float(np.linalg.norm(r))
        cost += w / count * float(np.sum(r**2))
    return X.reshape(n, 2), norms, cost


def _scalar_map(E: sp.csr_matrix) -> sp.csr_matrix | None:
    """``E1`` with ``E = kron(E1, I2)`` if the ghost map treats x and y alike, else None."""
    xx, yy = E[0::2, 0::2], E[1::2, 1::2]
    if E[0::2, 1::2].count_nonzero() or E[1::2, 0::2].count_nonzero():
        return None
    if abs(xx - yy).max() > 0:
        return None
    return sp.csr_matrix(xx)


def _min_norm_least_squares(A: sp.csr_matrix, b: np.ndarray, iterations: int = 8) -> np.ndarray:
    """``argmin ||A u - b||`` of smallest norm (``b`` ``(m, k)``: ``k`` right-hand sides).

    Iterated Tikhonov on the normal equations: ``H = A^T A`` is factored once as
    ``H + eps I`` (sparse LU); each refinement ``u += (H + eps I)^-1 (A^T b - H u)`` shrinks
    the error along an eigenvector of ``H`` with eigenvalue ``lam`` by ``eps / (lam + eps)``,
    so it converges to the minimum-norm solution in a few steps; directions with no data stay
    at zero displacement.
    """
    H = (A.T @ A).tocsc()
    g = np.asarray(A.T @ b)
    if not (np.all(np.isfinite(H.data)) and np.all(np.isfinite(g))):
        return np.full(g.shape, np.nan)
    diag = H.diagonal()
    eps = 1e-12 * max(float(diag.max(initial=0.0)), 1e-300)
    # H + eps I is symmetric positive definite: symmetric mode, no pivoting.
    lu = spla.splu(
        (H + eps * sp.identity(H.shape[0], format="csc")).tocsc(),
        permc_spec="MMD_AT_PLUS_A",
        diag_pivot_thresh=0.0,
        options={"SymmetricMode": True},
    )
    u = np.zeros(g.shape)
    for _ in range(iterations):
        du = lu.solve(g - H @ u)
        u += du
        if np.linalg.norm(du) <= 1e-13 * (np.linalg.norm(u) + 1e-300):
            break
    return u


def _fit_observations(
    setup: _Setup,
    obs_list,
    weights,
    *,
    smoothness,
    rigidity,
    foldover,
    foldover_fraction,
    solver,
    max_steps,
    rtol,
    atol,
    linear_solver,
    cg_steps,
) -> FitResult:
    solver = _solver_name(solver)
    max_steps = _max_steps(max_steps)
    linear = setup.linear_possible and rigidity == 0 and foldover == 0
    history = []
    points = None
    if setup.free.size and (linear or _tree_finite(setup.points0)):
        points, norms, cost = _linear_solve(setup, obs_list, weights, smoothness)
        ok = _tree_finite(points) and all(np.isfinite(v) for v in norms.values())
        res = optx.RESULTS.successful if ok else optx.RESULTS.nonfinite
        history.append({"stage": "linear", "steps": 1, "cost": cost, "message": "linear solve"})
        if linear or not ok:
            return _result(
                points, setup.tension0, setup.normal0, res, 1, norms, cost, history, "linear: "
            )
    dtype = _dtype()
    reg = (smoothness, rigidity, foldover, foldover_fraction)
    problem = _observation_problem(setup, obs_list, weights, reg, dtype)
    y0 = setup.y0(points=points, dtype=dtype)
    n_par = sum(int(np.size(v)) for v in y0.values())
    n_res = sum(
        int(np.prod(t.shape)) for t in jax.eval_shape(_weighted_residuals, y0, problem).values()
    )
    rtol = (1e-10 if dtype == jnp.float64 else 1e-6) if rtol is None else rtol
    atol = (1e-10 if dtype == jnp.float64 else 1e-6) if atol is None else atol
    opt = _make_solver(solver, linear_solver, n_res, n_par, rtol, atol, cg_steps, dtype)
    solved = _solve(opt, y0, problem, max_steps)
    steps = int(solved[2])
    out = _finish(setup, solved, steps, history)
    history.append({"stage": solver, "steps": int(steps), "cost": out.cost, "message": out.message})
    return dataclasses.replace(out, history=tuple(history))


def fit_landmarks(
    surface: Surface,
    source_points: Float[np.ndarray, "P 2"],
    target_points: Float[np.ndarray, "P 2"],
    *,
    free=None,
    weights=None,
    smoothness: float = 1e-4,
    rigidity: float = 0.0,
    foldover: float = 0.0,
    foldover_fraction: float = 0.2,
    fit_tension: bool | Sequence[int] = False,
    fit_normal: bool | Sequence[int] = False,
    points0=None,
    tension0=None,
    normal0=None,
    solver: str = "lm",
    max_steps: int = 200,
    rtol: float | None = None,
    atol: float | None = None,
    linear_solver: str = "auto",
    cg_steps: int = 50,
) -> FitResult:
    """Fit the control mesh so that deformed source landmarks hit target points.

    Args:
        surface: the rest surface; source landmarks are located in its rest limit surface
            (texture coordinates) once, on the host.
        source_points: ``(P, 2)`` landmarks on the object in the source (rest) image, pixels.
        target_points: ``(P, 2)`` where each should go, pixels.
        free: control points to fit (``None``: all; a bool mask ``(n,)`` or indices); the others
            stay at ``points0``.
        weights: ``(P,)`` non-negative per-landmark weights (default 1).
        smoothness: weight of the Laplacian of the control displacement (relative to the mean
            squared landmark error, both px^2). Small values interpolate the landmarks and keep
            the rest smooth; ``0`` gives the minimum-norm displacement.
        rigidity: weight of as-rigid-as-possible on control triangles (nonlinear).
        foldover: weight of the fold-over barrier on finest triangles (nonlinear), active when
            a triangle keeps less than ``foldover_fraction`` of its rest area.
        fit_tension, fit_normal: also fit the tension (in log space) / normal of all
            (``True``) or the listed interpolating vertices (nonlinear).
        points0, tension0, normal0: start pose (default: the mesh's own values).
        solver: ``"lm"``, ``"gn"`` or ``"bfgs"`` for nonlinear fits.
        max_steps: solver step limit; reaching it gives ``success=False``.
        rtol, atol: optimistix tolerances (default ``1e-10`` in float64, ``1e-6`` in float32).
        linear_solver: ``"auto"`` (dense QR for small Jacobians, else truncated CG on the
            normal equations), ``"qr"`` or ``"cg"``.
        cg_steps: CG iterations per step for ``"cg"``.

    Positions-only fits with ``rigidity = foldover = 0`` are linear and solved in one sparse
    least-squares solve (float64, host); others run the nonlinear solver from that solution.

    Returns:
        A :class:`FitResult`; ``residuals["landmarks"]`` is the 2-norm of the landmark errors
        (pixels).

    Raises:
        FitError: bad shapes or weights, or a source landmark outside the rest surface (the
            message names the landmark index).
    """
    surface = _check_surface(surface)
    setup = _Setup(surface, free, fit_tension, fit_normal, points0, tension0, normal0)
    obs = _landmark_observations(surface, source_points, target_points, weights, "landmarks")
    return _fit_observations(
        setup,
        [obs],
        [1.0],
        smoothness=_as_weight("smoothness", smoothness),
        rigidity=_as_weight("rigidity", rigidity),
        foldover=_as_weight("foldover", foldover),
        foldover_fraction=float(foldover_fraction),
        solver=solver,
        max_steps=max_steps,
        rtol=rtol,
        atol=atol,
        linear_solver=linear_solver,
        cg_steps=cg_steps,
    )


def fit_pose(
    surface: Surface,
    target_positions: Float[np.ndarray, "V 2"],
    *,
    vertices=None,
    free=None,
    weights=None,
    smoothness: float = 0.0,
    rigidity: float = 0.0,
    foldover: float = 0.0,
    foldover_fraction: float = 0.2,
    fit_tension: bool | Sequence[int] = False,
    fit_normal: bool | Sequence[int] = False,
    points0=None,
    tension0=None,
    normal0=None,
    solver: str = "lm",
    max_steps: int = 200,
    rtol: float | None = None,
    atol: float | None = None,
    linear_solver: str = "auto",
    cg_steps: int = 50,
) -> FitResult:
    """Fit the control mesh so that finest limit positions match a target pose.

    Args:
        surface: the surface whose finest vertices are compared.
        target_positions: ``(V, 2)`` target positions (pixels) of ``vertices``.
        vertices: ``(V,)`` finest vertex indices (default: all ``N``, in order). Finest vertex
            ``i < n`` is control vertex ``i``.
        weights: ``(V,)`` per-vertex weights (default 1).

    The other arguments are those of :func:`fit_landmarks` (``smoothness`` defaults to 0
    here: a full pose usually determines every control point). Returns a :class:`FitResult`
    with ``residuals["pose"]`` in pixels.
    """
    surface = _check_surface(surface)
    setup = _Setup(surface, free, fit_tension, fit_normal, points0, tension0, normal0)
    N = surface.n_vertices
    if vertices is None:
        idx = np.arange(N)
    else:
        idx = np.asarray(vertices)
        if idx.ndim != 1 or (idx.size and not np.issubdtype(idx.dtype, np.integer)):
            raise FitError(f"`vertices` must be finest vertex indices (V,); got {idx.shape}.")
        if idx.size == 0:
            raise FitError("`vertices` is empty.")
        if idx.min() < 0 or idx.max() >= N:
            bad = int(idx[(idx < 0) | (idx >= N)][0])
            raise FitError(f"`vertices` holds {bad}, outside the {N} finest vertices.")
    tgt = _as_xy("target_positions", target_positions, rows=idx.size)
    rows = sp.csr_matrix((np.ones(idx.size), (np.arange(idx.size), idx)), shape=(idx.size, N))
    obs = _Observations(
        "pose",
        rows,
        idx[:, None],
        np.ones((idx.size, 1)),
        tgt,
        _as_row_weights(weights, idx.size),
    )
    return _fit_observations(
        setup,
        [obs],
        [1.0],
        smoothness=_as_weight("smoothness", smoothness),
        rigidity=_as_weight("rigidity", rigidity),
        foldover=_as_weight("foldover", foldover),
        foldover_fraction=float(foldover_fraction),
        solver=solver,
        max_steps=max_steps,
        rtol=rtol,
        atol=atol,
        linear_solver=linear_solver,
        cg_steps=cg_steps,
    )


# --- image fits --------------------------------------------------------------------------------


def _as_image(name: str, image) -> np.ndarray:
    try:
        a = np.asarray(image, dtype=np.float64)
    except (TypeError, ValueError):
        raise FitError(f"`{name}` must be a float image (H, W) or (H, W, C).") from None
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[0] < 2 or a.shape[1] < 2 or not 1 <= a.shape[2] <= 4:
        raise FitError(
            f"`{name}` must have shape (H, W) or (H, W, C) with H, W >= 2 and C <= 4; got "
            f"{np.shape(image)}."
        )
    if not np.all(np.isfinite(a)):
        raise FitError(f"`{name}` holds NaN or inf values.")
    return a


def _central(image: np.ndarray) -> np.ndarray:
    """Central-difference gradient ``(H, W, C, 2)`` (d/dx, d/dy) per pixel, one-sided at edges."""
    gy, gx = np.gradient(image, axis=(0, 1))
    return np.stack([gx, gy], axis=-1)


def _pyramid(image: np.ndarray, levels: int) -> list[np.ndarray]:
    """Gaussian pyramid, finest first, each ``(H_l, W_l, C)``."""
    from skimage.transform import pyramid_gaussian

    return [
        np.asarray(p)
        for p in pyramid_gaussian(image, max_layer=levels - 1, downscale=2, channel_axis=-1)
    ]


def _level_surfaces(surface: Surface, surface_levels, levels: int) -> list[Surface]:
    if surface_levels is None:
        return [surface] * levels
    sl = list(surface_levels)
    if len(sl) != levels:
        raise FitError(
            f"`surface_levels` must give one subdivision level per pyramid level ({levels}), "
            f"coarse to fine; got {len(sl)}."
        )
    out = []
    for lv in sl:
        out.append(surface if lv == surface.levels else Surface(surface.mesh, levels=int(lv)))
    return out[::-1]  # finest first, like the pyramid


def fit_image(
    surface: Surface,
    source,
    target,
    *,
    levels: int = 3,
    surface_levels: Sequence[int] | None = None,
    solver: str = "lm",
    max_steps: int = 30,
    free=None,
    fit_tension: bool | Sequence[int] = False,
    fit_normal: bool | Sequence[int] = False,
    photometric: float = 1.0,
    smoothness: float = 1e-4,
    rigidity: float = 0.0,
    foldover: float = 1e-3,
    foldover_fraction: float = 0.2,
    source_alpha=None,
    target_alpha=None,
    mask: float = 1.0,
    landmarks=None,
    landmark_weight: float = 1e-3,
    points0=None,
    tension0=None,
    normal0=None,
    rtol: float | None = None,
    atol: float | None = None,
    cg_steps: int = 10,
    image_gradient: str = "central",
    progress: bool = True,
) -> FitResult:
    """Register ``source`` onto ``target`` by deforming the control mesh (pull warp).

    The surface's rest pose lives in the source image: the object is the set of source pixels
    inside the rest limit surface. The fit minimises, coarse to fine,
    ``photometric * mean_p ||target(q_p) - source_p||^2`` (``q_p`` the deformed position of
    object pixel ``p``, bilinear sampling, edge-replicated off the image) plus the
    regularisers, optional alpha and landmark terms.

    Args:
        surface: rest surface in source pixel coordinates.
        source, target: float images ``(H, W)`` or ``(H, W, C)`` in [0, 1] (they may differ in
            size; both in their own pixel grids).
        levels: number of pyramid levels (1: no pyramid). Level ``l`` is downscaled by
            ``2^l``; coordinates are scaled per level.
        surface_levels: optional subdivision level per pyramid level, coarse to fine (e.g.
            ``(1, 2, 3)``); the same parameters are used at every level.
        solver: ``"lm"`` (Levenberg-Marquardt), ``"gn"`` (Gauss-Newton) — both with truncated
            CG on the normal equations, matrix-free — or ``"bfgs"``.
        max_steps: solver steps per level; reaching it at the finest level gives
            ``success=False`` (coarse levels are warm starts; see ``history``).
        free, fit_tension, fit_normal, points0, tension0, normal0: as in :func:`fit_landmarks`.
        photometric: weight of the mean squared intensity difference.
        smoothness, rigidity, foldover, foldover_fraction: regulariser weights (px^2 per
            intensity^2, see the module docstring).
        source_alpha, target_alpha: optional ``(H, W)`` alpha/mask images in [0, 1]. With
            ``source_alpha``, pixels are weighted by it; with both, a silhouette term
            ``mask * mean_p (target_alpha(q_p) - source_alpha_p)^2`` pulls the object inside the
            target silhouette (``target_alpha`` alone is not used).
        landmarks: optional ``(source_points (P, 2), target_points (P, 2))`` to add a landmark
            term with weight ``landmark_weight`` (mean squared px).
        rtol, atol: optimistix tolerances (defaults ``1e-4`` and ``1e-3``): the solve stops
            when the next step is below ``atol`` (pixels of displacement, log-tension,
            radians; max norm), or by optimistix's Cauchy test on accepted steps.
        cg_steps: CG iterations per Gauss-Newton/LM step (truncated CG).
        image_gradient: ``"central"`` (default): the Jacobian samples the central-difference
            gradient of each target level bilinearly, which is continuous in position, so
            LM/GN converge in a few steps (ITK's metrics do the same); ``"bilinear"``: the
            exact derivative of the bilinear samples (piecewise constant per pixel cell; LM
            creeps near the optimum). See :class:`diffffd._residuals.Photometric`.
        progress: show a tqdm bar over pyramid levels.

    Returns:
        A :class:`FitResult` whose ``residuals`` are the finest level's (``"photometric"``:
        2-norm of intensity differences over object pixels and channels).

    Raises:
        FitError: bad images, shapes, weights, an object with no pixels, or landmarks outside
            the rest surface.
    """
    from tqdm.auto import tqdm

    surface = _check_surface(surface)
    solver = _solver_name(solver)
    max_steps = _max_steps(max_steps)
    if isinstance(levels, bool) or not isinstance(levels, (int, np.integer)) or levels < 1:
        raise FitError(f"`levels` must be a positive integer; got {levels!r}.")
    levels = int(levels)
    if image_gradient not in _GRADIENTS:
        raise FitError(f"`image_gradient` must be one of {_GRADIENTS}; got {image_gradient!r}.")
    setup = _Setup(surface, free, fit_tension, fit_normal, points0, tension0, normal0)
    src = _as_image("source", source)
    tgt = _as_image("target", target)
    if src.shape[2] != tgt.shape[2]:
        raise FitError(
            f"`source` and `target` must have the same channels; got {src.shape[2]} and "
            f"{tgt.shape[2]}."
        )
    if min(src.shape[0], src.shape[1], tgt.shape[0], tgt.shape[1]) < 2**levels:
        raise FitError(f"images are too small for {levels} pyramid levels.")
    alphas = []
    for name, a, ref in (("source_alpha", source_alpha, src), ("target_alpha", target_alpha, tgt)):
        if a is None:
            alphas.append(None)
            continue
        a = _as_image(name, a)
        if a.shape != (*ref.shape[:2], 1):
            raise FitError(f"`{name}` must have shape {ref.shape[:2]}; got {np.shape(a)}.")
        alphas.append(a)
    weights = {
        "photometric": _as_weight("photometric", photometric),
        "mask": _as_weight("mask", mask),
        "landmarks": _as_weight("landmark_weight", landmark_weight),
    }
    reg = (
        _as_weight("smoothness", smoothness),
        _as_weight("rigidity", rigidity),
        _as_weight("foldover", foldover),
        float(foldover_fraction),
    )
    surfaces = _level_surfaces(surface, surface_levels, levels)
    src_pyr, tgt_pyr = _pyramid(src, levels), _pyramid(tgt, levels)
    sa_pyr = _pyramid(alphas[0], levels) if alphas[0] is not None else None
    ta_pyr = _pyramid(alphas[1], levels) if alphas[1] is not None else None
    dtype = _dtype()
    rtol = 1e-4 if rtol is None else rtol
    atol = 1e-3 if atol is None else atol

    y = setup.y0(dtype=dtype)
    history, total = [], 0
    out = None
    bar = tqdm(range(levels - 1, -1, -1), desc="fit_image", unit="level", disable=not progress)
    for lv in bar:
        surf = surfaces[lv]
        S_l, T_l = src_pyr[lv], tgt_pyr[lv]
        bar.set_postfix_str(f"{S_l.shape[1]}x{S_l.shape[0]}")
        scale_src = np.array([src.shape[1] / S_l.shape[1], src.shape[0] / S_l.shape[0]])
        scale_tgt = np.array([tgt.shape[1] / T_l.shape[1], tgt.shape[0] / T_l.shape[0]])
        rest_l = (np.asarray(surf.rest) + 0.5) / scale_src - 0.5
        warp = PullWarp.build(rest_l, surf.triangles, S_l.shape)
        if warp.n_pixels == 0:
            raise FitError(
                "the rest surface covers no pixel centre of the source image; the mesh must lie "
                "on the image (pixel coordinates, (0, 0) the centre of the top-left pixel)."
            )
        pix = np.asarray(warp.pixels)
        src_vals = S_l.reshape(-1, S_l.shape[2])[pix]
        pix_w = np.ones(pix.size) if sa_pyr is None else sa_pyr[lv].reshape(-1)[pix]
        lsetup = setup if surf is surface else _relevel(setup, surf)
        terms, scales = _regulariser_terms(surf, *reg, dtype)
        if weights["photometric"] > 0:
            terms["photometric"] = Photometric(
                warp,
                jnp.asarray(src_vals, dtype),
                jnp.asarray(T_l, dtype),
                jnp.asarray(scale_tgt, dtype),
                jnp.asarray(pix_w, dtype),
                None if image_gradient == "bilinear" else jnp.asarray(_central(T_l), dtype),
            )
            scales["photometric"] = np.sqrt(weights["photometric"] / (pix.size * S_l.shape[2]))
        if ta_pyr is not None and sa_pyr is not None and weights["mask"] > 0:
            terms["mask"] = Photometric(
                warp,
                jnp.asarray(sa_pyr[lv].reshape(-1, 1)[pix], dtype),
                jnp.asarray(ta_pyr[lv], dtype),
                jnp.asarray(scale_tgt, dtype),
                jnp.ones(pix.size, dtype),
                None if image_gradient == "bilinear" else jnp.asarray(_central(ta_pyr[lv]), dtype),
            )
            scales["mask"] = np.sqrt(weights["mask"] / pix.size)
        if landmarks is not None and weights["landmarks"] > 0:
            ls, lt = landmarks
            obs = _landmark_observations(surf, ls, lt, None, "landmarks")
            terms["landmarks"] = obs.term(dtype)
            scales["landmarks"] = np.sqrt(weights["landmarks"] / obs.count)
        if not terms:
            raise FitError("every term has weight 0; nothing to fit.")
        arrays = _cached(
            surf, ("arrays", dtype), lambda s=surf: SurfaceArrays.from_surface(s, dtype)
        )
        problem = _Problem(
            lsetup.pose_map(dtype),
            arrays,
            terms,
            {k: jnp.asarray(v, dtype) for k, v in scales.items()},
        )
        opt = _make_solver(solver, "cg", 0, 0, rtol, atol, cg_steps, dtype)
        solved = _solve(opt, y, problem, max_steps)
        y, steps = solved[0], int(solved[2])
        total += steps
        shape = f"{S_l.shape[1]}x{S_l.shape[0]}"
        out = _finish(lsetup, solved, total, [], prefix=f"level {shape}: ")
        history.append(
            {
                "stage": f"level {lv}",
                "shape": S_l.shape[:2],
                "pixels": int(pix.size),
                "steps": steps,
                "cost": out.cost,
                "message": out.message,
                "success": out.success,
            }
        )
        if not _tree_finite(y):
            break
    bar.close()
    return dataclasses.replace(out, history=tuple(history))


def _relevel(setup: _Setup, surface: Surface) -> _Setup:
    """The same parameters and start pose on another subdivision level of the same mesh."""
    new = object.__new__(_Setup)
    new.__dict__.update(setup.__dict__)
    new.surface = surface
    return new
