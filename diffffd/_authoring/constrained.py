"""Constrained edges: :func:`connect_vertices` (an edge between two vertices; the edges it
crosses are flipped away or split), :func:`delaunay_flips` (re-Delaunay a net keeping its
constrained edges) and :func:`mesh_from_outline` (the constrained Delaunay triangulation of
points inside a drawn outline, concave or with holes, by Shewchuk's Triangle).

A *constraint* is an undirected edge ``(a, b)`` of vertex indices that flips leave alone:
:func:`~diffffd._authoring.editing.add_points` and :func:`delaunay_flips` take them as
``constraints=``. An edge inserted by :func:`connect_vertices` that runs through other
vertices (or is split where it crosses a constraint or a change of layer) becomes a straight
path of edges; :func:`constraint_path` lists them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from jaxtyping import Int, Real

from diffffd._authoring._shared import (
    _DEGENERATE_REL_AREA,
    _area2,
    _as_xy,
    _edge_set,
    _Faces,
    _key,
    _rebuild,
    _require_mesh,
)
from diffffd._authoring.editing import _legalize, _split_edge_at
from diffffd._authoring.points import (
    Cleanup,
    TriangulationReport,
    _inside_polygons,
    _peel_thin_border,
    _polygon_list,
    _split_and_peel_folds,
)
from diffffd._errors import MeshError
from diffffd._mesh import ControlMesh, signed_areas
from diffffd._typing import AnyArray, ArrayInput

__all__ = ["connect_vertices", "constraint_path", "delaunay_flips", "mesh_from_outline"]

_ON_LINE = 1e-9  # a vertex this close to a segment (times the mesh's size) is on it


def _scale(pts) -> float:
    return float(np.ptp(np.asarray(pts), axis=0).max()) or 1.0


def _cross(o, a, b) -> float:
    return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))


def _in_circle(p, a: int, b: int, c: int, d: int) -> bool:
    """Whether ``d`` lies strictly inside the circle through ``a, b, c`` (any orientation)."""
    m = np.array([p[a] - p[d], p[b] - p[d], p[c] - p[d]], dtype=np.float64)
    m = np.column_stack([m, (m**2).sum(axis=1)])
    return bool(float(np.linalg.det(m)) * np.sign(_area2(p, a, b, c)) > 0)


def _pseudo_polygon(p, a: int, b: int, chain: list[int], out: list) -> None:
    """Delaunay triangles of the pseudo-polygon ``a, chain..., b`` seen from its base ``a-b``
    (Anglada's recursion: the chain vertex whose circle with the base holds no other)."""
    if not chain:
        return
    k = 0
    for j in range(1, len(chain)):
        if _in_circle(p, a, b, chain[k], chain[j]):
            k = j
    c = chain[k]
    _pseudo_polygon(p, a, c, chain[:k], out)
    _pseudo_polygon(p, c, b, chain[k + 1 :], out)
    out.append((a, b, c))


def _first_step(faces: _Faces, p, s: int, b: int, tol: float):
    """From vertex ``s`` towards ``b``: ``("vertex", w)`` when a neighbour ``w`` lies on the
    segment (the nearest), ``("face", f, u, w)`` for the face whose corner at ``s`` holds the
    direction (``u`` right of it, ``w`` left), or None (the direction leaves the mesh)."""
    d = p[b] - p[s]
    length = float(np.hypot(*d))
    best, best_d = None, np.inf
    for f in faces.at.get(s, ()):
        t = faces.tri[f]
        j = t.index(s)
        for w in (t[(j + 1) % 3], t[(j + 2) % 3]):
            e = p[w] - p[s]
            along = float(e @ d) / length
            if abs(_cross((0, 0), d, e)) / length <= tol and 0 < along <= length + tol:
                if along < best_d:
                    best, best_d = w, along
    if best is not None:
        return ("vertex", best)
    for f in sorted(faces.at.get(s, ())):
        t = faces.tri[f]
        j = t.index(s)
        u, w = t[(j + 1) % 3], t[(j + 2) % 3]
        if _cross((0, 0), p[u] - p[s], d) > 0 and _cross((0, 0), d, p[w] - p[s]) > 0:
            return ("face", f, u, w)
    return None


def _walk(faces: _Faces, p, s: int, b: int, fixed: set, tol: float, what: str):
    """The faces the segment ``s -> b`` crosses up to the first vertex on it: ``(cavity, right,
    left, stop)``; or ``("split", u, w, x)`` when it crosses an edge that must not flip (a
    constraint, a change of layer) at ``x``. Raises MeshError when it leaves the mesh."""
    first = _first_step(faces, p, s, b, tol)
    if first is None:
        raise MeshError(
            f"{what}: the straight edge leaves the mesh at vertex {s} (it points outside the "
            "border or into a slit); connect vertices that see each other inside the mesh."
        )
    if first[0] == "vertex":
        return [], [], [], first[1]
    _, f, u, w = first
    d = p[b] - p[s]
    length = float(np.hypot(*d))
    cavity, right, left = [f], [u], [w]
    while True:
        g = faces.side.get((w, u))
        if g is None:
            raise MeshError(
                f"{what}: the straight edge leaves the mesh across its border edge ({u}, {w}); "
                "connect vertices that see each other inside the mesh (or cut it in two)."
            )
        if _key(u, w) in fixed or faces.layer[g] != faces.layer[cavity[-1]]:
            pu, pw = p[u], p[w]
            r = _cross((0, 0), d, pu - p[s]) / _cross((0, 0), pw - pu, d)
            return ("split", u, w, pu + r * (pw - pu))
        tg = faces.tri[g]
        z = tg[(tg.index(u) + 1) % 3]
        cavity.append(g)
        side = _cross((0, 0), d, p[z] - p[s]) / length
        if abs(side) <= tol:
            return cavity, right, left, z
        if side < 0:
            right.append(z)
            u = z
        else:
            left.append(z)
            w = z


def _insert_segment(faces: _Faces, pts: list, a: int, b: int, fixed: set, eps: float) -> None:
    """Make the straight segment ``a-b`` a path of edges of ``faces`` (appending split points
    to ``pts``) and add its edges to ``fixed``."""
    what = f"connecting vertices {a} and {b}"
    tol = _ON_LINE * _scale(pts)
    s = a
    for _ in range(100000):
        if s == b:
            return
        p = np.asarray(pts)
        if np.hypot(*(p[b] - p[s])) <= tol:
            raise MeshError(
                f"{what}: vertex {s} lies on vertex {b} (the two sides of a slit); connect "
                "vertices on one side of a slit."
            )
        walked = _walk(faces, p, s, b, fixed, tol, what)
        if walked[0] == "split":
            _, u, w, x = walked
            v = _split_edge_at(faces, pts, u, w, x)
            if _key(u, w) in fixed:
                fixed.discard(_key(u, w))
                fixed.update({_key(u, v), _key(v, w)})
            continue
        cavity, right, left, stop = walked
        if cavity:
            layer = faces.layer[cavity[0]]
            for f in cavity:
                faces.remove(f)
            new: list[tuple[int, int, int]] = []
            _pseudo_polygon(p, s, stop, right, new)
            _pseudo_polygon(p, s, stop, left, new)
            for t in new:
                area = _area2(p, *t)
                if abs(area) <= eps:
                    raise MeshError(f"{what}: triangle {t} would be flat; move a vertex first.")
                faces.add(t if area > 0 else (t[0], t[2], t[1]), layer)
        fixed.add(_key(s, stop))
        s = stop
    raise MeshError(f"{what}: the edge could not be traced through the mesh.")  # pragma: no cover


def connect_vertices(
    mesh: ControlMesh,
    a: int,
    b: int,
    *,
    constraints: Sequence[tuple[int, int]] | Int[AnyArray, "k 2"] = (),
    return_constraints: bool = False,
):
    """``mesh`` with a straight edge from vertex ``a`` to vertex ``b`` (constrained-edge
    insertion).

    The triangles the segment crosses are removed and the two sides re-triangulated (Delaunay
    within each side, which amounts to flipping the crossed edges away). An edge that must not
    flip -- one of ``constraints`` or one between faces on different layers -- is split where
    the segment crosses it (a new vertex, appended, untagged; a split constraint stays as its
    two halves). Where the segment runs through other vertices, it becomes the path of edges
    between them (:func:`constraint_path`). Vertices keep their indices; faces may be
    renumbered; new faces take the layer of the faces they replace.

    Args:
        mesh: the control mesh.
        a, b: the two vertices.
        constraints: ``(k, 2)`` edges that must stay (vertex pairs).
        return_constraints: also return the constraints of the result: ``constraints`` (split
            ones as their halves) plus the new edges, as a sorted ``(k', 2)`` array.

    Returns:
        The new :class:`ControlMesh`, or ``(mesh, constraints)``.

    Raises:
        MeshError: bad indices, ``a == b``, a segment that leaves the mesh (across its border,
            into a slit) or would make a flat triangle -- named.

    Examples:
        >>> import diffffd
        >>> square = diffffd.ControlMesh([[0, 0], [10, 0], [10, 10], [0, 10]], [[0, 1, 2], [0, 2, 3]])
        >>> diffffd.connect_vertices(square, 1, 3).triangles.tolist()  # the other diagonal
        [[1, 2, 3], [1, 3, 0]]
    """
    mesh = _require_mesh(mesh)
    n = mesh.n_points
    _edge_set([(a, b)], n, name="(a, b)")
    fixed = _edge_set(constraints, n)
    pts = [np.array(q, dtype=np.float64) for q in mesh.points]
    faces = _Faces(mesh.triangles, mesh.layers)
    eps = _DEGENERATE_REL_AREA * _scale(mesh.points) ** 2
    _insert_segment(faces, pts, int(a), int(b), fixed, eps)
    tri, layers = faces.arrays()
    source = np.concatenate([np.arange(n), np.full(len(pts) - n, -1)])
    out = _rebuild(
        mesh, np.asarray(pts), tri, layers, source, context=f"connect_vertices({a}, {b})"
    )
    if not return_constraints:
        return out
    return out, np.array(sorted(fixed), dtype=np.int64).reshape(-1, 2)


def constraint_path(mesh: ControlMesh, a: int, b: int) -> np.ndarray | None:
    """The edges of ``mesh`` along the straight segment from vertex ``a`` to vertex ``b``:
    ``(k, 2)`` consecutive vertex pairs through the vertices on the segment, or ``None`` when
    one of them is not an edge (the segment is not a path of the mesh's edges).

    Examples:
        >>> import diffffd
        >>> square = diffffd.ControlMesh([[0, 0], [10, 0], [10, 10], [0, 10]], [[0, 1, 2], [0, 2, 3]])
        >>> diffffd.constraint_path(square, 0, 2).tolist(), diffffd.constraint_path(square, 1, 3)
        ([[0, 2]], None)
    """
    mesh = _require_mesh(mesh)
    p = mesh.points
    d = p[b] - p[a]
    length = float(np.hypot(*d))
    if length == 0:
        return None
    rel = p - p[a]
    along = rel @ d / length
    off = np.abs(rel[:, 0] * d[1] - rel[:, 1] * d[0]) / length
    tol = _ON_LINE * _scale(p)
    on = np.flatnonzero((off <= tol) & (along > tol) & (along < length - tol))
    chain = [a, *on[np.argsort(along[on])].tolist(), b]
    tri = mesh.triangles
    edges = {
        _key(int(u), int(w)) for t in tri for u, w in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))
    }
    pairs = [_key(u, w) for u, w in zip(chain[:-1], chain[1:], strict=True)]
    if any(e not in edges for e in pairs):
        return None
    return np.array([(u, w) for u, w in zip(chain[:-1], chain[1:], strict=True)], dtype=np.int64)


def delaunay_flips(
    mesh: ControlMesh, *, constraints: Sequence[tuple[int, int]] | Int[AnyArray, "k 2"] = ()
) -> ControlMesh:
    """``mesh`` with every interior edge flipped (Lawson) until it is locally Delaunay, except
    ``constraints``: the constrained Delaunay net of the same vertices, border, holes, slits
    and layers (flips never cross a border, a slit or a change of layer). Vertices, tags and
    layers are kept; faces may be renumbered.

    Raises:
        MeshError: bad ``constraints``.

    Examples:
        >>> import diffffd
        >>> square = diffffd.ControlMesh([[0, 0], [10, 0], [10, 10], [0, 9]], [[0, 1, 2], [0, 2, 3]])
        >>> diffffd.delaunay_flips(square).triangles.tolist()  # (1, 3) is the Delaunay diagonal
        [[2, 3, 1], [0, 1, 3]]
        >>> diffffd.delaunay_flips(square, constraints=[(0, 2)]).triangles.tolist()  # kept
        [[0, 1, 2], [0, 2, 3]]
    """
    mesh = _require_mesh(mesh)
    fixed = _edge_set(constraints, mesh.n_points)
    faces = _Faces(mesh.triangles, mesh.layers)
    eps = _DEGENERATE_REL_AREA * _scale(mesh.points) ** 2
    before = None
    for _ in range(1000):  # passes over every edge until none flips (Lawson)
        tri, _ = faces.arrays()
        if before is not None and np.array_equal(tri, before):
            break
        before = tri
        _legalize(faces, mesh.points, [e for e in faces.side if e[0] < e[1]], eps, fixed=fixed)
    tri, layers = faces.arrays()
    return _rebuild(
        mesh, mesh.points, tri, layers, np.arange(mesh.n_points), context="delaunay_flips"
    )


def mesh_from_outline(
    points: Real[AnyArray, "p 2"] | ArrayInput,
    outline,
    *,
    edges: Sequence[tuple[int, int]] | Int[AnyArray, "k 2"] = (),
    cleanup=None,
    return_report: bool = False,
):
    """A control mesh inside ``outline``: the constrained Delaunay triangulation (Shewchuk's
    Triangle) of ``points`` and the outline's corners, keeping every side of the outline and
    every one of ``edges`` as an edge, restricted to the inside (not the convex hull).

    The region is the even-odd union of the outline's loops, so a loop inside another is a
    hole; loops may be concave. Points outside the region (and duplicates) end up in no
    triangle and are dropped (listed in the report). Then the clean-up of
    :func:`~diffffd.mesh_from_points` (its steps 4-7: border slivers and caps, bowties, rest
    folds; ``cleanup``, a :class:`~diffffd.Cleanup`) runs; pass
    ``Cleanup(min_angle=0, max_cap_angle=180, check_folds=False)`` to keep every triangle.

    Args:
        points: ``(p, 2)`` inner points ``(x, y)`` in pixels (may be empty).
        outline: one ``(q, 2)`` loop or a sequence of loops (outer borders and holes).
        edges: ``(k, 2)`` pairs of indices into ``points`` that must be edges.
        cleanup: a :class:`~diffffd.Cleanup` or None (``Cleanup()``).
        return_report: also return the :class:`~diffffd.TriangulationReport` (its
            ``source_index`` counts ``points`` first, then the outline corners loop by loop).

    Returns:
        The :class:`ControlMesh` (vertex ``i`` is input point ``report.source_index[i]``), or
        ``(mesh, report)``.

    Raises:
        MeshError: bad input, outline sides or edges that cross each other (named by the
            crossing point), or no triangle inside the outline.

    Examples:
        >>> import diffffd
        >>> ell = [[0, 0], [20, 0], [20, 10], [10, 10], [10, 20], [0, 20]]  # an L: concave
        >>> mesh = diffffd.mesh_from_outline([[5, 5]], ell)
        >>> from diffffd._mesh import signed_areas
        >>> mesh.n_points, mesh.n_triangles, float(signed_areas(mesh.points, mesh.triangles).sum())
        (7, 6, 300.0)
    """
    cleanup = Cleanup() if cleanup is None else cleanup
    if not isinstance(cleanup, Cleanup):
        raise MeshError(
            f"`cleanup` must be a diffffd.Cleanup or None; got {type(cleanup).__name__}."
        )
    inner = np.zeros((0, 2)) if len(points) == 0 else _as_xy(points, "points")
    loops = _polygon_list(outline)
    pts = np.concatenate([inner, *loops])
    _edge_set(edges, inner.shape[0], name="edges")  # (checked; kept in the given order)
    segs = [(int(a), int(b)) for a, b in np.asarray(edges, dtype=np.float64).reshape(-1, 2)]
    segs = [e for j, e in enumerate(segs) if _key(*e) not in {_key(*f) for f in segs[:j]}]
    start = inner.shape[0]
    for loop in loops:
        q = loop.shape[0]
        segs += [(start + j, start + (j + 1) % q) for j in range(q)]
        start += q
    usable = np.ones(pts.shape[0], dtype=bool)
    usable[: inner.shape[0]] = _clear_of_outline(inner, loops, 1e-7 * _scale(pts))
    for j, (a, b) in enumerate(segs[: len(segs) - sum(len(lp) for lp in loops)]):
        if not (usable[a] and usable[b]):
            raise MeshError(
                f"`edges` entry {j} = ({a}, {b}) ends at point {a if not usable[a] else b}, "
                "which lies on the outline or on another point; move it or leave it out."
            )
    tri = _triangle_cdt(pts, segs, usable)
    area = signed_areas(pts, tri)
    flat = np.abs(area) <= _DEGENERATE_REL_AREA * _scale(pts) ** 2
    tri, area = tri[~flat], area[~flat]
    tri[area < 0] = tri[area < 0][:, [0, 2, 1]]
    inside = _inside_polygons(pts[tri].mean(axis=1), loops)
    tri = tri[inside]
    tri, n_slivers, n_caps = _peel_thin_border(pts, tri, cleanup)
    if tri.shape[0] == 0:
        raise MeshError(
            "no triangle is left inside the outline; draw it around the points (in (x, y) "
            "pixels) with at least 3 corners."
        )
    tri, source, multi, folded = _split_and_peel_folds(pts, tri, cleanup)
    mesh = ControlMesh(pts[source], tri)
    if not return_report:
        return mesh
    kept = np.zeros(pts.shape[0], dtype=bool)
    kept[source] = True
    return mesh, TriangulationReport(
        source_index=source,
        dropped_points=tuple(int(i) for i in np.flatnonzero(~kept)),
        n_degenerate=int(flat.sum()),
        n_outside=int((~inside).sum()),
        n_slivers=n_slivers,
        n_caps=n_caps,
        split_vertices=tuple(int(v) for v in multi),
        folded=tuple(folded),
    )


def _clear_of_outline(inner: np.ndarray, loops, tol: float) -> np.ndarray:
    """``(p,)`` True for the inner points that lie on no outline side or corner and on no
    earlier inner point (closer than ``tol``); the others are left out of the triangulation
    (Triangle is not safe with such input) and reported as dropped."""
    from scipy.spatial import cKDTree

    keep = np.ones(inner.shape[0], dtype=bool)
    if inner.shape[0] == 0:
        return keep
    for i, j in sorted(cKDTree(inner).query_pairs(tol)):
        keep[max(i, j)] = False
    for loop in loops:
        for p, q in zip(loop, np.roll(loop, -1, axis=0), strict=True):
            d = q - p
            t = np.clip((inner - p) @ d / max(float(d @ d), 1e-300), 0.0, 1.0)
            keep &= np.hypot(*(inner - (p + t[:, None] * d)).T) > tol
    return keep


def _triangle_cdt(pts: np.ndarray, segs: list, usable: np.ndarray) -> np.ndarray:
    """Triangles (indices into ``pts``) of the constrained Delaunay triangulation of the
    ``usable`` points with the segments ``segs`` (Shewchuk's Triangle, switch ``p``)."""
    import triangle as shewchuk

    index = np.flatnonzero(usable)
    new_of = np.full(len(pts), -1, dtype=np.int64)
    new_of[index] = np.arange(index.size)
    seg = new_of[np.array(segs, dtype=np.int64).reshape(-1, 2)]
    verts = pts[index]
    _, first, counts = np.unique(verts, axis=0, return_index=True, return_counts=True)
    if (counts > 1).any():
        x = tuple(float(c) for c in np.round(verts[first[np.argmax(counts > 1)]], 3))
        raise MeshError(
            f"two outline corners lie at {x}; loops must not touch each other or themselves."
        )
    res = shewchuk.triangulate({"vertices": verts, "segments": seg.astype(np.int32)}, "pQ")
    if res["vertices"].shape[0] > verts.shape[0]:
        x = tuple(float(c) for c in np.round(res["vertices"][verts.shape[0]], 3))
        raise MeshError(
            f"the outline's sides or the `edges` cross each other at {x}; draw loops that do "
            "not cross themselves or each other, and edges that cross no side."
        )
    return index[np.asarray(res["triangles"], dtype=np.int64).reshape(-1, 3)]
