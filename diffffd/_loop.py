"""Loop subdivision rules as sparse matrices (host, float64).

The weights are small pure functions named by rule (OpenSubdiv's ``Sdc`` masks); the matrix
builders apply them to a :class:`~diffffd._topology.Topology` (docs/method.md §Loop rules,
§Border rules, §Limit masks and limit tangents):

- interior edge point ``E = 3/8 (v0 + v1) + 1/8 (v2 + v3)``;
- boundary edge point ``E = 1/2 (v0 + v1)``;
- smooth (interior) vertex point ``V' = (1 - k beta) v + beta sum q_i`` with Loop's original
  ``beta(k) = (5/8 - (3/8 + 1/4 cos(2 pi / k))**2) / k`` (not Warren's ``3 / (8k)``);
- boundary vertex point ``V' = 3/4 v + 1/8 (a + b)``;
- limit masks: interior ``(1 - k chi) v + chi sum q_i`` with ``chi = 1 / (k + 3 / (8 beta))``,
  boundary ``2/3 v + 1/6 (a + b)``.

Every row of every matrix sums to 1.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from diffffd._topology import Topology

__all__ = [
    "loop_beta",
    "limit_chi",
    "subdivision_matrix",
    "limit_matrix",
    "tangent_masks",
]


def loop_beta(k):
    """Loop's original vertex-point neighbour weight for valence ``k``."""
    k = np.asarray(k, dtype=np.float64)
    return (5.0 / 8.0 - (3.0 / 8.0 + 0.25 * np.cos(2.0 * np.pi / k)) ** 2) / k


def limit_chi(k):
    """Neighbour weight of the interior limit mask for valence ``k``."""
    k = np.asarray(k, dtype=np.float64)
    return 1.0 / (k + 3.0 / (8.0 * loop_beta(k)))


def tangent_masks(k: int) -> tuple[np.ndarray, np.ndarray]:
    """Interior limit tangent masks: ``t1 = sum cos(2 pi i / k) q_i``, ``t2 = sum sin(...) q_i``."""
    i = np.arange(k)
    return np.cos(2 * np.pi * i / k), np.sin(2 * np.pi * i / k)


def _vertex_rule_coo(topo: Topology, self_w, nbr_w, boundary_self, boundary_nbr):
    """COO entries of a per-vertex rule (smooth mask on interior, boundary mask on the border)."""
    n = topo.n_vertices
    k = topo.valence
    bv = topo.is_boundary_vertex
    verts = np.arange(n)
    # Self weights.
    # The weights depend on the valence only: evaluate them once per valence.
    table = np.arange(int(k.max()) + 1 if k.size else 1, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        self_t, nbr_t = self_w(np.maximum(table, 1)), nbr_w(np.maximum(table, 1))
    w_self = np.where(bv, boundary_self, self_t[k])
    rows = [verts]
    cols = [verts]
    vals = [w_self]
    # Interior neighbours through edges (both directions).
    e0, e1 = topo.edges[:, 0], topo.edges[:, 1]
    for u, v in ((e0, e1), (e1, e0)):
        keep = ~bv[u]
        rows.append(u[keep])
        cols.append(v[keep])
        vals.append(nbr_t[k[u[keep]]])
    # Boundary neighbours.
    b = np.flatnonzero(bv)
    for nb in (topo.boundary_prev[b], topo.boundary_next[b]):
        rows.append(b)
        cols.append(nb)
        vals.append(np.full(b.size, boundary_nbr))
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)


def subdivision_matrix(topo: Topology) -> sp.csr_matrix:
    """The ``(n + E, n)`` matrix of one Loop step (vertex points, then edge points)."""
    n, n_e = topo.n_vertices, topo.n_edges
    vr, vc, vv = _vertex_rule_coo(
        topo,
        self_w=lambda k: 1.0 - k * loop_beta(k),
        nbr_w=loop_beta,
        boundary_self=0.75,
        boundary_nbr=0.125,
    )
    er = n + np.arange(n_e)
    bnd = topo.edge_is_boundary
    ends_w = np.where(bnd, 0.5, 0.375)
    opp_w = np.where(bnd, 0.0, 0.125)
    rows = np.concatenate([vr, er, er, er, er])
    cols = np.concatenate(
        [vc, topo.edges[:, 0], topo.edges[:, 1], topo.edge_opposite[:, 0], topo.edge_opposite[:, 1]]
    )
    vals = np.concatenate([vv, ends_w, ends_w, opp_w, opp_w])
    keep = vals != 0.0
    mat = sp.coo_matrix((vals[keep], (rows[keep], cols[keep])), shape=(n + n_e, n))
    return mat.tocsr()


def limit_matrix(topo: Topology) -> sp.csr_matrix:
    """The ``(n, n)`` limit-position masks of the vertices of ``topo``."""
    n = topo.n_vertices
    r, c, v = _vertex_rule_coo(
        topo,
        self_w=lambda k: 1.0 - k * limit_chi(k),
        nbr_w=limit_chi,
        boundary_self=2.0 / 3.0,
        boundary_nbr=1.0 / 6.0,
    )
    return sp.coo_matrix((v, (r, c)), shape=(n, n)).tocsr()
