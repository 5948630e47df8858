"""Host-side mesh connectivity (NumPy): edges, boundary loops, one-rings, Loop refinement.

Nothing here knows positions; it is computed once per topology and reused for every pose
(OpenSubdiv's ``Far`` layer).

Orders (documented conventions used by every level):

- **Edge order**: the edges of a mesh built from triangles (:meth:`Topology.from_triangles`,
  the control level) are its unique undirected vertex pairs ``(lo, hi)``, ``lo < hi``, sorted
  lexicographically. A refined level (:meth:`Topology.refined`, built directly, no sort) lists
  first the two halves of every coarse edge ``e = (lo, hi)`` (edge ``2e`` is ``(lo, p)``, edge
  ``2e + 1`` is ``(hi, p)``, with ``p`` the edge point of ``e``), then the three inner edges
  of every coarse face ``f`` (edge ``2E + 3f + i`` joins ``(ab, bc)``, ``(bc, ca)``,
  ``(ca, ab)`` for ``i = 0, 1, 2``); every edge is still stored as ``(lo, hi)``, ``lo < hi``.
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
from typing import NamedTuple

import numpy as np

__all__ = [
    "Topology",
    "Rings",
    "VertexRings",
    "refine_triangles",
    "boundary_loops",
    "vertex_ring",
    "ring_from_links",
]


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
        edge_faces, edge_sides: ``(E, 2)`` the (up to) two faces of each edge and the side
            ``j`` (``0..2``) the edge is in each; slot 1 repeats slot 0 on the boundary.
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
    edge_faces: np.ndarray
    edge_sides: np.ndarray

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
        second = first.copy()
        second[second_mask] = order[first_pos[second_mask] + 1]
        edge_faces = np.stack([first // 3, second // 3], axis=1)
        edge_sides = np.stack([first % 3, second % 3], axis=1)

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
            edge_faces=edge_faces,
            edge_sides=edge_sides,
        )

    @property
    def n_faces(self) -> int:
        return int(self.triangles.shape[0])

    @property
    def n_edges(self) -> int:
        return int(self.edges.shape[0])

    def refined(self) -> Topology:
        """Topology after one Loop (1-to-4) refinement step, built directly from this one.

        Linear time (no sort): the children of every face, edge and vertex are known (see the
        module docstring for the refined edge order). Equal, up to that edge order, to
        ``Topology.from_triangles`` of the refined triangles.
        """
        n, n_e, m = self.n_vertices, self.n_edges, self.n_faces
        tri, fe, edges = self.triangles, self.face_edges, self.edges
        # (Preallocated outputs filled column by column and flat gathers: a refinement of a
        # few million faces is memory-bound, so every temporary counts.)
        # Half edge of side j of face f at its tail / head corner.
        is_lo_tail = tri == edges[:, 0][fe]
        h_tail = 2 * fe + (~is_lo_tail)
        h_head = 2 * fe + is_lo_tail  # the head is the other end
        inner = (2 * n_e + 3 * np.arange(m))[:, None] + np.arange(3)
        child_fe = np.empty((m, 4, 3), dtype=np.int64)
        child_fe[:, 0, 0], child_fe[:, 0, 1], child_fe[:, 0, 2] = (
            h_tail[:, 0],
            inner[:, 2],
            h_head[:, 2],
        )
        child_fe[:, 1, 0], child_fe[:, 1, 1], child_fe[:, 1, 2] = (
            h_head[:, 0],
            h_tail[:, 1],
            inner[:, 0],
        )
        child_fe[:, 2, 0], child_fe[:, 2, 1], child_fe[:, 2, 2] = (
            inner[:, 1],
            h_head[:, 1],
            h_tail[:, 2],
        )
        child_fe[:, 3] = inner
        child_fe = child_fe.reshape(-1, 3)
        new_tri = self.refined_triangles()
        new_edges = np.empty((2 * n_e + 3 * m, 2), dtype=np.int64)
        new_edges[0 : 2 * n_e : 2, 0], new_edges[1 : 2 * n_e : 2, 0] = edges[:, 0], edges[:, 1]
        new_edges[: 2 * n_e, 1] = np.repeat(n + np.arange(n_e), 2)
        pts = n + fe  # ab, bc, ca
        nxt_pts = pts[:, [1, 2, 0]]  # inner edge i joins points i and i + 1
        inner_edges = new_edges[2 * n_e :].reshape(m, 3, 2)
        np.minimum(pts, nxt_pts, out=inner_edges[:, :, 0])
        np.maximum(pts, nxt_pts, out=inner_edges[:, :, 1])

        # Faces and sides of each new edge.
        ef, es = self.edge_faces, self.edge_sides
        tail_is_lo = tri.ravel()[3 * ef + es] == edges[:, 0][:, None]  # (E, 2) per slot
        edge_faces = np.empty((2 * n_e + 3 * m, 2), dtype=np.int64)
        edge_sides = np.empty((2 * n_e + 3 * m, 2), dtype=np.int64)
        face_tail, face_head = 4 * ef + es, 4 * ef + (es + 1) % 3
        # the lo half (2e) is at the tail where the tail is lo, else at the head
        edge_faces[0 : 2 * n_e : 2] = np.where(tail_is_lo, face_tail, face_head)
        edge_faces[1 : 2 * n_e : 2] = np.where(tail_is_lo, face_head, face_tail)
        edge_sides[0 : 2 * n_e : 2] = es
        edge_sides[1 : 2 * n_e : 2] = es
        inf = edge_faces[2 * n_e :].reshape(m, 3, 2)
        ins = edge_sides[2 * n_e :].reshape(m, 3, 2)
        inf[:, :, 0] = (4 * np.arange(m))[:, None] + np.array([1, 2, 0])
        inf[:, :, 1] = (4 * np.arange(m) + 3)[:, None]
        ins[:, :, 0] = np.array([2, 0, 1])
        ins[:, :, 1] = np.arange(3)
        edge_opposite = new_tri.ravel()[3 * edge_faces + (edge_sides + 2) % 3]
        edge_is_boundary = np.concatenate(
            [np.repeat(self.edge_is_boundary, 2), np.zeros(3 * m, dtype=bool)]
        )
        valence = np.concatenate(
            [self.valence, np.where(self.edge_is_boundary, 4, 6).astype(np.int64)]
        )
        is_bv, prev, nxt = self._refined_border()
        return Topology(
            n_vertices=n + n_e,
            triangles=new_tri,
            edges=new_edges,
            face_edges=child_fe,
            edge_opposite=edge_opposite,
            edge_is_boundary=edge_is_boundary,
            valence=valence,
            is_boundary_vertex=is_bv,
            boundary_prev=prev,
            boundary_next=nxt,
            edge_faces=edge_faces,
            edge_sides=edge_sides,
        )

    def refined_triangles(self) -> np.ndarray:
        """The triangles of :meth:`refined` alone (what a level without edges needs)."""
        return refine_triangles(self.triangles, self.face_edges, self.n_vertices)

    def _refined_border(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``is_boundary_vertex``, ``boundary_prev`` and ``boundary_next`` of the refined level."""
        n, tri = self.n_vertices, self.triangles
        n_new = n + self.n_edges
        is_bv = np.concatenate([self.is_boundary_vertex, self.edge_is_boundary])
        prev = np.arange(n_new, dtype=np.int64)
        nxt = np.arange(n_new, dtype=np.int64)
        b = np.flatnonzero(self.edge_is_boundary)
        bf, bs = self.edge_faces[b, 0], self.edge_sides[b, 0]
        t, h, p = tri[bf, bs], tri[bf, (bs + 1) % 3], n + b
        nxt[t], nxt[p] = p, h
        prev[p], prev[h] = t, p
        return is_bv, prev, nxt

    # -- one-rings as padded arrays (vertex rules without sorting) ---------------------------
    #
    # Rings are stored entry-major, ``(K, rows)``, in two blocks of rows: ``head``, the
    # vertices of the level the rings were first computed for (width: their largest
    # valence), and ``tail``, every vertex that refinement added since (width 6: an edge
    # point has valence 6, or 4 on the border, and keeps it). Most rows of a deep level are
    # in the narrow tail.

    def edge_rings(self) -> Rings:
        """The incident edges of every vertex (all in ``head``), padded with ``-1``, in no
        particular order. One sort; the refined levels' rings follow from these without one
        (:meth:`refined_edge_rings`)."""
        n = self.n_vertices
        ends = self.edges.ravel()  # entry 2 e + j is end j of edge e
        order = np.argsort(ends, kind="stable")
        counts = self.valence
        width = max(int(counts.max()) if n else 1, 1)
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        slot = np.arange(ends.size) - np.repeat(start, counts)
        head = np.full((width, n), -1, dtype=np.int32)
        head[slot, ends[order]] = order // 2
        return Rings(head, np.empty((_TAIL, 0), dtype=np.int32))

    def _old_edge_rows(self, block: np.ndarray, first: int) -> np.ndarray:
        """Rings ``block`` of vertices ``first, first + 1, ...``: their edges after refinement
        (the half of each old edge at the vertex's end)."""
        valid = block >= 0
        e = np.where(valid, block, 0)
        me = np.arange(first, first + block.shape[1], dtype=np.int32)
        return np.where(valid, 2 * e + (self.edges[:, 0][e] != me), -1)

    def refined_edge_rings(self, rings: Rings) -> Rings:
        """The :meth:`edge_rings` of :meth:`refined`, from this level's ``rings`` (no sort).

        An old vertex keeps its valence: its edges are the halves of its old edges at its end.
        The edge point of edge ``e`` has the two halves of ``e`` and, in each face of ``e``,
        the two inner edges that touch it (module docstring's refined edge order).
        """
        n_e = self.n_edges
        new = np.empty((_TAIL, n_e), dtype=np.int32)
        new[0] = 2 * np.arange(n_e)
        new[1] = new[0] + 1
        ef, es = self.edge_faces, self.edge_sides
        base = 2 * n_e + 3 * ef
        bnd = self.edge_is_boundary
        new[2], new[3] = base[:, 0] + es[:, 0], base[:, 0] + (es[:, 0] + 2) % 3
        new[4] = np.where(bnd, -1, base[:, 1] + es[:, 1])
        new[5] = np.where(bnd, -1, base[:, 1] + (es[:, 1] + 2) % 3)
        nh = rings.head.shape[1]
        return Rings(
            self._old_edge_rows(rings.head, 0),
            np.concatenate([self._old_edge_rows(rings.tail, nh), new], axis=1),
        )

    def vertex_rings(self, rings: Rings) -> VertexRings:
        """This level's :class:`VertexRings` from its :meth:`edge_rings` ``rings``."""
        nh = rings.head.shape[1]
        lo, hi = self.edges[:, 0].astype(np.int32), self.edges[:, 1].astype(np.int32)

        def other(block, first):
            valid = block >= 0
            e = np.where(valid, block, 0)
            me = np.arange(first, first + block.shape[1], dtype=np.int32)
            return np.where(valid, lo[e] + hi[e] - me, -1)

        return VertexRings(
            Rings(other(rings.head, 0), other(rings.tail, nh)),
            self.is_boundary_vertex,
            self.boundary_prev,
            self.boundary_next,
        )

    def refined_vertex_rings(self, rings: Rings) -> VertexRings:
        """The :class:`VertexRings` of :meth:`refined`, from this level's :meth:`edge_rings`,
        without building the refined level's edges (what the finest level needs)."""
        n, n_e = self.n_vertices, self.n_edges
        new = np.empty((_TAIL, n_e), dtype=np.int32)
        new[0], new[1] = self.edges[:, 0], self.edges[:, 1]
        ef, es, fe = self.edge_faces, self.edge_sides, self.face_edges
        bnd = self.edge_is_boundary
        fe_flat = fe.ravel()
        for slot, row in ((0, 2), (1, 4)):
            at = 3 * ef[:, slot]
            s = es[:, slot]
            a, b = n + fe_flat[at + (s + 1) % 3], n + fe_flat[at + (s + 2) % 3]
            new[row] = a if slot == 0 else np.where(bnd, -1, a)
            new[row + 1] = b if slot == 0 else np.where(bnd, -1, b)
        head = np.where(rings.head >= 0, n + rings.head, -1)
        tail = np.concatenate([np.where(rings.tail >= 0, n + rings.tail, -1), new], axis=1)
        is_bv, prev, nxt = self._refined_border()
        return VertexRings(Rings(head, tail), is_bv, prev, nxt)


_TAIL = 6  # ring width of the vertices refinement adds (valence 6, or 4 on the border)


class Rings(NamedTuple):
    """Per-vertex lists (int32) padded with ``-1``, entry-major: ``head`` ``(K, h)`` for vertices
    ``0..h-1``, then ``tail`` ``(6, n - h)`` for the rest (see :meth:`Topology.edge_rings`)."""

    head: np.ndarray
    tail: np.ndarray

    @property
    def n_rows(self) -> int:
        return int(self.head.shape[1] + self.tail.shape[1])


@dataclass(frozen=True, eq=False)
class VertexRings:
    """The neighbours of every vertex of one level: what the vertex rules (Loop's vertex
    points, the limit masks) need, without the level's edges.

    Attributes:
        neighbours: :class:`Rings` of neighbour vertices (int32), padded with ``-1``, in no
            order.
        is_boundary_vertex, boundary_prev, boundary_next: as in :class:`Topology`.
    """

    neighbours: Rings
    is_boundary_vertex: np.ndarray
    boundary_prev: np.ndarray
    boundary_next: np.ndarray

    @property
    def n_vertices(self) -> int:
        return self.neighbours.n_rows

    @property
    def valence(self) -> np.ndarray:
        return np.concatenate([(b >= 0).sum(axis=0) for b in self.neighbours])


def refine_triangles(triangles: np.ndarray, face_edges: np.ndarray, n_vertices: int) -> np.ndarray:
    """Child faces of a 1-to-4 split, in the child-face order of the module docstring."""
    m = triangles.shape[0]
    points = n_vertices + face_edges  # ab, bc, ca
    children = np.empty((m, 4, 3), dtype=np.int64)
    children[:, 0, 0], children[:, 1, 1], children[:, 2, 2] = triangles.T
    children[:, 3] = points
    children[:, 0, 1], children[:, 1, 0] = points[:, 0], points[:, 0]  # ab
    children[:, 1, 2], children[:, 2, 1] = points[:, 1], points[:, 1]  # bc
    children[:, 2, 0], children[:, 0, 2] = points[:, 2], points[:, 2]  # ca
    return children.reshape(-1, 3)


def boundary_loops(topology: Topology | VertexRings) -> list[np.ndarray]:
    """The boundary loops as ordered vertex index arrays, following the face orientation
    (of a :class:`Topology`, or of the :class:`VertexRings` of a level without its edges).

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
    ring, boundary = ring_from_links(link)
    return np.asarray(ring, dtype=np.int64), boundary


def ring_from_links(link: dict[int, int]) -> tuple[list[int], bool]:
    """The one-ring walk: ``link`` maps ``b -> c`` for every face ``(v, b, c)`` around a
    vertex ``v``; returns the ring in face order and whether it is open (a border vertex,
    whose ring starts at its next border neighbour and ends at the previous one). The one
    implementation used by the ghosts (:func:`vertex_ring`) and the mesh edits."""
    targets = set(link.values())
    starts = [b for b in link if b not in targets]
    boundary = bool(starts)
    start = starts[0] if boundary else min(link)
    ring = [start]
    w = link.get(start)
    while w is not None and w != start:
        ring.append(w)
        w = link.get(w)
    return ring, boundary
