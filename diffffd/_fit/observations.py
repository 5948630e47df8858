"""Landmark and pose observations and their fits (docs/method.md §Fitting energies).

An observation is a fixed combination of finest vertices and its target: landmarks are
barycentric rows of the finest rest triangle holding each source point (located once, on the
host, with a cached bucket grid), poses are finest vertices themselves. Positions-only fits
with quadratic terms are solved linearly (:mod:`diffffd._fit.linear`); others run the
nonlinear solver (:mod:`diffffd._fit.solve`) from the linear solution.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp

from diffffd._errors import FitError
from diffffd._fit.arap import arap_solve
from diffffd._fit.linear import linear_solve
from diffffd._fit.options import Regularisation, SolverOptions
from diffffd._fit.problem import (
    _as_row_weights,
    _as_xy,
    _Setup,
    cached,
    default_dtype,
    regulariser_scales,
)
from diffffd._fit.report import HOST_RESULTS, FitResult, Stage, finish, result_of, tree_finite
from diffffd._fit.sparse import HostOptions, host_solve
from diffffd._lazy import lazy
from diffffd._locate import locate_points
from diffffd._surface import Surface

# Imported on first use: linear and host fits need no JAX; the compiled ones import the
# residual modules and solvers where they build their problem.
jnp = lazy("jax.numpy")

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

    def term(self, dtype):
        """The compiled :class:`~diffffd._fit.residuals.Landmarks` term of these rows."""
        from diffffd._fit.residuals import Landmarks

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
    buckets = cached(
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
    be = cached(surface, "border_edges", lambda: _BorderEdges(surface))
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
    surface.check_rest("landmark location")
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


def _observation_problem(setup, obs_list, weights, reg: Regularisation, dtype):
    from diffffd._fit.compiled import _Problem, regulariser_terms
    from diffffd._fit.residuals import SurfaceArrays

    surface = setup.surface
    terms, scales = regulariser_terms(surface, reg, dtype)
    for obs, w in zip(obs_list, weights, strict=True):
        if w > 0:
            terms[obs.name] = obs.term(dtype)
            scales[obs.name] = np.sqrt(w / obs.count)
    scales = {k: jnp.asarray(v, dtype) for k, v in scales.items()}
    arrays = cached(surface, ("arrays", dtype), lambda: SurfaceArrays.from_surface(surface, dtype))
    return _Problem(setup.pose_map(dtype), arrays, terms, scales)


def pose_observations(surface: Surface, target_positions, vertices, weights, name="pose"):
    """Finest vertices ``vertices`` (default all) against ``target_positions``."""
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
    return _Observations(
        name, rows, idx[:, None], np.ones((idx.size, 1)), tgt, _as_row_weights(weights, idx.size)
    )


def fit_observations(
    setup: _Setup, obs_list, weights, reg: Regularisation, options: SolverOptions
) -> FitResult:
    """Fit landmark/pose observations: linear when possible, else nonlinear from the linear
    solution."""
    max_steps = 200 if options.max_steps is None else options.max_steps
    name = options.name
    linear = setup.linear_possible and reg.linear
    history = []
    points = None
    if setup.free.size and (linear or tree_finite(setup.points0)):
        points, norms, cost = linear_solve(setup, obs_list, weights, reg.smoothness)
        ok = tree_finite(points) and all(np.isfinite(v) for v in norms.values())
        res = HOST_RESULTS.successful if ok else HOST_RESULTS.nonfinite
        history.append(
            {"stage": "linear", "steps": 1, "cost": cost, "message": "linear solve", "success": ok}
        )
        if linear or not ok:
            pose = (points, setup.tension0, setup.normal0)
            return result_of(pose, res, 1, norms, cost, history, Stage("linear", 1, "linear"))
        if reg.rigidity_model == "arap" and setup.linear_possible and reg.foldover == 0:
            return arap_solve(setup, obs_list, weights, reg, options, points, history)
    if options.on_host:  # host float64, sparse normal equations, nothing compiled
        scales = regulariser_scales(setup.surface, reg)
        named = []
        for obs, w in zip(obs_list, weights, strict=True):
            if w > 0:
                named.append((obs, obs.name))
                scales[obs.name] = float(np.sqrt(w / obs.count))
        tol = 1e-10
        host = HostOptions(
            options.method,
            max_steps,
            rtol=tol if options.rtol is None else options.rtol,
            atol=tol if options.atol is None else options.atol,
        )
        y0 = setup.y0_host(points=points)
        solved = host_solve(setup, [], named, reg, scales, y0=y0, options=host)
    else:
        from diffffd._fit.solve import make_solver, solve  # imports JAX: default_dtype reads it

        dtype = default_dtype()
        problem = _observation_problem(setup, obs_list, weights, reg, dtype)
        y0 = setup.y0(points=points, dtype=dtype)
        tol = 1e-10 if dtype == jnp.float64 else 1e-6
        opt = make_solver(options, rtol=tol, atol=tol, cg_steps=50, dtype=dtype)
        solved = solve(opt, y0, problem, max_steps)
    out = finish(setup, solved, history, Stage(name, max_steps, name))
    history.append(
        {
            "stage": name,
            "steps": int(out.steps),
            "cost": out.cost,
            "message": out.message,
            "success": out.success,
        }
    )
    return dataclasses.replace(out, history=tuple(history))
