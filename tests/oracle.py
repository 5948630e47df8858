"""A plain, per-vertex implementation of one Loop step (docs/method.md §Loop rules and §Border
rules): the oracle for the stencils (invariant loop-oracle).

Written independently of diffffd's topology and matrix code: dictionaries and loops only.
"""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np


def plain_loop_step(points, triangles):
    """One Loop subdivision step; returns (new_points, new_triangles) with its own ordering."""
    P = [np.asarray(p, dtype=float) for p in points]
    opposite = defaultdict(list)
    neighbours = defaultdict(set)
    for a, b, c in triangles:
        for u, v, w in ((a, b, c), (b, c, a), (c, a, b)):
            key = (min(u, v), max(u, v))
            opposite[key].append(w)
            neighbours[u].add(v)
            neighbours[v].add(u)
    boundary_nbrs = defaultdict(list)
    for (u, v), opp in opposite.items():
        if len(opp) == 1:
            boundary_nbrs[u].append(v)
            boundary_nbrs[v].append(u)

    out = []
    for v in range(len(P)):
        if boundary_nbrs[v]:
            a, b = boundary_nbrs[v]
            out.append(0.75 * P[v] + 0.125 * (P[a] + P[b]))
        else:
            k = len(neighbours[v])
            beta = (5 / 8 - (3 / 8 + 0.25 * math.cos(2 * math.pi / k)) ** 2) / k
            out.append((1 - k * beta) * P[v] + beta * sum(P[q] for q in neighbours[v]))
    edge_index = {}
    for key, opp in sorted(opposite.items()):
        u, v = key
        if len(opp) == 1:
            e = 0.5 * (P[u] + P[v])
        else:
            e = 3 / 8 * (P[u] + P[v]) + 1 / 8 * (P[opp[0]] + P[opp[1]])
        edge_index[key] = len(out)
        out.append(e)
    new_tri = []
    for a, b, c in triangles:
        ab = edge_index[(min(a, b), max(a, b))]
        bc = edge_index[(min(b, c), max(b, c))]
        ca = edge_index[(min(c, a), max(c, a))]
        new_tri += [[a, ab, ca], [ab, b, bc], [ca, bc, c], [ab, bc, ca]]
    return np.array(out), np.array(new_tri)


def plain_limit_positions(points, triangles):
    """Limit positions of the vertices of a mesh (docs/method.md §Limit masks and limit tangents),
    plain loops."""
    P = np.asarray(points, dtype=float)
    count = defaultdict(int)
    neighbours = defaultdict(set)
    for a, b, c in triangles:
        for u, v in ((a, b), (b, c), (c, a)):
            count[(min(u, v), max(u, v))] += 1
            neighbours[u].add(v)
            neighbours[v].add(u)
    bn = defaultdict(list)
    for (u, v), c in count.items():
        if c == 1:
            bn[u].append(v)
            bn[v].append(u)
    out = np.empty_like(P)
    for v in range(len(P)):
        if bn[v]:
            a, b = bn[v]
            out[v] = 2 / 3 * P[v] + 1 / 6 * (P[a] + P[b])
        else:
            k = len(neighbours[v])
            beta = (5 / 8 - (3 / 8 + 0.25 * math.cos(2 * math.pi / k)) ** 2) / k
            chi = 1 / (k + 3 / (8 * beta))
            out[v] = (1 - k * chi) * P[v] + chi * sum(P[q] for q in neighbours[v])
    return out


def same_point_sets(a, b, tol=1e-9):
    """True when a and b hold the same points (as multisets, within tol)."""
    from scipy.spatial import cKDTree

    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        return False
    d_ab, _ = cKDTree(b).query(a)
    d_ba, _ = cKDTree(a).query(b)
    return bool(d_ab.max() <= tol and d_ba.max() <= tol)
