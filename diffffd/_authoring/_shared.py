"""Shared helpers of :mod:`diffffd._authoring`: input checks, connectivity of triangle arrays,
the mutable face set of local edits, rebuilding a validated mesh with its tags carried, and the
settings of the builders (host-side NumPy/SciPy)."""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from diffffd._errors import MeshError
from diffffd._mesh import ControlMesh
from diffffd._topology import ring_from_links

__all__ = []


_DEGENERATE_REL_AREA = 1e-9  # triangles below this * scale**2 are degenerate (dropped / refused)
# mesh_from_image samples outlines at spacing h, denser (down to h * _SAMPLE_MIN_SPACING) where
# the outline, averaged over _SAMPLE_WINDOW * h, turns by more than _SAMPLE_TURN degrees per sample.
_SAMPLE_TURN = 30.0
_SAMPLE_WINDOW = 0.5
_SAMPLE_MIN_SPACING = 0.25
_MAX_PIN_TURN = 75.0  # degrees: sharper border corners (and their neighbours) are not pinned
_MAX_EAR_TURN = 20.0  # degrees: ear tips (border vertices in one triangle) turning more: not pinned
_MAX_REPAIRS = 40  # failed Surface builds mesh_from_image repairs before giving up
_SHORT_TIP = 0.25  # a cut tip closer than this (median edge lengths) to its last crossing merges
_BORDER_REACH = 0.5  # cut ends this close to the border (in median edge lengths) reach it
_MAX_FOLD_PEELS = 60  # rounds of peeling folding border triangles in mesh_from_points


# =============================================================================================
# Input checks
# =============================================================================================


def _as_xy(values, name: str, *, min_rows: int = 1) -> np.ndarray:
    """A finite ``(k, 2)`` float64 array, or a MeshError naming the bad row."""
    try:
        arr = np.array(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise MeshError(
            f"`{name}` must be a numeric array of shape (k, 2) of (x, y) pixels."
        ) from None
    if arr.ndim == 1 and arr.shape[0] == 2 and min_rows <= 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise MeshError(f"`{name}` must have shape (k, 2) of (x, y) pixels; got {arr.shape}.")
    if arr.shape[0] < min_rows:
        raise MeshError(f"`{name}` needs at least {min_rows} points; got {arr.shape[0]}.")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise MeshError(f"`{name}` row {i} is not finite: {tuple(arr[i])}; use finite numbers.")
    return arr


def _as_indices(
    values, n: int, name: str, *, what: str = "vertex", allow_empty=False
) -> np.ndarray:
    """Unique in-range integer indices ``(k,)`` (order kept), or a MeshError naming the entry."""
    if isinstance(values, (int, np.integer)) and not isinstance(values, bool):
        values = [values]
    arr = np.asarray(list(values) if not isinstance(values, np.ndarray) else values)
    if arr.size == 0:
        if allow_empty:
            return np.zeros(0, dtype=np.int64)
        raise MeshError(f"`{name}` is empty; give at least one {what} index.")
    if arr.ndim != 1 or arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer):
        raise MeshError(
            f"`{name}` must be a sequence of integer {what} indices; got {arr.tolist()!r}."
        )
    arr = arr.astype(np.int64)
    for j, v in enumerate(arr.tolist()):
        if not 0 <= v < n:
            raise MeshError(
                f"`{name}` entry {j} is {what} {v}, which does not exist (valid indices are "
                f"0..{n - 1})."
            )
    _, first, counts = np.unique(arr, return_index=True, return_counts=True)
    if (counts > 1).any():
        v = int(arr[first[np.flatnonzero(counts > 1)[0]]])
        raise MeshError(f"`{name}` lists {what} {v} more than once; list each {what} once.")
    return arr


def _per_entry(values, k: int, name: str, default: float) -> np.ndarray:
    if values is None:
        return np.full(k, default, dtype=np.float64)
    try:
        arr = np.array(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise MeshError(f"`{name}` must be a number or one number per listed vertex.") from None
    if arr.ndim == 0:
        return np.full(k, float(arr))
    if arr.shape != (k,):
        raise MeshError(f"`{name}` must be a number or have shape ({k},); got {arr.shape}.")
    return arr


def _key(a: int, b: int) -> tuple[int, int]:
    return (a, b) if a < b else (b, a)


def _edge_set(constraints, n: int, name: str = "constraints") -> set[tuple[int, int]]:
    """Validated undirected edges ``{(min, max)}`` of vertex indices in ``0..n-1``."""
    try:
        arr = np.asarray(constraints, dtype=np.float64).reshape(-1, 2)
    except (TypeError, ValueError):
        raise MeshError(
            f"`{name}` must be a sequence of vertex index pairs (a, b); got {constraints!r:.80}."
        ) from None
    out = set()
    for j, (a, b) in enumerate(arr.tolist()):
        if not (float(a).is_integer() and float(b).is_integer()):
            raise MeshError(f"`{name}` entry {j} = ({a}, {b}) must be two integer vertex indices.")
        a, b = int(a), int(b)
        for v in (a, b):
            if not 0 <= v < n:
                raise MeshError(
                    f"`{name}` entry {j} = ({a}, {b}): vertex {v} does not exist (valid "
                    f"indices are 0..{n - 1})."
                )
        if a == b:
            raise MeshError(f"`{name}` entry {j} = ({a}, {b}) joins a vertex to itself.")
        out.add(_key(a, b))
    return out


def _require_mesh(mesh) -> ControlMesh:
    if not isinstance(mesh, ControlMesh):
        raise MeshError(f"`mesh` must be a diffffd.ControlMesh; got {type(mesh).__name__}.")
    return mesh


# =============================================================================================
# Connectivity helpers (pure functions of `triangles`)
# =============================================================================================


def _side_keys(tri: np.ndarray, n: int):
    """Directed sides ``3f + j`` (tail ``tri[f, j]``, head ``tri[f, j+1]``) and undirected keys."""
    tail = tri.ravel()
    head = tri[:, [1, 2, 0]].ravel()
    key = np.minimum(tail, head) * n + np.maximum(tail, head)
    return tail, head, key


def _boundary_side_mask(tri: np.ndarray, n: int) -> np.ndarray:
    """``(3m,)`` True where the side's edge belongs to one face only."""
    _, _, key = _side_keys(tri, n)
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    return counts[inv] == 1


def _fan_labels(tri: np.ndarray, n: int, blocked_keys: np.ndarray | None = None) -> np.ndarray:
    """Fan label of each corner ``3f + j``: corners of one vertex joined across shared edges.

    Two faces around a vertex are in one fan when they share an edge at that vertex (and the
    edge key is not in ``blocked_keys``). A vertex whose corners carry more than one label is a
    bowtie (or, with blocked edges, a vertex split by a cut). Assumes consistent orientation
    and edges in at most two faces.
    """
    m = tri.shape[0]
    _, _, key = _side_keys(tri, n)
    order = np.argsort(key, kind="stable")
    ks = key[order]
    same = np.flatnonzero(ks[:-1] == ks[1:])
    s1, s2 = order[same], order[same + 1]
    if blocked_keys is not None and len(blocked_keys):
        keep = ~np.isin(key[s1], blocked_keys)
        s1, s2 = s1[keep], s2[keep]

    def head_corner(s):
        return 3 * (s // 3) + (s % 3 + 1) % 3

    # s1 runs u -> v in its face, s2 runs v -> u: tail(s1) ~ head(s2) (u), head(s1) ~ tail(s2) (v).
    rows = np.concatenate([s1, head_corner(s1)])
    cols = np.concatenate([head_corner(s2), s2])
    graph = coo_matrix((np.ones(rows.size), (rows, cols)), shape=(3 * m, 3 * m))
    _, labels = connected_components(graph, directed=False)
    return labels


def _multi_fan_vertices(tri: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Vertices whose corners carry more than one fan label (sorted)."""
    verts = tri.ravel()
    pairs = np.unique(np.stack([verts, labels], axis=1), axis=0)
    v, counts = np.unique(pairs[:, 0], return_counts=True)
    return v[counts > 1]


def _split_by_labels(tri: np.ndarray, n: int, labels: np.ndarray, keeper=None):
    """Give every fan label its own vertex: ``(new_triangles, source)``.

    ``source[i]`` is the original vertex of new vertex ``i``; original vertices keep their index
    for one fan (``keeper(v, fan_labels) -> label``, default the fan with most corners) and the
    other fans get copies appended in order of vertex, then label.
    """
    verts = tri.ravel()
    new_verts = verts.copy()
    source = list(range(n))
    for v in _multi_fan_vertices(tri, labels).tolist():
        corners = np.flatnonzero(verts == v)
        labs, counts = np.unique(labels[corners], return_counts=True)
        keep = keeper(v, labs) if keeper is not None else int(labs[np.argmax(counts)])
        for lab in labs.tolist():
            if lab == keep:
                continue
            new_verts[corners[labels[corners] == lab]] = len(source)
            source.append(v)
    return new_verts.reshape(-1, 3), np.asarray(source, dtype=np.int64)


def _first_bowtie(tri: np.ndarray, n: int) -> int | None:
    multi = _multi_fan_vertices(tri, _fan_labels(tri, n))
    return int(multi[0]) if multi.size else None


def _min_angles(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Smallest interior angle (degrees) of each triangle."""
    p = points[tri]
    e = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 1], p[:, 0] - p[:, 2]], axis=1)
    ln = np.linalg.norm(e, axis=2)
    area2 = np.abs(e[:, 0, 0] * e[:, 1, 1] - e[:, 0, 1] * e[:, 1, 0])
    # sin(angle opposite side i) = area2 / (product of the two other sides)
    sines = area2[:, None] / np.maximum(np.roll(ln, 1, axis=1) * np.roll(ln, 2, axis=1), 1e-300)
    # the smallest angle has the smallest sine (an obtuse angle's sine is that of the sum of
    # the other two, which exceeds both) and is acute, so asin of the smallest sine is exact
    return np.degrees(np.arcsin(np.clip(sines.min(axis=1), 0.0, 1.0)))


def _rebuild(mesh: ControlMesh, points, tri, layers, source, *, context: str) -> ControlMesh:
    """A validated mesh from edited arrays: drop vertices in no triangle, carry tags.

    ``source[i]`` is the vertex of ``mesh`` that new vertex ``i`` comes from (or -1 for a new
    vertex). Copies of a tagged vertex inherit its tag, appended after the surviving tags.
    """
    points = np.asarray(points, dtype=np.float64)
    tri = np.asarray(tri, dtype=np.int64).reshape(-1, 3)
    if tri.shape[0] == 0:
        raise MeshError(f"{context} would leave no triangle; a control mesh needs at least one.")
    n_new = points.shape[0]
    used = np.zeros(n_new, dtype=bool)
    used[tri.ravel()] = True
    remap = np.full(n_new, -1, dtype=np.int64)
    remap[used] = np.arange(int(used.sum()))
    source = np.asarray(source, dtype=np.int64)[used]
    tag_of = {v: j for j, v in enumerate(mesh.interpolating)}
    first_copy: dict[int, int] = {}
    copies: list[tuple[int, int]] = []
    for i, s in enumerate(source.tolist()):
        if s in tag_of:
            if s in first_copy:
                copies.append((i, tag_of[s]))
            else:
                first_copy[s] = i
    interp, ten, nor = [], [], []
    for v in mesh.interpolating:
        if v in first_copy:
            j = tag_of[v]
            interp.append(first_copy[v])
            ten.append(mesh.tension[j])
            nor.append(mesh.normal[j])
    for i, j in copies:
        interp.append(i)
        ten.append(mesh.tension[j])
        nor.append(mesh.normal[j])
    try:
        return ControlMesh(
            points[used],
            remap[tri],
            interpolating=interp,
            tension=np.asarray(ten, dtype=np.float64),
            normal=np.asarray(nor, dtype=np.float64),
            layers=np.asarray(layers, dtype=np.int64),
        )
    except MeshError as exc:
        raise MeshError(
            f"{context} would make an invalid mesh (indices of the result): {exc}"
        ) from exc


class _Faces:
    """A small mutable face set for local edits (flips, splits, re-triangulation)."""

    def __init__(self, triangles: np.ndarray, layers: np.ndarray):
        self.tri: list[list[int] | None] = [list(map(int, t)) for t in triangles]
        self.layer: list[int] = [int(x) for x in layers]
        self.side: dict[tuple[int, int], int] = {}
        self.at: dict[int, set[int]] = {}
        for f, t in enumerate(self.tri):
            self._index(f, t)

    def _index(self, f: int, t: list[int]) -> None:
        for j in range(3):
            self.side[(t[j], t[(j + 1) % 3])] = f
            self.at.setdefault(t[j], set()).add(f)

    def add(self, t, layer: int) -> int:
        t = [int(v) for v in t]
        self.tri.append(t)
        self.layer.append(int(layer))
        f = len(self.tri) - 1
        self._index(f, t)
        return f

    def remove(self, f: int) -> None:
        t = self.tri[f]
        for j in range(3):
            key = (t[j], t[(j + 1) % 3])
            # (a side another face took over while faces are replaced one at a time, as a
            # flip does, is that face's now: it stays)
            if self.side.get(key) == f:
                del self.side[key]
            self.at[t[j]].discard(f)
        self.tri[f] = None

    def replace(self, f: int, t) -> None:
        layer = self.layer[f]
        self.remove(f)
        self.tri[f] = [int(v) for v in t]
        self.layer[f] = layer
        self._index(f, self.tri[f])

    def has_edge(self, a: int, b: int) -> bool:
        return (a, b) in self.side or (b, a) in self.side

    def link(self, v: int) -> tuple[list[int], bool]:
        """Ordered one-ring of ``v`` following the face orientation, and whether it is open."""
        nxt = {}
        for f in self.at.get(v, ()):
            t = self.tri[f]
            j = t.index(v)
            nxt[t[(j + 1) % 3]] = t[(j + 2) % 3]
        return ring_from_links(nxt)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        alive = [f for f, t in enumerate(self.tri) if t is not None]
        tri = np.array([self.tri[f] for f in alive], dtype=np.int64).reshape(-1, 3)
        return tri, np.array([self.layer[f] for f in alive], dtype=np.int64)


def _area2(p, a, b, c) -> float:
    pa, pb, pc = p[a], p[b], p[c]
    return float((pb[0] - pa[0]) * (pc[1] - pa[1]) - (pb[1] - pa[1]) * (pc[0] - pa[0]))


def _boundary_neighbours(tri: np.ndarray, n: int):
    """(is_boundary, prev, next) per vertex from the boundary sides (face orientation)."""
    tail, head, _ = _side_keys(tri, n)
    bnd = _boundary_side_mask(tri, n)
    prev = np.arange(n)
    nxt = np.arange(n)
    nxt[tail[bnd]] = head[bnd]
    prev[head[bnd]] = tail[bnd]
    is_b = np.zeros(n, dtype=bool)
    is_b[tail[bnd]] = True
    return is_b, prev, nxt


def _boundary_loops_of(tri: np.ndarray, n: int) -> list[np.ndarray]:
    is_b, _, nxt = _boundary_neighbours(tri, n)
    seen = np.zeros(n, dtype=bool)
    loops = []
    for v in np.flatnonzero(is_b).tolist():
        if seen[v]:
            continue
        loop = [v]
        seen[v] = True
        w = int(nxt[v])
        while w != v and not seen[w]:
            loop.append(w)
            seen[w] = True
            w = int(nxt[w])
        loops.append(np.asarray(loop, dtype=np.int64))
    return loops


def _polygon_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
