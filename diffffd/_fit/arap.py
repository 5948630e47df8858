"""Landmark and pose fits with rigidity by local-global iterations (docs/method.md §Solvers).

With positions only and no fold-over barrier, every term of a landmark or pose fit but the
rigidity is quadratic in the control points ``X``, and the rigidity is the as-rigid-as-possible
energy of :mod:`diffffd._pins` (``sum_f area_f min_R ||J_f - R||_F^2``, scaled as in
:func:`diffffd._fit.problem.regulariser_terms`). So the objective is minimised as
:class:`diffffd.Pins` minimises its energy, with the data terms as soft pins (Sorkine & Alexa
2007): the *local step* takes the rotation closest to each control triangle's ``J_f``; the
*global step* minimises the whole objective for those rotations, a linear least-squares
problem whose normal matrix ``sum_t w_t M_t^T M_t + s L`` (``L`` the cotangent Laplacian) is
factored once on the host. Each iteration never increases the cost; no JAX compilation.

It stops when no control point moves more than ``atol`` px (default ``1e-6``) in an iteration,
or after ``max_steps`` iterations (default 500: ``success`` is then False).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from diffffd._fit.linear_maps import extended_point_map, laplacian_matrix, observation_matrix
from diffffd._fit.problem import _Setup, cached
from diffffd._fit.report import HOST_RESULTS, Stage, result_of

__all__ = ["arap_solve"]


def _gradient_operator(points: np.ndarray, triangles: np.ndarray):
    """``(G (2m, n), area (m,))``: row ``2f + c`` of ``G @ X`` is column ``c`` of ``J_f``."""
    from diffffd._pins import _triangle_gradients  # _pins imports JAX: only for ARAP fits

    H, area = _triangle_gradients(points, triangles)
    m, n = triangles.shape[0], points.shape[0]
    rows = (2 * np.arange(m)[:, None, None] + np.arange(2)[None, None, :]).repeat(3, 1)
    cols = np.broadcast_to(triangles[:, :, None], (m, 3, 2))
    G = sp.csr_matrix((H.ravel(), (rows.ravel(), cols.ravel())), shape=(2 * m, n))
    return G, area


def _closest_rotations(GX: np.ndarray) -> np.ndarray:
    """``(2m, 2)`` stacked columns of the rotation closest to each ``J_f`` (identity if none)."""
    J = GX.reshape(-1, 2, 2).transpose(0, 2, 1)  # (m, r, c)
    u = J[:, 0, 0] + J[:, 1, 1]
    v = J[:, 1, 0] - J[:, 0, 1]
    norm = np.hypot(u, v)
    ok = norm > 0
    c = np.where(ok, u / np.where(ok, norm, 1.0), 1.0)
    s = np.where(ok, v / np.where(ok, norm, 1.0), 0.0)
    R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (m, r, c)
    return R.transpose(0, 2, 1).reshape(-1, 2)


def arap_solve(setup: _Setup, obs_list, weights, reg, options, start: np.ndarray, history):
    """Local-global fit of observations + smoothness + rigidity from ``start (n, 2)``.

    Works on flattened coordinates ``(x0, y0, x1, y1, ...)``, so ghost maps that mix x and y
    (interpolating vertices with a non-zero normal) are handled too. Returns a
    :class:`~diffffd._fit.report.FitResult`.
    """
    surface = setup.surface
    mesh = surface.mesh
    n = surface.n_control
    key = ("ext", setup.tension0.tobytes(), setup.normal0.tobytes())
    E = cached(surface, key, lambda: extended_point_map(surface, setup.tension0, setup.normal0))
    G, area = cached(
        surface, "arap_gradients", lambda: _gradient_operator(mesh.points, mesh.triangles)
    )
    eye2 = sp.identity(2, format="csr")
    G2 = cached(surface, "arap_gradients_xy", lambda: sp.kron(G, eye2, format="csr"))
    # Quadratic terms (name, weight / count, matrix, offset, target, squared row weights).
    terms = []
    for obs, w in zip(obs_list, weights, strict=True):
        M = observation_matrix(surface, obs.rows, E)
        terms.append(
            (obs.name, w / obs.count, M, 0.0, obs.target.ravel(), np.repeat(obs.row_weights, 2))
        )
    if reg.smoothness > 0:
        L = cached(surface, "laplacian", lambda: laplacian_matrix(mesh.triangles, n, mesh.points))
        L2 = sp.kron(L, eye2, format="csr")
        terms.append(("smoothness", reg.smoothness / n, L2, mesh.points.ravel(), 0.0, 1.0))
    rigid = reg.rigidity / (mesh.n_triangles * float(np.mean(area)))
    row_area = np.repeat(area, 4)

    cols = (2 * setup.free[:, None] + np.arange(2)).ravel()
    X0 = setup.points0.ravel()
    GtA = (G2.T @ sp.diags(row_area)).tocsr()
    Q = GtA @ G2 * rigid
    g = rigid * (GtA @ (G2 @ X0))  # the rigidity's gradient part at X0
    for _, scale, M, offset, target, rw2 in terms:
        MtD = (M.T @ sp.diags(scale * np.broadcast_to(rw2, M.shape[0]))).tocsr()
        Q = Q + MtD @ M
        g = g + MtD @ (M @ (X0 - offset) - target)
    K = sp.csc_matrix(Q[cols][:, cols])
    eps = 1e-12 * max(float(K.diagonal().max(initial=0.0)), 1e-300)
    lu = spla.splu(
        (K + eps * sp.identity(K.shape[0], format="csc")).tocsc(),
        permc_spec="MMD_AT_PLUS_A",
        diag_pivot_thresh=0.0,
        options={"SymmetricMode": True},
    )
    GtA_free = rigid * GtA[cols]
    g_free = np.asarray(g[cols])

    def rotations(X):  # (4m,) flattened like G2 @ X: entry 2 (2f + c) + r is R_f[r, c]
        return _closest_rotations((G2 @ X).reshape(-1, 2)).ravel()

    max_steps = 500 if options.max_steps is None else options.max_steps
    atol = 1e-6 if options.atol is None else options.atol
    X = np.array(start, np.float64).ravel()
    result, steps = HOST_RESULTS.nonlinear_max_steps_reached, max_steps
    for k in range(max_steps):
        # One refinement step from the current point: the ``eps I`` shift (for components no
        # data term holds) damps the step but not the fixed point, which solves K u = rhs.
        u = X[cols] - X0[cols]
        u = u + lu.solve(GtA_free @ rotations(X) - g_free - K @ u)
        X_new = X0.copy()
        X_new[cols] += u
        moved = float(np.abs(X_new - X).max(initial=0.0))
        X = X_new
        if not np.isfinite(moved):
            result, steps = HOST_RESULTS.nonfinite, k + 1
            break
        if moved <= atol:
            result, steps = HOST_RESULTS.successful, k + 1
            break

    norms, cost = {}, 0.0
    for name, scale, M, offset, target, rw2 in terms:
        r2 = float(np.sum(rw2 * (M @ (X - offset) - target) ** 2))
        norms[name] = float(np.sqrt(r2))
        cost += scale * r2
    e = float(np.sum(row_area * (G2 @ X - rotations(X)) ** 2))
    norms["rigidity"] = float(np.sqrt(e))
    cost += rigid * e
    history = list(history)
    history.append(
        {
            "stage": "arap",
            "steps": steps,
            "cost": cost,
            "message": "local-global iterations",
            "success": result == HOST_RESULTS.successful,
        }
    )
    return result_of(
        (X.reshape(n, 2), setup.tension0, setup.normal0),
        result,
        steps,
        norms,
        cost,
        history,
        Stage("arap", max_steps, "arap (local-global)"),
    )
