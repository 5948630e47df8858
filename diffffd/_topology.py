"""Host-side mesh connectivity (NumPy): edges, boundary loops, one-rings, Loop refinement.

Nothing here knows positions; it is computed once per topology and reused for every pose
(OpenSubdiv's ``Far`` layer).

Orders (documented conventions used by every level):

- **Edge order**: the edges of a mesh are its unique undirected vertex pairs ``(lo, hi)``,
  ``lo < hi``, sorted lexicographically.
- **Face edges**: ``face_edges[f] = (edge(v0, v1), edge(v1, v2), edge(v2, v0))`` for face
  ``f = (v0, v1, v2)``.
- **Refined vertex order**: the ``n`` old vertices first (vertex points, same indices), then one
  edge point per edge in edge order: the edge point of edge ``e`` has index ``n + e``. So at every
  level, finest vertex ``i`` descends from coarse vertex ``i`` for ``i < n``.
- **Child-face order**: face ``f = (a, b, c)`` with edge points ``ab, bc, ca`` has children
  ``4f + 0 = (a, ab, ca)``, ``4f + 1 = (ab, b, bc)``, ``4f + 2 = (ca, bc, c)``,
  ``4f + 3 = (ab, bc, ca)`` (the centre); all keep the parent's orientation. Hence finest face
  ``F`` at level ``L`` descends from coarse face ``F // 4**L``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Topology", "refine_triangles", "boundary_loops", "vertex_ring"]


@dataclass(frozen=True, eq=False)
class Topology:
    """Connectivity of one level of a (valid, consistently oriented, manifold) triangle mesh.

    Attributes:
        n_vertices: number of vertices ``n``.
        triangles: ``(m, 3)`` int64.
        edges: ``(E, 2)`` int64 undirected edges ``(lo, hi)`` in edge order.
        face_edges: ``(m, 3)`` edge index of each face side (see module docstring).
        edge_opposite: ``(E, 2)`` the vertex opposite each edge in its (up to) two faces;
            ``edge_opposite[e, 1]`` is meaningless where ``edge_is_boundary[e]``.
        edge_is_boundary: ``(E,)`` bool, edge in exactly one face.
        valence: ``(n,)`` number of incident edges.
        is_boundary_vertex: ``(n,)`` bool.
        boundary_prev, boundary_next: ``(n,)`` the boundary neighbours before and after a
            boundary vertex along its loop (loops follow the face orientation); equal to the
            vertex itself for interior vertices.
    """

    n_vertices: int
    triangles: np.ndarray
    edges: np.ndarray
    face_edges: np.ndarray
    edge_opposite: np.ndarray
    edge_is_boundary: np.ndarray
    valence: np.ndarray
    is_boundary_vertex: np.ndarray
    boundary_prev: np.ndarray
    boundary_next: np.ndarray

    @classmethod
    def from_triangles(cls, triangles: np.ndarray, n_vertices: int) -> Topology:
        tri = np.asarray(triangles, dtype=np.int64)
        m = tri.shape[0]
        n = int(n_vertices)
        tail = tri.ravel()  # side j of face f starts at tri[f, j]
        head = tri[:, [1, 2, 0]].ravel()
        opp = tri[:, [2, 0, 1]].ravel()
        lo = np.minimum(tail, head)
        hi = np.maximum(tail, head)
        key = lo * n + hi
        # One sort gives the edges, each side's edge index and both occurrences of each edge.
        order = np.argsort(key)
        ks = key[order]
        is_first = np.empty(ks.size, dtype=bool)
        is_first[0] = True
        np.not_equal(ks[1:], ks[:-1], out=is_first[1:])
        first_pos = np.flatnonzero(is_first)
        n_edges = first_pos.size
        counts = np.diff(np.append(first_pos, ks.size))
        uniq = ks[first_pos]
        edges = np.stack([uniq // n, uniq % n], axis=1)
        inverse = np.empty(ks.size, dtype=np.int64)
        inverse[order] = np.cumsum(is_first) - 1
        face_edges = inverse.reshape(m, 3)

        first = order[first_pos]
        edge_opposite = np.empty((n_edges, 2), dtype=np.int64)
        edge_opposite[:, 0] = opp[first]
        edge_opposite[:, 1] = opp[first]
        second_mask = counts == 2
        edge_opposite[second_mask, 1] = opp[order[first_pos[second_mask] + 1]]
        edge_is_boundary = counts == 1

        valence = np.bincount(edges.ravel(), minlength=n).astype(np.int64)
        is_bv = np.zeros(n, dtype=bool)
        is_bv[edges[edge_is_boundary].ravel()] = True

        # Directed boundary sides: the side (tail -> head) of the one face holding the edge.
        bside = first[edge_is_boundary]
        bt, bh = tail[bside], head[bside]
        prev = np.arange(n, dtype=np.int64)
        nxt = np.arange(n, dtype=np.int64)
        nxt[bt] = bh
        prev[bh] = bt
        return cls(
            n_vertices=n,
            triangles=tri,
            edges=edges,
            face_edges=face_edges,
            edge_opposite=edge_opposite,
            edge_is_boundary=edge_is_boundary,
            valence=valence,
            is_boundary_vertex=is_bv,
            boundary_prev=prev,
            boundary_next=nxt,
        )

    @property
    def n_faces(self) -> int:
        return int(self.triangles.shape[0])

    @property
    def n_edges(self) -> int:
        return int(self.edges.shape[0])

    def refined(self) -> Topology:
        """Topology after one Loop (1-to-4) refinement step."""
        return Topology.from_triangles(
            refine_triangles(self.triangles, self.face_edges, self.n_vertices),
            self.n_vertices + self.n_edges,
        )


def refine_triangles(triangles: np.ndarray, face_edges: np.ndarray, n_vertices: int) -> np.ndarray:
    """Child faces of a 1-to-4 split, in the child-face order of the module docstring."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    ab, bc, ca = (n_vertices + face_edges[:, j] for j in range(3))
    children = np.stack(
        [
            np.stack([a, ab, ca], axis=1),
            np.stack([ab, b, bc], axis=1),
            np.stack([ca, bc, c], axis=1),
            np.stack([ab, bc, ca], axis=1),
        ],
        axis=1,
    )
    return children.reshape(-1, 3)


def boundary_loops(topology: Topology) -> list[np.ndarray]:
    """The boundary loops as ordered vertex index arrays, following the face orientation.

    Loops are listed by their smallest vertex index, each starting at that vertex.
    """
    nxt = topology.boundary_next
    todo = np.flatnonzero(topology.is_boundary_vertex)
    seen = np.zeros(topology.n_vertices, dtype=bool)
    loops = []
    for v in todo.tolist():
        if seen[v]:
            continue
        loop = [v]
        seen[v] = True
        w = int(nxt[v])
        while w != v:
            loop.append(w)
            seen[w] = True
            w = int(nxt[w])
        loops.append(np.asarray(loop, dtype=np.int64))
    return loops


def vertex_ring(triangles: np.ndarray, v: int) -> tuple[np.ndarray, bool]:
    """Ordered one-ring of vertex ``v`` and whether ``v`` is on the boundary.

    The ring follows the face orientation: for faces ``(v, b, c)`` it goes ``b -> c``. For a
    boundary vertex it starts at the next boundary neighbour and ends at the previous one.
    """
    tri = np.asarray(triangles)
    rows, cols = np.nonzero(tri == v)
    link = {}
    for f, j in zip(rows.tolist(), cols.tolist(), strict=False):
        link[int(tri[f, (j + 1) % 3])] = int(tri[f, (j + 2) % 3])
    targets = set(link.values())
    starts = [b for b in link if b not in targets]
    boundary = bool(starts)
    start = starts[0] if boundary else min(link)
    ring = [start]
    w = link.get(start)
    while w is not None and w != start:
        ring.append(w)
        w = link.get(w)
    return np.asarray(ring, dtype=np.int64), boundary
