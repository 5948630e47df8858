"""Editing control meshes. Each function returns a **new** validated mesh and leaves its input
unchanged (index bookkeeping: see :mod:`diffffd._authoring`): :func:`remove_triangles`,
:func:`cut` (straight slits), :func:`add_points`, :func:`remove_points`, :func:`move_points`,
:func:`flip_edge`, :func:`set_layers`."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from jaxtyping import Int, Real

from diffffd._authoring._shared import (
    _BORDER_REACH,
    _DEGENERATE_REL_AREA,
    _SHORT_TIP,
    _area2,
    _as_indices,
    _as_xy,
    _boundary_side_mask,
    _edge_set,
    _Faces,
    _fan_labels,
    _first_bowtie,
    _min_angles,
    _polygon_area,
    _rebuild,
    _require_mesh,
    _side_keys,
    _split_by_labels,
)
from diffffd._errors import MeshError
from diffffd._mesh import ControlMesh, signed_areas
from diffffd._surface import untagged_rest_folds
from diffffd._typing import AnyArray, ArrayInput

__all__ = [
    "add_points",
    "cut",
    "flip_edge",
    "move_points",
    "remove_points",
    "remove_triangles",
    "set_layers",
]


# =============================================================================================
# Editing
# =============================================================================================


def remove_triangles(mesh: ControlMesh, faces: Sequence[int]) -> ControlMesh:
    """``mesh`` without the triangles ``faces``; vertices left in no triangle are removed.

    Surviving vertices and faces keep their relative order; tags and layers are carried.

    Raises:
        MeshError: a face index out of range or repeated, removing every face, or a removal
            that leaves a bowtie vertex (named, in ``mesh``'s numbering).

    Examples:
        >>> import diffffd
        >>> points = [[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]]
        >>> mesh = diffffd.ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> diffffd.remove_triangles(mesh, [0])
        ControlMesh(n_points=5, n_triangles=3, interpolating=[])
    """
    mesh = _require_mesh(mesh)
    idx = _as_indices(faces, mesh.n_triangles, "faces", what="triangle")
    keep = np.ones(mesh.n_triangles, dtype=bool)
    keep[idx] = False
    if not keep.any():
        raise MeshError("removing every triangle would leave an empty mesh.")
    tri = mesh.triangles[keep]
    v = _first_bowtie(tri, mesh.n_points)
    if v is not None:
        at_v = [int(f) for f in idx.tolist() if v in mesh.triangles[f]]
        raise MeshError(
            f"removing triangles {idx.tolist()} leaves vertex {v} joining separate fans of "
            f"triangles (a bowtie): removing triangle {at_v[0]} (of those at vertex {v}: "
            f"{at_v}) splits its fan; remove more triangles around it, keep that one, or cut "
            "there first."
        )
    return _rebuild(
        mesh,
        mesh.points,
        tri,
        mesh.layers[keep],
        np.arange(mesh.n_points),
        context="remove_triangles",
    )


def _cross2(o, a, b) -> float:
    return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))


def _split_edge_at(faces: _Faces, pts: list, u: int, w: int, x) -> int:
    """Insert the point ``x`` on edge ``(u, w)``: each face of the edge splits in two."""
    v = len(pts)
    pts.append(np.asarray(x, dtype=np.float64))
    for a, b in ((u, w), (w, u)):
        f = faces.side.get((a, b))
        if f is None:
            continue
        t = faces.tri[f]
        c = t[(t.index(a) + 2) % 3]
        layer = faces.layer[f]
        faces.replace(f, (a, v, c))
        faces.add((v, b, c), layer)
    return v


def _insert_station(faces: _Faces, pts: list, q, snap: float) -> int:
    """The vertex at ``q``: an existing one within ``snap``, else a new one splitting the
    face (or edge) that holds ``q``. Raises MeshError if ``q`` is in no face."""
    P = np.asarray(pts)
    d = np.linalg.norm(P - q, axis=1)
    alive = [i for i in range(len(pts)) if faces.at.get(i)]
    near = min(alive, key=lambda i: d[i])
    if d[near] <= snap:
        return int(near)
    alive = np.array([f for f, t in enumerate(faces.tri) if t is not None])
    T = np.array([faces.tri[f] for f in alive])
    a, b, c = P[T[:, 0]], P[T[:, 1]], P[T[:, 2]]

    def cr(u, w, z):
        return (w[:, 0] - u[:, 0]) * (z[1] - u[:, 1]) - (w[:, 1] - u[:, 1]) * (z[0] - u[:, 0])

    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    lam = np.stack([cr(b, c, q), cr(c, a, q), cr(a, b, q)], axis=1) / area[:, None]
    hold = np.flatnonzero(lam.min(axis=1) >= -1e-9)
    if hold.size:
        k = int(hold[np.argmax(lam[hold].min(axis=1))])
        f, t = int(alive[k]), faces.tri[int(alive[k])]
        on = np.flatnonzero(lam[k] < 1e-9)
        if on.size:  # on the edge opposite corner on[0]
            i = int(on[0])
            return _split_edge_at(faces, pts, t[(i + 1) % 3], t[(i + 2) % 3], q)
        v = len(pts)
        pts.append(np.asarray(q, dtype=np.float64))
        layer = faces.layer[f]
        faces.replace(f, (t[0], t[1], v))
        faces.add((t[1], t[2], v), layer)
        faces.add((t[2], t[0], v), layer)
        return v
    raise MeshError(f"the cut point {tuple(np.round(q, 3))} lies outside the mesh.")


def _walk_segment(faces: _Faces, pts: list, a: int, b: int, tol: float) -> list[int]:
    """Vertices from ``a`` to ``b`` along the straight segment between them, splitting every
    edge the segment crosses at the crossing (so the path is straight)."""
    out = [a]
    B = np.asarray(pts[b])
    guard = 0
    while a != b:
        guard += 1
        if guard > 100000:
            raise MeshError("the cut could not be traced through the mesh.")
        A = np.asarray(pts[a])
        d = B - A
        length = float(np.hypot(*d))
        nxt = None
        for f in faces.at.get(a, ()):
            t = faces.tri[f]
            j = t.index(a)
            for w in (t[(j + 1) % 3], t[(j + 2) % 3]):
                e = np.asarray(pts[w]) - A
                if abs(_cross2((0, 0), d, e)) <= tol * length and float(e @ d) > 0:
                    nxt = w if nxt is None or np.hypot(*e) < np.hypot(*(pts[nxt] - A)) else nxt
        if nxt is not None:
            a = int(nxt)
            out.append(a)
            continue
        for f in sorted(faces.at.get(a, ())):
            t = faces.tri[f]
            j = t.index(a)
            u, w = t[(j + 1) % 3], t[(j + 2) % 3]
            U, W = np.asarray(pts[u]) - A, np.asarray(pts[w]) - A
            if _cross2((0, 0), U, d) > 0 and _cross2((0, 0), d, W) > 0:
                # A + s d = U + r (W - U)  (relative to A)
                r = _cross2((0, 0), d, U) / _cross2((0, 0), W - U, d)
                if faces.side.get((w, u)) is None:
                    raise MeshError(
                        f"the cut leaves the mesh across its border edge ({u}, {w}) between two "
                        "of its points; a straight cut must stay inside the mesh (add a "
                        "polyline corner inside, or cut in two pieces)."
                    )
                if r <= 1e-4 or r >= 1 - 1e-4:  # through a vertex, as far as rounding goes
                    a = int(u if r <= 1e-4 else w)
                else:
                    a = _split_edge_at(faces, pts, u, w, np.asarray(pts[u]) + r * (W - U))
                out.append(a)
                break
        else:
            raise MeshError("the cut could not be traced through the mesh.")
    return out


def _clip_to_mesh(mesh: ControlMesh, pl: np.ndarray) -> list[np.ndarray]:
    """The piece of ``pl`` inside the mesh as a list of points: polyline corners inside and
    the points where it crosses the border. Raises MeshError if it leaves and comes back."""
    tri = mesh.triangles
    X = mesh.points
    bnd = _boundary_side_mask(tri, mesh.n_points)
    tail, head, _ = _side_keys(tri, mesh.n_points)
    ba, bb = X[tail[bnd]], X[head[bnd]]
    pieces: list[list[np.ndarray]] = []
    cur: list[np.ndarray] = []

    def inside(q) -> bool:
        return bool(_locate_face(mesh, q) >= 0)

    was_in = inside(pl[0])
    if was_in:
        cur.append(pl[0])
    for p, q in zip(pl[:-1], pl[1:], strict=True):
        d = q - p
        den = d[0] * (bb[:, 1] - ba[:, 1]) - d[1] * (bb[:, 0] - ba[:, 0])
        ok = np.abs(den) > 1e-300
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (
                (ba[:, 0] - p[0]) * (bb[:, 1] - ba[:, 1])
                - (ba[:, 1] - p[1]) * (bb[:, 0] - ba[:, 0])
            ) / den
            r = ((ba[:, 0] - p[0]) * d[1] - (ba[:, 1] - p[1]) * d[0]) / den
        hit = ok & (t > 1e-12) & (t < 1 - 1e-12) & (r >= 0) & (r <= 1)
        ts = np.sort(t[hit])
        ts = ts[np.concatenate([[True], np.diff(ts) > 1e-12])] if ts.size else ts
        for tt in ts.tolist():
            x = p + tt * d
            mid_after = p + min(tt + 1e-7, 1.0) * d
            now_in = inside(mid_after)
            if now_in and not was_in:
                cur = [x]
            elif was_in and not now_in:
                cur.append(x)
                pieces.append(cur)
                cur = []
            was_in = now_in
        if was_in:
            cur.append(q)
    if cur:
        pieces.append(cur)
    if not pieces:
        raise MeshError("the cut polyline does not pass through the mesh.")
    if len(pieces) > 1:
        raise MeshError(
            "the cut polyline leaves the mesh and comes back; cut each piece separately."
        )
    out = pieces[0]
    # An end inside the mesh but just short of the border (a polyline drawn to the object's
    # outline) is extended along its segment to the border, so the slit opens there.
    edge_len = np.linalg.norm(X[tail] - X[head], axis=1)
    reach = _BORDER_REACH * float(np.median(edge_len))
    for end, other in ((0, 1), (-1, -2)):
        if len(out) < 2 or not np.array_equal(out[end], pl[end]):
            continue
        p, d = out[end], out[end] - out[other]
        norm = float(np.hypot(*d))
        if norm == 0:
            continue
        t = _ray_hit(p, d / norm, ba, bb)
        if t <= reach:
            out[end] = p + t * d / norm
    return out


def _ray_hit(p, d, a, b) -> float:
    """Distance from ``p`` along unit ``d`` to the nearest segment ``a[i]-b[i]`` (inf if none)."""
    e = b - a
    den = d[0] * e[:, 1] - d[1] * e[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((a[:, 0] - p[0]) * e[:, 1] - (a[:, 1] - p[1]) * e[:, 0]) / den
        r = ((a[:, 0] - p[0]) * d[1] - (a[:, 1] - p[1]) * d[0]) / den
    ok = (np.abs(den) > 1e-300) & (t > 0) & (r >= 0) & (r <= 1)
    return float(t[ok].min()) if ok.any() else math.inf


def _snap_inner_ends(mesh: ControlMesh, pl: np.ndarray) -> np.ndarray:
    """``pl`` with each end that lies inside the mesh (not on its border) moved onto the
    nearest vertex within ``_TIP_SNAP`` median edge lengths: a slit tip at a vertex, with its
    whole fan around it, folds the rest surface less often than one inside a triangle."""
    P = mesh.points
    med = _median_edge(mesh)
    out = pl.copy()
    for end in (0, -1):
        q = pl[end]
        if _locate_face(mesh, q) < 0 or _on_border(mesh, q):
            continue
        d = np.linalg.norm(P - q, axis=1)
        v = int(np.argmin(d))
        if d[v] <= _TIP_SNAP * med and not _on_border(mesh, P[v]):
            out[end] = P[v]
    if np.array_equal(out[0], out[-1]) and not np.array_equal(pl[0], pl[-1]):
        return pl  # both ends on one vertex: keep the user's points (and their message)
    return out


def _median_edge(mesh: ControlMesh) -> float:
    """The median length of the mesh's triangle sides (each inner edge counted twice)."""
    P, tri = mesh.points, mesh.triangles
    return float(np.median(np.linalg.norm(P[tri] - P[np.roll(tri, 1, axis=1)], axis=2)))


def _on_border(mesh: ControlMesh, q) -> bool:
    tail, head, _ = _side_keys(mesh.triangles, mesh.n_points)
    bnd = _boundary_side_mask(mesh.triangles, mesh.n_points)
    a, b = mesh.points[tail[bnd]], mesh.points[head[bnd]]
    d = b - a
    t = np.clip(((q - a) * d).sum(1) / np.maximum((d * d).sum(1), 1e-300), 0, 1)
    dist = np.linalg.norm(a + t[:, None] * d - q, axis=1)
    return bool(dist.min() <= 1e-9 * (float(np.ptp(mesh.points, axis=0).max()) or 1.0))


def _locate_face(mesh: ControlMesh, q) -> int:
    P = mesh.points
    a, b, c = P[mesh.triangles[:, 0]], P[mesh.triangles[:, 1]], P[mesh.triangles[:, 2]]

    def cr(u, w):
        return (w[:, 0] - u[:, 0]) * (q[1] - u[:, 1]) - (w[:, 1] - u[:, 1]) * (q[0] - u[:, 0])

    scale = float(np.ptp(P, axis=0).max()) or 1.0
    eps = -1e-12 * scale * scale
    hit = np.flatnonzero((cr(a, b) >= eps) & (cr(b, c) >= eps) & (cr(c, a) >= eps))
    return int(hit[0]) if hit.size else -1


_TIP_SNAP = 0.5  # an end inside the mesh snaps to a vertex this close (median edge lengths)


def _insert_polyline(
    mesh: ControlMesh, pl: np.ndarray, short_tip: float = _SHORT_TIP
) -> tuple[ControlMesh, np.ndarray]:
    """``mesh`` with the polyline (clipped to the mesh) inserted as a path of edges whose
    vertices lie on it: its corners and border crossings become vertices, and every edge a
    segment crosses is split at the crossing. Returns the new mesh (new vertices appended in
    path order, untagged) and the path of vertex indices."""
    P = mesh.points
    pl = _snap_inner_ends(mesh, pl)
    stations = _clip_to_mesh(mesh, pl)
    scale = float(np.ptp(P, axis=0).max()) or 1.0
    faces = _Faces(mesh.triangles, mesh.layers)
    pts = [p for p in P]
    snap = 1e-6 * scale
    tol = 1e-9 * scale
    path: list[int] = []
    prev = None
    for q in stations:
        v = _insert_station(faces, pts, np.asarray(q, dtype=np.float64), snap)
        if prev is None:
            path.append(v)
        elif v != prev:
            path.extend(_walk_segment(faces, pts, prev, v, tol)[1:])
        prev = v
    # A tip inserted inside the mesh just past the last edge the cut crossed would leave a
    # tiny end edge (a sliver tip that bulges under subdivision): end at the crossing instead.
    edge_len = _median_edge(mesh)
    n0 = mesh.n_points
    for end, inner in ((-1, -2), (0, 1)):
        if len(path) < 3:
            break
        tip, before = path[end], path[inner]
        ring, is_open = faces.link(tip)
        if tip < n0 or is_open or before not in ring:
            continue  # only a fresh interior tip
        if np.linalg.norm(pts[tip] - pts[before]) >= short_tip * edge_len:
            continue
        fan = sorted(faces.at[tip])
        layer = faces.layer[fan[0]]
        for f in fan:
            faces.remove(f)
        fill = _ear_fill(np.asarray(pts), ring, faces, 1e-12 * scale * scale, closing_new=False)
        if fill is None:
            raise MeshError("the cut's tip cannot be placed; move its end point a little.")
        for t_ in fill:
            faces.add(t_, layer)
        pts[tip] = pts[before]  # unused now; dropped by _rebuild
        del path[end]
    if len(path) < 2:
        raise MeshError(
            f"the cut is shorter than the snapping distance: every point lands on vertex "
            f"{path[0]}; make the polyline longer."
        )
    arr = np.asarray(path, dtype=np.int64)
    body = arr[:-1] if arr[0] == arr[-1] and arr.size > 3 else arr
    vals, counts = np.unique(body, return_counts=True)
    if (counts > 1).any():
        v = int(vals[np.flatnonzero(counts > 1)[0]])
        raise MeshError(
            f"the cut path passes vertex {v} twice (the polyline doubles back or crosses "
            "itself); split it into separate cuts."
        )
    tri, layers = faces.arrays()
    source = np.concatenate([np.arange(n0), np.full(len(pts) - n0, -1)])
    used = np.zeros(len(pts), dtype=bool)
    used[tri.ravel()] = True
    new = _rebuild(mesh, np.asarray(pts), tri, layers, source, context="cut")
    remap = np.cumsum(used) - 1  # _rebuild drops unused (collapsed) vertices, keeping order
    return new, remap[arr]


def cut(mesh: ControlMesh, polyline: Real[AnyArray, "p 2"] | ArrayInput) -> ControlMesh:
    """``mesh`` with a straight slit cut along ``polyline`` (an explicit discontinuity).

    Slits are described in docs/method.md §Control mesh.

    The part of the polyline inside the mesh is inserted first: its corners and the points
    where it crosses the border become vertices (an existing vertex within ``1e-6`` of the
    mesh size is used instead; an end inside the mesh ends at a vertex within half a median
    edge length, where a slit tip folds the rest surface less often), and every edge a
    segment crosses is split at the crossing,
    so the slit follows the polyline exactly (a straight cut gives a straight slit). Those
    path edges are then opened: each path vertex is split into one vertex per fan of
    triangles that remains connected around it once the path edges are cut. Interior path
    vertices get one copy; a path end inside the mesh is not duplicated (the slit's tip); a
    path end on the border is duplicated (the slit opens to the border, e.g. a mouth). The two
    sides then share no vertex along the slit and move independently.

    Numbering: ``mesh``'s vertices keep their indices (and positions) and stay in the faces to
    the **left** of the path (on screen, y down, walking from the first polyline point to the
    last); the inserted path vertices are appended next (in path order, untagged), then the
    copies used by the faces to the **right**, in path order. Copies inherit tags (appended to
    ``interpolating``); split faces keep their layer.

    A slit tip inside the mesh retracts under Loop's border rule; where the triangles around
    it are thin the rest surface can fold there. Such a cut is repaired by the real test (does
    the rest surface fold?): the tip is merged into the cut's last crossing or moved to a
    nearby interior vertex (at most 1.5 median edge lengths from the drawn end), nearest
    first. Where none of those avoids the fold, the result keeps the drawn end and
    ``Surface(result).rest_folds`` lists the fold (rendering refuses it): end such a cut a
    little further on, or on the border.

    Raises:
        MeshError: a bad polyline, one that misses the mesh, leaves it and comes back, passes
            a vertex twice, or opens nothing (a path of one edge with both ends inside);
            ``mesh`` is left unchanged.

    Examples:
        A 3 x 3 grid of points, 10 px apart; a cut from the left border to the centre opens
        a slit (its border end is duplicated, its tip is not), a cut across splits the mesh:

        >>> import diffffd
        >>> grid = [[x, y] for y in (0, 10, 20) for x in (0, 10, 20)]
        >>> cells = [(3 * r + c) for r in range(2) for c in range(2)]
        >>> faces = [t for a in cells for t in ([a, a + 1, a + 4], [a, a + 4, a + 3])]
        >>> mesh = diffffd.ControlMesh(grid, faces)
        >>> slit = diffffd.cut(mesh, [(0, 10), (10, 10)])
        >>> slit.n_points, slit.points[9].tolist()  # the copy of (0, 10)
        (10, [0.0, 10.0])
        >>> diffffd.cut(mesh, [(0, 10), (20, 10)]).n_points  # (0, 10), (10, 10), (20, 10) copied
        12
    """
    mesh = _require_mesh(mesh)
    pl = _as_xy(polyline, "polyline", min_rows=2)
    out = _cut_once(mesh, pl, _SHORT_TIP)
    after = len(untagged_rest_folds(out, _TIP_LEVELS))
    before = len(untagged_rest_folds(mesh, _TIP_LEVELS)) if after else 0
    if after <= before:
        return out
    # The slit's tip folds the rest surface: repair by the real test, as the builders do.
    # End the cut instead at a nearby interior vertex (its whole fan around the tip) or
    # merge the tip into its last crossing, and keep the nearest end that does not fold.
    for alt, tip in _tip_alternatives(mesh, pl):
        try:
            cand = _cut_once(mesh, alt, tip)
        except MeshError:
            continue
        if len(untagged_rest_folds(cand, _TIP_LEVELS)) <= before:
            return cand
    return out


_TIP_LEVELS = 3  # the levels the tip repair checks (Surface's default)
_TIP_REACH = 1.5  # median edge lengths: how far a repaired tip may move from the drawn end


def _tip_alternatives(mesh: ControlMesh, pl: np.ndarray):
    """Other ends for a cut whose tip folds: ``(polyline, short_tip)`` pairs, nearest first
    (the drawn end merged into its last crossing, then the interior vertices within
    ``_TIP_REACH`` median edge lengths of each end inside the mesh)."""
    P = mesh.points
    med = _median_edge(mesh)
    yield pl, 1.0
    options = []
    for end in (-1, 0):
        q = pl[end]
        if _locate_face(mesh, q) < 0 or _on_border(mesh, q):
            continue
        d = np.linalg.norm(P - q, axis=1)
        for v in np.argsort(d)[:12].tolist():
            if d[v] <= _TIP_REACH * med and not _on_border(mesh, P[v]):
                alt = pl.copy()
                alt[end] = P[v]
                options.append((float(d[v]), alt))
    for _, alt in sorted(options, key=lambda o: o[0]):
        yield alt, _SHORT_TIP


def _cut_once(mesh: ControlMesh, pl: np.ndarray, short_tip: float) -> ControlMesh:
    mesh, path = _insert_polyline(mesh, pl, short_tip)
    n = mesh.n_points
    tri = mesh.triangles
    tail, head, key = _side_keys(tri, n)
    a, b = path[:-1], path[1:]
    blocked = np.minimum(a, b) * n + np.maximum(a, b)
    labels = _fan_labels(tri, n, blocked_keys=blocked)

    side_of = {
        (int(t), int(h)): s
        for s, (t, h) in enumerate(zip(tail.tolist(), head.tolist(), strict=True))
    }
    left_corners: set[int] = set()
    for u, v in zip(a.tolist(), b.tolist(), strict=True):
        s = side_of.get((v, u))  # face traversing v -> u lies to the left of u -> v on screen
        if s is None:
            continue
        f = s // 3
        for vert in (u, v):
            left_corners.add(3 * f + int(np.flatnonzero(tri[f] == vert)[0]))
    left_label = {int(labels[c]): True for c in left_corners}

    order_in_path = {int(v): i for i, v in enumerate(path.tolist())}

    def keeper(v, labs):
        for lab in labs.tolist():
            if left_label.get(int(lab)):
                return int(lab)
        return int(labs[0])

    new_tri, source = _split_by_labels(tri, n, labels, keeper=keeper)
    # Reorder copies by their position along the path (they were appended in vertex order).
    copies = np.arange(n, source.size)
    order = np.argsort([order_in_path.get(int(source[c]), 0) for c in copies], kind="stable")
    perm = np.arange(source.size)
    perm[copies[order]] = np.arange(n, source.size)
    new_tri = perm[new_tri]
    inv = np.empty_like(perm)
    inv[perm] = np.arange(source.size)
    source = source[inv]
    if source.size == n:
        raise MeshError(
            "the cut opens nothing: its path is a single edge with both ends inside the mesh "
            f"(from {tuple(float(c) for c in np.round(pl[0], 2))}); make it longer or start it "
            "on the border."
        )
    return _rebuild(mesh, mesh.points[source], new_tri, mesh.layers, source, context="cut")


def _incircle(p, a, b, c, d) -> float:
    """> 0 when ``d`` lies inside the circumcircle of the positively oriented ``(a, b, c)``."""
    m = np.array([p[a] - p[d], p[b] - p[d], p[c] - p[d]])
    m = np.column_stack([m, (m**2).sum(axis=1)])
    return float(np.linalg.det(m))


def _legalize(
    faces: _Faces, pts: np.ndarray, stack: list[tuple[int, int]], eps: float, *, fixed=()
) -> None:
    """Lawson flips: flip edges ``(a, b)`` on the stack that are not locally Delaunay (never
    the edges ``(min, max)`` in ``fixed``)."""
    guard = 0
    while stack and guard < 100000:
        guard += 1
        a, b = stack.pop()
        if (min(a, b), max(a, b)) in fixed:
            continue
        f1 = faces.side.get((a, b))
        f2 = faces.side.get((b, a))
        if f1 is None or f2 is None or faces.layer[f1] != faces.layer[f2]:
            continue
        t1, t2 = faces.tri[f1], faces.tri[f2]
        c = t1[(t1.index(a) + 2) % 3]
        d = t2[(t2.index(b) + 2) % 3]
        if faces.has_edge(c, d) or _incircle(pts, a, b, c, d) <= eps * eps:
            continue
        if _area2(pts, a, d, c) <= eps or _area2(pts, b, c, d) <= eps:
            continue
        faces.replace(f1, (a, d, c))
        faces.replace(f2, (b, c, d))
        stack.extend([(a, d), (d, b)])


def add_points(
    mesh: ControlMesh,
    points: Real[AnyArray, "p 2"] | ArrayInput,
    *,
    delaunay: bool = True,
    constraints: Sequence[tuple[int, int]] | Int[AnyArray, "k 2"] = (),
) -> ControlMesh:
    """``mesh`` with new vertices inserted into its triangles (appended, untagged).

    Each point is inserted into the triangle that contains it (split 1-to-3; a point on an edge
    splits the edge's triangles 1-to-2). With ``delaunay=True`` the edges around it are then
    flipped (Lawson) until they are locally Delaunay; flips never cross a border, a slit or a
    change of layer, so holes, slits and layers are kept, nor one of ``constraints`` (vertex
    pairs ``(a, b)``: edges connected or flipped by hand; a point inserted on one makes both
    halves constraints). New faces inherit the layer of the face they split. Existing
    vertices keep their indices; faces may be renumbered.

    Raises:
        MeshError: a point outside every triangle, or on an existing vertex.

    Examples:
        >>> import diffffd
        >>> points = [[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]]
        >>> mesh = diffffd.ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> more = diffffd.add_points(mesh, [[10, 5]])
        >>> more, more.points[5].tolist()
        (ControlMesh(n_points=6, n_triangles=6, interpolating=[]), [10.0, 5.0])
    """
    mesh = _require_mesh(mesh)
    new = _as_xy(points, "points", min_rows=1)
    pts = np.concatenate([mesh.points, new])
    scale = float(np.ptp(pts, axis=0).max()) or 1.0
    eps = _DEGENERATE_REL_AREA * scale * scale
    faces = _Faces(mesh.triangles, mesh.layers)
    n0 = mesh.n_points
    fixed = _edge_set(constraints, n0)
    for j in range(new.shape[0]):
        v = n0 + j
        tri, _ = faces.arrays()
        alive = [f for f, t in enumerate(faces.tri) if t is not None]
        q = pts[v]
        A, B, C = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]

        def cr(u, w, z):
            return (w[:, 0] - u[:, 0]) * (z[1] - u[:, 1]) - (w[:, 1] - u[:, 1]) * (z[0] - u[:, 0])

        l0, l1, l2 = cr(B, C, q), cr(C, A, q), cr(A, B, q)
        total = l0 + l1 + l2
        lam = np.stack([l0, l1, l2], axis=1) / total[:, None]
        tol = 1e-9
        inside = (lam >= -tol).all(axis=1)
        if not inside.any():
            raise MeshError(
                f"point {j} = {tuple(new[j])} lies outside every triangle; add_points inserts "
                "into existing triangles only (rebuild with mesh_from_points to grow the mesh)."
            )
        k = int(np.flatnonzero(inside)[0])
        f = alive[k]
        t = faces.tri[f]
        near_vertex = np.flatnonzero(lam[k] > 1 - 1e-7)
        if near_vertex.size or np.min(np.linalg.norm(pts[:v] - q, axis=1)) <= 1e-9 * scale:
            w = int(np.argmin(np.linalg.norm(pts[:v] - q, axis=1)))
            raise MeshError(f"point {j} = {tuple(new[j])} coincides with vertex {w}; move it.")
        on_edge = np.flatnonzero(np.abs(lam[k]) <= 1e-7)
        stack = []
        if on_edge.size:
            # the edge opposite corner i: (t[i+1], t[i+2])
            i = int(on_edge[0])
            a, b = t[(i + 1) % 3], t[(i + 2) % 3]
            if (min(a, b), max(a, b)) in fixed:
                fixed.discard((min(a, b), max(a, b)))
                fixed.update({(min(a, v), max(a, v)), (min(v, b), max(v, b))})
            for g, (x, y) in ((faces.side.get((a, b)), (a, b)), (faces.side.get((b, a)), (b, a))):
                if g is None:
                    continue
                tg = faces.tri[g]
                c = tg[(tg.index(x) + 2) % 3]
                layer = faces.layer[g]
                faces.replace(g, (x, v, c))
                faces.add((v, y, c), layer)
                stack.extend([(y, c), (c, x)])
        else:
            a, b, c = t
            layer = faces.layer[f]
            faces.replace(f, (a, b, v))
            faces.add((b, c, v), layer)
            faces.add((c, a, v), layer)
            stack.extend([(a, b), (b, c), (c, a)])
        if delaunay:
            _legalize(faces, pts, stack, eps, fixed=fixed)
    tri, layers = faces.arrays()
    source = np.concatenate([np.arange(n0), np.full(new.shape[0], -1)])
    return _rebuild(mesh, pts, tri, layers, source, context="add_points")


def _ear_fill(pts, poly: list[int], faces: _Faces, eps: float, *, closing_new: bool):
    """Triangulate the simple positive polygon ``poly`` by ear clipping (best ears first).

    Returns the triangles or None when no valid triangulation is found (an ear would be
    inverted, contain another polygon vertex, or create an edge the mesh already has).
    """
    poly = list(poly)
    out = []
    new_edges: set[tuple[int, int]] = set()
    if closing_new:
        a, b = poly[-1], poly[0]
        if faces.has_edge(a, b):
            return None
        new_edges.add((min(a, b), max(a, b)))
    while len(poly) > 3:
        best, best_q = None, -1.0
        for i in range(len(poly)):
            a, b, c = poly[i - 1], poly[i], poly[(i + 1) % len(poly)]
            if _area2(pts, a, b, c) <= eps:
                continue
            key = (min(a, c), max(a, c))
            if faces.has_edge(a, c) or key in new_edges:
                continue
            others = [w for w in poly if w not in (a, b, c)]
            if others:
                o = pts[others]
                inside = True
                for u, w in ((a, b), (b, c), (c, a)):
                    cr = (pts[w][0] - pts[u][0]) * (o[:, 1] - pts[u][1]) - (
                        pts[w][1] - pts[u][1]
                    ) * (o[:, 0] - pts[u][0])
                    inside = inside & (cr >= -eps)
                if np.any(inside):
                    continue
            q = float(_min_angles(pts, np.array([[a, b, c]]))[0])
            if q > best_q:
                best, best_q = i, q
        if best is None:
            return None
        a, b, c = poly[best - 1], poly[best], poly[(best + 1) % len(poly)]
        out.append((a, b, c))
        new_edges.add((min(a, c), max(a, c)))
        del poly[best]
    if _area2(pts, *poly) <= eps:
        return None
    out.append(tuple(poly))
    return out


def _segments_cross(p, q, r, s, eps: float) -> bool:
    """Whether the closed segments ``p-q`` and ``r-s`` meet (touching counts)."""

    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    d1, d2 = orient(r, s, p), orient(r, s, q)
    d3, d4 = orient(p, q, r), orient(p, q, s)
    if ((d1 > eps and d2 < -eps) or (d1 < -eps and d2 > eps)) and (
        (d3 > eps and d4 < -eps) or (d3 < -eps and d4 > eps)
    ):
        return True
    for a, b, c, d in ((r, s, p, d1), (r, s, q, d2), (p, q, r, d3), (p, q, s, d4)):
        if (
            abs(d) <= eps
            and min(a[0], b[0]) - 1e-12 <= c[0] <= max(a[0], b[0]) + 1e-12
            and (min(a[1], b[1]) - 1e-12 <= c[1] <= max(a[1], b[1]) + 1e-12)
        ):
            return True
    return False


def _chord_inside_fan(pts, v: int, ring: list[int], eps: float) -> bool:
    """Whether the chord between a border vertex's two border neighbours runs inside its fan.

    True when the corner at ``v`` is convex, the polygon ``ring`` (closed by the chord) has
    positive area, and the chord meets no other edge of the ring.
    """
    b1, bk = ring[0], ring[-1]
    if _area2(pts, v, b1, bk) <= eps or _polygon_area(pts[ring]) <= eps:
        return False
    for u, w in zip(ring[:-1], ring[1:], strict=True):
        if b1 in (u, w) or bk in (u, w):
            continue
        if _segments_cross(pts[b1], pts[bk], pts[u], pts[w], eps):
            return False
    for u in ring[1:-1]:
        if _segments_cross(pts[b1], pts[bk], pts[u], pts[u], eps):
            return False
    return True


def remove_points(mesh: ControlMesh, vertices: Sequence[int], *, fill: bool = True) -> ControlMesh:
    """``mesh`` without ``vertices``, their holes re-triangulated.

    Vertices are removed one by one. With ``fill=True`` the polygon left by an interior vertex
    (its one-ring) is re-triangulated by ear clipping (best-shaped ears first, never creating
    an edge the mesh already has); a border vertex's fan is replaced by a triangulation of its
    one-ring closed by the chord between its two border neighbours when that polygon is simple
    and convex at the chord, otherwise the fan is just removed (a notch). With ``fill=False``
    the incident triangles are removed, leaving a hole. New faces take the layer of the
    removed face they overlap most (the first of the fan). Vertices left in no triangle are
    removed too; the rest keep their relative order and tags.

    Raises:
        MeshError: bad indices, an interior vertex whose hole cannot be re-triangulated, a
            removal that would leave a bowtie or no triangle.

    Examples:
        >>> import diffffd
        >>> points = [[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]]
        >>> mesh = diffffd.ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> diffffd.remove_points(mesh, [4])  # the centre's hole filled with two triangles
        ControlMesh(n_points=4, n_triangles=2, interpolating=[])
        >>> try:
        ...     diffffd.remove_points(mesh, [4], fill=False)  # would leave no triangle
        ... except diffffd.MeshError as e:
        ...     print(type(e).__name__)
        MeshError
    """
    mesh = _require_mesh(mesh)
    idx = _as_indices(vertices, mesh.n_points, "vertices")
    pts = mesh.points
    scale = float(np.ptp(pts, axis=0).max()) or 1.0
    eps = _DEGENERATE_REL_AREA * scale * scale
    faces = _Faces(mesh.triangles, mesh.layers)
    for v in idx.tolist():
        fan = sorted(faces.at.get(v, ()))
        if not fan:
            continue
        layer = faces.layer[fan[0]]
        ring, is_open = faces.link(v)
        for f in fan:
            faces.remove(f)
        if not fill:
            continue
        if not is_open:
            new = _ear_fill(pts, ring, faces, eps, closing_new=False)
            if new is None:
                raise MeshError(
                    f"the hole left by removing interior vertex {v} cannot be re-triangulated "
                    "without inverted triangles or duplicate edges; move it first, or pass "
                    "fill=False to leave a hole."
                )
        else:
            new = None
            if len(ring) >= 3 and _chord_inside_fan(pts, v, ring, eps):
                new = _ear_fill(pts, ring, faces, eps, closing_new=True)
        for t in new or ():
            faces.add(t, layer)
    tri, layers = faces.arrays()
    if tri.shape[0] == 0:
        raise MeshError(f"removing vertices {idx.tolist()} would leave no triangle.")
    b = _first_bowtie(tri, mesh.n_points)
    if b is not None:
        raise MeshError(
            f"removing vertices {idx.tolist()} leaves vertex {b} joining separate fans of "
            "triangles (a bowtie); remove it too, or cut there first."
        )
    return _rebuild(mesh, pts, tri, layers, np.arange(mesh.n_points), context="remove_points")


def move_points(
    mesh: ControlMesh,
    vertices: Sequence[int] | Int[AnyArray, " _k"] | int,
    positions: Real[AnyArray, "k 2"] | ArrayInput,
) -> ControlMesh:
    """``mesh`` with ``vertices`` moved to ``positions`` (pixels); topology and tags kept.

    Raises:
        MeshError: bad indices or positions (shape, NaN), or a move that would invert or
            flatten a triangle (named, with the moved vertex).

    Examples:
        >>> import diffffd
        >>> points = [[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]]
        >>> mesh = diffffd.ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> diffffd.move_points(mesh, [4], [[6, 8]]).points[4].tolist()
        [6.0, 8.0]
        >>> try:
        ...     diffffd.move_points(mesh, [4], [[20, 7.5]])  # past the right border
        ... except diffffd.MeshError as e:
        ...     print(e)
        moving vertex 4 inverts or flattens triangle 1 = (1, 2, 4); ...
    """
    mesh = _require_mesh(mesh)
    idx = _as_indices(vertices, mesh.n_points, "vertices")
    pos = _as_xy(positions, "positions", min_rows=1)
    if pos.shape[0] != idx.size:
        raise MeshError(
            f"`positions` must have shape ({idx.size}, 2), one row per listed vertex; got "
            f"{pos.shape}."
        )
    pts = mesh.points.copy()
    pts[idx] = pos
    scale = float(np.ptp(pts, axis=0).max()) or 1.0
    area = signed_areas(pts, mesh.triangles)
    bad = np.flatnonzero(area <= _DEGENERATE_REL_AREA * scale * scale)
    if bad.size:
        f = int(bad[0])
        movers = [int(v) for v in mesh.triangles[f] if v in set(idx.tolist())]
        raise MeshError(
            f"moving vertex {movers[0] if movers else idx[0]} inverts or flattens triangle {f} = "
            f"{tuple(int(v) for v in mesh.triangles[f])}; move it less far, or flip/remove "
            "edges first."
        )
    return mesh.replace(points=pts)


def flip_edge(mesh: ControlMesh, edge: tuple[int, int]) -> ControlMesh:
    """``mesh`` with the interior edge ``(a, b)`` flipped to the other diagonal of its quad.

    The two triangles keep their indices (and layers); vertices and tags are unchanged.

    Raises:
        MeshError: not an edge, a border edge, a non-convex quad (the flip would invert a
            triangle), the other diagonal already an edge, or the two faces on different layers.

    Examples:
        >>> import diffffd
        >>> square = diffffd.ControlMesh([[0, 0], [10, 0], [10, 10], [0, 10]], [[0, 1, 2], [0, 2, 3]])
        >>> diffffd.flip_edge(square, (0, 2)).triangles.tolist()  # now split along (1, 3)
        [[2, 3, 1], [0, 1, 3]]
    """
    mesh = _require_mesh(mesh)
    try:
        a, b = (int(v) for v in edge)
    except (TypeError, ValueError):
        raise MeshError(f"`edge` must be a pair of vertex indices (a, b); got {edge!r}.") from None
    n = mesh.n_points
    for v in (a, b):
        if not 0 <= v < n:
            raise MeshError(f"edge ({a}, {b}): vertex {v} does not exist (0..{n - 1}).")
    faces = _Faces(mesh.triangles, mesh.layers)
    f1, f2 = faces.side.get((a, b)), faces.side.get((b, a))
    if f1 is None and f2 is None:
        raise MeshError(f"({a}, {b}) is not an edge of the mesh.")
    if f1 is None or f2 is None:
        raise MeshError(
            f"edge ({a}, {b}) is on the border (one triangle); only interior edges flip."
        )
    if faces.layer[f1] != faces.layer[f2]:
        raise MeshError(
            f"edge ({a}, {b}) separates triangles {f1} and {f2} on different layers "
            f"({faces.layer[f1]} and {faces.layer[f2]}); set one layer first."
        )
    t1, t2 = faces.tri[f1], faces.tri[f2]
    c = t1[(t1.index(a) + 2) % 3]
    d = t2[(t2.index(b) + 2) % 3]
    if faces.has_edge(c, d):
        raise MeshError(
            f"flipping edge ({a}, {b}) would create edge ({c}, {d}), which already exists."
        )
    pts = mesh.points
    eps = _DEGENERATE_REL_AREA * (float(np.ptp(pts, axis=0).max()) or 1.0) ** 2
    if _area2(pts, a, d, c) <= eps or _area2(pts, b, c, d) <= eps:
        raise MeshError(
            f"edge ({a}, {b}) cannot flip: the quad ({a}, {d}, {b}, {c}) is not strictly convex, "
            "so the flipped triangles would be inverted or flat."
        )
    tri = mesh.triangles.copy()
    tri[f1] = (a, d, c)
    tri[f2] = (b, c, d)
    return mesh.replace(triangles=tri)


def set_layers(
    mesh: ControlMesh, faces: Sequence[int] | Int[AnyArray, " _k"] | int, layer: int | float
) -> ControlMesh:
    """``mesh`` with triangles ``faces`` on ``layer`` (higher is drawn on top).

    Raises:
        MeshError: bad face indices or a non-integer layer.

    Examples:
        >>> import diffffd
        >>> points = [[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]]
        >>> mesh = diffffd.ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> diffffd.set_layers(mesh, [0, 1], 2).layers  # drawn over triangles 2 and 3
        array([2, 2, 0, 0])
    """
    mesh = _require_mesh(mesh)
    idx = _as_indices(faces, mesh.n_triangles, "faces", what="triangle")
    if isinstance(layer, bool) or not isinstance(layer, (int, np.integer)):
        raise MeshError(f"`layer` must be an integer; got {layer!r}.")
    lay = mesh.layers.copy()
    lay[idx] = int(layer)
    return mesh.replace(layers=lay)
