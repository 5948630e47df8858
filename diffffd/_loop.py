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

from diffffd._stencil import Factor
from diffffd._topology import Topology, VertexRings

__all__ = [
    "loop_beta",
    "limit_chi",
    "subdivision_factor",
    "limit_factor",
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


def _vertex_rule_rows(rings: VertexRings, self_w, nbr_w, boundary_self, boundary_nbr):
    """Columns and weights of a per-vertex rule, one entry-major ``(1 + K, rows)`` pair per block of
    ``rings.neighbours``: the vertex first, then its neighbours (the smooth mask on interior
    vertices, the boundary mask's two border neighbours on the border), padding with weight
    0 on the vertex itself."""
    k = rings.valence
    bv = rings.is_boundary_vertex
    # The weights depend on the valence only: evaluate them once per valence.
    table = np.arange(int(k.max()) + 1 if k.size else 1, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        self_t, nbr_t = self_w(np.maximum(table, 1)), nbr_w(np.maximum(table, 1))
    out = []
    first = 0
    for nb in rings.neighbours:
        width, rows = nb.shape
        sl = slice(first, first + rows)
        verts = np.arange(first, first + rows, dtype=np.int32)
        kb, bvb = k[sl], bv[sl]
        invalid = nb < 0
        cols = np.empty((1 + width, rows), dtype=np.int32)
        cols[0] = verts
        cols[1:] = nb
        # (np.copyto with a mask and plain broadcasting products: np.where broadcasting a
        # row along the entries is ten times slower here)
        np.copyto(cols[1:], np.broadcast_to(verts, nb.shape), where=invalid)
        w = np.empty((1 + width, rows), dtype=np.float64)
        w[0] = np.where(bvb, boundary_self, self_t[kb])
        np.multiply(~invalid, nbr_t[kb] * ~bvb, out=w[1:])
        b = np.flatnonzero(bvb)
        vb = first + b
        cols[1, b], cols[2, b] = rings.boundary_prev[vb], rings.boundary_next[vb]
        cols[3:, b] = vb
        w[1:3, b] = boundary_nbr
        out.append((cols, w))
        first += rows
    return out


def subdivision_factor(topo: Topology, rings: VertexRings | None = None) -> Factor:
    """One Loop step as a :class:`~diffffd._stencil.Factor` ``(n + E, n)``: blocks of vertex
    points (one per block of rings), then a block of edge points (width 4). ``rings`` are ``topo``'s
    :class:`~diffffd._topology.VertexRings` (computed, with one sort, if not given)."""
    if rings is None:
        rings = topo.vertex_rings(topo.edge_rings())
    blocks = _vertex_rule_rows(
        rings,
        self_w=lambda k: 1.0 - k * loop_beta(k),
        nbr_w=loop_beta,
        boundary_self=0.75,
        boundary_nbr=0.125,
    )
    bnd = topo.edge_is_boundary
    ec = np.concatenate([topo.edges.T, topo.edge_opposite.T]).astype(np.int32)
    ew = np.empty((4, topo.n_edges))
    ew[:2] = np.where(bnd, 0.5, 0.375)
    ew[2:] = np.where(bnd, 0.0, 0.125)
    blocks.append((ec, ew))
    return _factor(blocks, topo.n_vertices)


def limit_factor(rings: VertexRings) -> Factor:
    """The limit-position masks of the vertices of ``rings`` as a
    :class:`~diffffd._stencil.Factor` ``(n, n)`` (one block per block of rings)."""
    blocks = _vertex_rule_rows(
        rings,
        self_w=lambda k: 1.0 - k * limit_chi(k),
        nbr_w=limit_chi,
        boundary_self=2.0 / 3.0,
        boundary_nbr=1.0 / 6.0,
    )
    return _factor(blocks, rings.n_vertices)


def _factor(blocks, n_in: int) -> Factor:
    """A :class:`~diffffd._stencil.Factor` of the non-empty ``(cols, weights)`` blocks."""
    blocks = [(c, w) for c, w in blocks if c.shape[1]]
    return Factor(tuple(c for c, _ in blocks), tuple(w for _, w in blocks), n_in)
