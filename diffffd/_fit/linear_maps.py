"""The linear maps of the linear fits and the host solver, host NumPy/SciPy (no JAX): control
points to control-plus-ghost points (:func:`extended_point_map`), to fixed barycentric
combinations of finest limit positions (:func:`observation_matrix`), the affine-precise control
Laplacian (:func:`laplacian_matrix`) and the rigidity arrays; and the names of the photometric
penalties. :mod:`diffffd._fit.residuals` re-exports them beside its (JAX) residual terms.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from diffffd._surface import Surface

__all__ = [
    "PENALTIES",
    "extended_point_map",
    "observation_matrix",
    "laplacian_matrix",
    "rigidity_arrays",
]

PENALTIES = ("l2", "charbonnier", "huber", "cauchy")


def laplacian_matrix(triangles: np.ndarray, n: int, points: np.ndarray | None = None):
    """Graph Laplacian ``(n, n)`` over the control edges of ``triangles`` (CSR, float64).

    Row ``i`` is ``u_i - sum_j w_ij u_j`` over the neighbours ``j`` of ``i``. Without
    ``points`` the weights are uniform (``1 / valence``, the umbrella operator). With the rest
    ``points (n, 2)`` they are *affine-precise*: the weights closest to uniform (least squares)
    with ``sum_j w_ij = 1`` and ``sum_j w_ij x_j = x_i``, so that ``L u = 0`` for every affine
    displacement ``u`` and the smoothness term never fights a rotation, scaling or shear (like
    a thin-plate spline's bending energy). A vertex whose neighbours admit no such weights (a
    corner with two neighbours) gets a zero row; its neighbours' rows still involve it.
    """
    t = np.asarray(triangles, dtype=np.int64)
    i = np.concatenate([t[:, 0], t[:, 1], t[:, 2], t[:, 1], t[:, 2], t[:, 0]])
    j = np.concatenate([t[:, 1], t[:, 2], t[:, 0], t[:, 0], t[:, 1], t[:, 2]])
    A = sp.csr_matrix((np.ones(i.size), (i, j)), shape=(n, n))
    A.data[:] = 1.0  # each undirected edge once per direction
    A.sort_indices()
    if points is None:
        deg = np.asarray(A.sum(axis=1)).ravel()
        inv = np.divide(1.0, deg, out=np.zeros_like(deg), where=deg > 0)
        return (sp.identity(n, format="csr") - sp.diags(inv) @ A).tocsr()
    x = np.asarray(points, dtype=np.float64)
    data = np.empty(A.nnz)
    keep = np.ones(n, dtype=bool)
    for v in range(n):
        lo, hi = A.indptr[v], A.indptr[v + 1]
        nb = A.indices[lo:hi]
        k = nb.size
        w0 = np.full(k, 1.0 / k)
        C = np.vstack([np.ones(k), (x[nb] - x[v]).T])  # (3, k): sum w = 1, sum w e = 0
        rhs = np.array([1.0, 0.0, 0.0])
        # w = w0 + C^T z with C C^T z = rhs - C w0 (minimum-norm correction; lstsq if singular)
        z = np.linalg.lstsq(C @ C.T, rhs - C @ w0, rcond=None)[0]
        w = w0 + C.T @ z
        scale = max(float(np.abs(x[nb] - x[v]).max()), 1e-300)
        if np.abs(C @ w - rhs).max() > 1e-9 * max(scale, 1.0):
            keep[v] = False  # e.g. a corner with two neighbours: no affine-precise weights
        data[lo:hi] = w
    W = sp.csr_matrix((data, A.indices.copy(), A.indptr.copy()), shape=(n, n))
    return (sp.diags(keep.astype(np.float64)) @ (sp.identity(n, format="csr") - W)).tocsr()


def rigidity_arrays(points: np.ndarray, triangles: np.ndarray):
    """``(rest_inverse (m, 2, 2), sqrt_area (m,))`` of the reference control triangles."""
    x = np.asarray(points, dtype=np.float64)[triangles]
    E = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]], axis=-1)
    area = 0.5 * np.abs(np.linalg.det(E))
    return np.linalg.inv(E), np.sqrt(area)


def _rotation_blocks(normal: np.ndarray, scale: np.ndarray) -> np.ndarray:
    c, s = np.cos(normal), np.sin(normal)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2) * scale[:, None, None]


def extended_point_map(surface: Surface, tension, normal, *, check: bool = True) -> sp.csr_matrix:
    """The linear map ``(2 (n + g), 2 n)`` from control points to control-plus-ghost points.

    For fixed ``tension (k,)`` and ``normal (k,)`` the ghosts are linear in the control points
    (docs/method.md §Ghost points); rows and columns are flattened ``(x0, y0, x1, y1, ...)``. Checked against
    :meth:`Surface.extended_points_numpy` on the rest pose when built (``RuntimeError`` if the
    ghost formulas ever disagree).
    """
    lay = surface.layout
    n, g = lay.n_control, lay.n_ghost
    tension = np.asarray(tension, dtype=np.float64)
    normal = np.asarray(normal, dtype=np.float64)
    rows, cols, vals = [], [], []

    def block(r_vertex, c_vertex, mats):
        # Add 2x2 blocks mats (B, 2, 2) at (r_vertex, c_vertex) (B,) each.
        rr = 2 * np.asarray(r_vertex)[:, None, None] + np.arange(2)[None, :, None]
        cc = 2 * np.asarray(c_vertex)[:, None, None] + np.arange(2)[None, None, :]
        rows.append(np.broadcast_to(rr, mats.shape).ravel())
        cols.append(np.broadcast_to(cc, mats.shape).ravel())
        vals.append(mats.ravel())

    eye = np.eye(2)
    block(np.arange(n), np.arange(n), np.broadcast_to(eye, (n, 2, 2)))
    nb = lay.border_p.size
    if nb:
        sl = lay.border_slot
        spread = getattr(lay, "border_spread", np.ones(nb))
        T = _rotation_blocks(normal[sl], spread / (6.0 * tension[sl]))
        I = np.broadcast_to(eye, (nb, 2, 2))
        gm = n + 2 * np.arange(nb)  # G- ; G+ is gm + 1
        for ghost, sign in ((gm, -1.0), (gm + 1, 1.0)):
            block(ghost, lay.border_p, I)
            block(ghost, lay.border_b, sign * T)
            block(ghost, lay.border_a, -sign * T)
    ns = lay.spoke_p.size
    if ns:
        # g_s = P + (R/t) sum_{s' ~ s} (w_{s'} . se_s) (q_{s'} - P)
        base = n + 2 * nb
        sl = lay.interior_slot[lay.spoke_islot]
        RT = _rotation_blocks(normal[sl], 1.0 / tension[sl])  # (ns, 2, 2) per spoke s
        block(base + np.arange(ns), lay.spoke_p, np.broadcast_to(eye, (ns, 2, 2)))
        same = lay.spoke_islot[:, None] == lay.spoke_islot[None, :]
        s_idx, t_idx = np.nonzero(same)
        coef = np.einsum("ij,ij->i", lay.spoke_w[t_idx], lay.spoke_se[s_idx])
        M = RT[s_idx] * coef[:, None, None]
        block(base + s_idx, lay.spoke_q[t_idx], M)
        block(base + s_idx, lay.spoke_p[s_idx], -M)
    E = sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(2 * (n + g), 2 * n),
    )
    E.sum_duplicates()
    if not check:  # the host solvers rebuild it every step (checked once per surface)
        return E
    rest = surface.mesh.points
    want = surface.extended_points_numpy(rest, tension=tension, normal=normal)
    got = (E @ rest.ravel()).reshape(-1, 2)
    scale = max(float(np.abs(rest).max()), 1.0)
    if not np.allclose(got, want, rtol=0.0, atol=1e-9 * scale):
        raise RuntimeError(
            "diffffd._residuals.extended_point_map disagrees with diffffd._ghosts.ghost_positions; "
            "the ghost formulas changed without this linear map."
        )
    return E


def observation_matrix(surface: Surface, rows: sp.spmatrix, extended_map: sp.spmatrix):
    """``(2 P, 2 n)`` map from flattened control points to ``rows @ finest`` (flattened).

    ``rows (P, N)`` are fixed combinations of finest vertices (barycentric rows of landmarks,
    or a selection of vertices for a pose); ``extended_map`` is :func:`extended_point_map`.
    """
    S = surface.limit_stencil.to_csr()
    M = sp.csr_matrix(rows) @ S  # (P, n + g)
    return (sp.kron(M, sp.identity(2), format="csr") @ extended_map).tocsr()
