"""Linear fits: positions only with quadratic terms, one sparse least-squares solve
(docs/method.md §Solvers).

With positions only and quadratic terms (landmarks/pose + smoothness), the residual is
``B u + c`` in the control displacement ``u``: ``B`` is built on the host in float64 from the
limit stencil rows and the (linear) ghost map, and one sparse solve of the normal equations
(LU of ``B^T B + eps I`` with iterated-Tikhonov refinement, which converges to the minimum-norm
solution when the data leave directions free) gives the answer. No iterations, no compilation;
per-surface topology (stencil CSR, ghost map, Laplacian) is cached.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from diffffd._fit.linear_maps import extended_point_map, laplacian_matrix, observation_matrix
from diffffd._fit.problem import _Setup, cached


def linear_solve(setup: _Setup, obs_list, weights, smoothness):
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
    E = cached(surface, key, lambda: extended_point_map(surface, setup.tension0, setup.normal0))
    E1 = cached(surface, key + ("scalar",), lambda: _scalar_map(E))
    S = cached(surface, "limit_csr", lambda: surface.limit_stencil.to_csr())
    L = None
    if smoothness > 0:
        L = cached(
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
