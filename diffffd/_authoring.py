"""Authoring and editing control meshes (host-side NumPy/SciPy).

Building:

- :func:`mesh_from_points` — Delaunay triangulation of user points, optionally restricted to a
  polygon set (outer borders and holes) or a boolean mask, cleaned up into a valid
  :class:`~diffffd._mesh.ControlMesh` in a documented way (see its docstring).
- :func:`mesh_from_image` — outline(s) of an object in an image (alpha, mask or threshold),
  resampled to a control density, interior points on a jittered hexagonal lattice, triangulated
  with :func:`mesh_from_points`, border pinned (interpolating) so the limit border follows the
  outline; returns the mesh and an :class:`ImageMeshReport` (border error in pixels, measured
  on a :class:`~diffffd._surface.Surface`, which also checks the ghost points).

Editing (each returns a **new** validated mesh and leaves its input unchanged; an invalid edit
raises :class:`~diffffd._errors.MeshError` naming the offending index, in the *input* mesh's
numbering): :func:`remove_triangles`, :func:`cut`, :func:`add_points`, :func:`remove_points`,
:func:`move_points`, :func:`flip_edge`, :func:`set_interpolating`, :func:`unset_interpolating`,
:func:`set_layers`.

Index bookkeeping. Tags (``interpolating`` with ``tension`` and ``normal``) and per-face
``layers`` are carried through every index change: a vertex that survives keeps its tag, a
vertex copy (bowtie split, cut) inherits the tag of its original (appended at the end of
``interpolating``), a removed vertex loses it. Unless a function says otherwise, surviving
vertices keep their relative order and new vertices are appended at the end.

Orientation: every triangle produced here has positive signed area in ``(x, y)`` (the
orientation of :mod:`diffffd._mesh`); "right of a path" below means right-hand side on screen
(y down) when walking along the path, which is the side where ``(q - p) x (r - p) > 0``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from jaxtyping import Bool, Float, Int
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import Delaunay, QhullError, cKDTree

from diffffd._errors import GhostError, ImageError, MeshError
from diffffd._mesh import ControlMesh, _face_components, signed_areas

__all__ = [
    "TriangulationReport",
    "ImageMeshReport",
    "mesh_from_points",
    "mesh_from_image",
    "object_mask",
    "remove_triangles",
    "cut",
    "cut_path",
    "add_points",
    "remove_points",
    "move_points",
    "flip_edge",
    "set_interpolating",
    "unset_interpolating",
    "set_layers",
]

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
            del self.side[(t[j], t[(j + 1) % 3])]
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
        targets = set(nxt.values())
        starts = [b for b in nxt if b not in targets]
        start = starts[0] if starts else min(nxt)
        ring = [start]
        w = nxt.get(start)
        while w is not None and w != start:
            ring.append(w)
            w = nxt.get(w)
        return ring, bool(starts)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        alive = [f for f, t in enumerate(self.tri) if t is not None]
        tri = np.array([self.tri[f] for f in alive], dtype=np.int64).reshape(-1, 3)
        return tri, np.array([self.layer[f] for f in alive], dtype=np.int64)


def _area2(p, a, b, c) -> float:
    pa, pb, pc = p[a], p[b], p[c]
    return float((pb[0] - pa[0]) * (pc[1] - pa[1]) - (pb[1] - pa[1]) * (pc[0] - pa[0]))


# =============================================================================================
# mesh_from_points
# =============================================================================================


@dataclass(frozen=True)
class TriangulationReport:
    """What :func:`mesh_from_points` kept and removed.

    Attributes:
        source_index: ``(n,)`` input point index of each mesh vertex (bowtie copies repeat
            their original's index).
        dropped_points: input points that are in no kept triangle (duplicates, points outside
            the region, points whose triangles were all dropped), sorted.
        n_degenerate: triangles dropped because their area was (numerically) zero.
        n_outside: triangles dropped because their centroid is outside ``polygon``/``mask``.
        n_slivers: border triangles dropped (peeled) for a smallest angle below ``min_angle``.
        split_vertices: input indices of bowtie vertices that were split into one copy per fan.
        dropped_tags: input indices of ``interpolating`` vertices that were dropped.
        folded: border triangles (as input point indices) removed because the rest surface
            (levels 1 to ``fold_levels``, level meshes and limits) folded in or next to them.
    """

    source_index: Int[np.ndarray, " n"]
    dropped_points: tuple[int, ...] = ()
    n_degenerate: int = 0
    n_outside: int = 0
    n_slivers: int = 0
    split_vertices: tuple[int, ...] = ()
    dropped_tags: tuple[int, ...] = ()
    folded: tuple[tuple[int, int, int], ...] = ()

    def __str__(self) -> str:
        parts = [f"{len(self.source_index)} vertices kept"]
        if self.dropped_points:
            parts.append(f"{len(self.dropped_points)} points dropped")
        for what, k in (
            ("degenerate", self.n_degenerate),
            ("outside", self.n_outside),
            ("sliver", self.n_slivers),
        ):
            if k:
                parts.append(f"{k} {what} triangles dropped")
        if self.folded:
            parts.append(f"{len(self.folded)} folding border triangles peeled")
        if self.split_vertices:
            parts.append(f"{len(self.split_vertices)} bowtie vertices split")
        if self.dropped_tags:
            parts.append(f"{len(self.dropped_tags)} tags dropped")
        return ", ".join(parts)


def _polygon_list(polygon) -> list[np.ndarray]:
    try:
        single = np.asarray(polygon, dtype=np.float64)
        if single.ndim == 2 and single.shape[1] == 2:
            polys = [single]
        else:
            raise ValueError
    except (TypeError, ValueError):
        polys = [_as_xy(p, f"polygon[{j}]", min_rows=3) for j, p in enumerate(polygon)]
    for j, p in enumerate(polys):
        if p.shape[0] < 3 or not np.isfinite(p).all():
            raise MeshError(
                f"polygon {j} must be a finite (p, 2) array with p >= 3 vertices; got {p.shape}."
            )
    if not polys:
        raise MeshError("`polygon` is empty; give at least one (p, 2) polygon or None.")
    return polys


def _inside_polygons(xy: np.ndarray, polys: Sequence[np.ndarray]) -> np.ndarray:
    """Even-odd rule over all polygons: inside an odd number of them (outer borders, holes)."""
    from matplotlib.path import Path

    inside = np.zeros(xy.shape[0], dtype=bool)
    for p in polys:
        inside ^= Path(p).contains_points(xy)
    return inside


def _inside_mask(xy: np.ndarray, mask: np.ndarray) -> np.ndarray:
    h, w = mask.shape
    c = np.rint(xy[:, 0]).astype(np.int64)
    r = np.rint(xy[:, 1]).astype(np.int64)
    ok = (c >= 0) & (c < w) & (r >= 0) & (r < h)
    out = np.zeros(xy.shape[0], dtype=bool)
    out[ok] = mask[r[ok], c[ok]]
    return out


def mesh_from_points(
    points: Float[np.ndarray, "p 2"],
    *,
    polygon=None,
    mask: Bool[np.ndarray, "H W"] | None = None,
    interpolating: Sequence[int] = (),
    tension=None,
    normal=None,
    min_angle: float = 1.0,
    bowtie: str = "split",
    check_folds: bool = True,
    fold_levels: int = 3,
    return_report: bool = False,
):
    """A control mesh from the Delaunay triangulation of ``points``.

    Steps, in order (each removal is counted in the report):

    1. Delaunay triangulation (``scipy.spatial.Delaunay``). Duplicate points are in no
       triangle and are dropped.
    2. Triangles of (numerically) zero area (``|area| <= 1e-9 * scale**2``) are dropped;
       every other triangle is oriented to positive signed area.
    3. With ``polygon`` and/or ``mask``: triangles whose centroid lies outside the region are
       dropped, so holes, concavities and limbs come out right (the region is the even-odd
       union of the polygons, intersected with the mask).
    4. Border slivers: triangles on the border whose smallest angle is below ``min_angle``
       degrees are peeled off, repeatedly (interior thin triangles are kept: dropping them
       would punch holes).
    5. Bowtie vertices (one vertex joining separate fans of triangles, e.g. two limbs touching
       at a corner) are split into one copy per fan (``bowtie="split"``, the copies coincide
       in the rest pose: a slit) or reported as a :class:`MeshError` (``bowtie="raise"``).
    6. Rest folds (the real test, docs/method.md I7): the untagged rest surface is subdivided
       (levels 1 to ``fold_levels``, level meshes and limit positions); a border triangle
       where it folds is peeled, and so are the border triangles at the corners of a folded
       inner triangle (the border moved across that corner). Steps 5-6 repeat until nothing
       folds; the peeled triangles are listed in ``report.folded``.
    7. Points left in no triangle are dropped and the rest re-indexed in input order.

    Args:
        points: ``(p, 2)`` control points ``(x, y)`` in pixels.
        polygon: ``None``, one ``(q, 2)`` polygon, or a sequence of polygons (outer borders
            and holes, combined by the even-odd rule).
        mask: ``(H, W)`` boolean image; a centroid is inside if its nearest pixel is True.
        interpolating: indices into ``points`` to tag as interpolating (bowtie copies are
            tagged too; dropped points lose their tag, listed in the report).
        tension, normal: one value or one per entry of ``interpolating`` (defaults 1 and 0).
        min_angle: border sliver threshold in degrees (0 disables peeling).
        bowtie: ``"split"`` (default) or ``"raise"``.
        check_folds: peel border triangles where the rest surface folds (step 6; default).
        fold_levels: deepest subdivision level checked for folds (default 3).
        return_report: also return a :class:`TriangulationReport`.

    Returns:
        The :class:`ControlMesh` (vertex ``i`` is input point ``report.source_index[i]``), or
        ``(mesh, report)`` with ``return_report=True``.

    Raises:
        MeshError: bad input, all points collinear, or no triangle left in the region.

    Examples:
        >>> import numpy as np
        >>> from diffffd import Surface, mesh_from_points
        >>> pts = np.random.default_rng(0).uniform(0, 100, (30, 2))
        >>> mesh, report = mesh_from_points(pts, return_report=True)
        >>> Surface(mesh).rest_folds
        ()
        >>> mesh.n_points == len(report.source_index)
        True
    """
    pts = _as_xy(points, "points", min_rows=3)
    p = pts.shape[0]
    if bowtie not in ("split", "raise"):
        raise MeshError(f"`bowtie` must be 'split' or 'raise'; got {bowtie!r}.")
    if isinstance(fold_levels, bool) or not isinstance(fold_levels, (int, np.integer)) or not (
        1 <= fold_levels <= 6
    ):
        raise MeshError(f"`fold_levels` must be an integer in [1, 6]; got {fold_levels!r}.")
    if not (isinstance(min_angle, (int, float)) and 0 <= min_angle < 60):
        raise MeshError(f"`min_angle` must be a number of degrees in [0, 60); got {min_angle!r}.")
    tags = _as_indices(interpolating, p, "interpolating", allow_empty=True)
    ten = _per_entry(tension, tags.size, "tension", 1.0)
    nor = _per_entry(normal, tags.size, "normal", 0.0)

    try:
        tri = Delaunay(pts).simplices.astype(np.int64)
    except (QhullError, ValueError) as exc:
        raise MeshError(
            "cannot triangulate `points`: they are collinear or fewer than 3 are distinct "
            f"({str(exc).splitlines()[0] if str(exc) else 'qhull failed'})."
        ) from None

    scale = float(np.ptp(pts, axis=0).max()) or 1.0
    area = signed_areas(pts, tri)
    degenerate = np.abs(area) <= _DEGENERATE_REL_AREA * scale * scale
    tri = tri[~degenerate]
    tri[area[~degenerate] < 0] = tri[area[~degenerate] < 0][:, [0, 2, 1]]
    n_degenerate = int(degenerate.sum())

    n_outside = 0
    if polygon is not None or mask is not None:
        centroids = pts[tri].mean(axis=1)
        inside = np.ones(tri.shape[0], dtype=bool)
        if polygon is not None:
            inside &= _inside_polygons(centroids, _polygon_list(polygon))
        if mask is not None:
            mk = np.asarray(mask)
            if mk.ndim != 2 or mk.dtype != bool:
                raise MeshError(f"`mask` must be a 2D boolean array; got {mk.dtype} {mk.shape}.")
            inside &= _inside_mask(centroids, mk)
        n_outside = int((~inside).sum())
        tri = tri[inside]

    n_slivers = 0
    if min_angle > 0:
        while tri.shape[0]:
            border_face = _boundary_side_mask(tri, p).reshape(-1, 3).any(axis=1)
            thin = border_face & (_min_angles(pts, tri) < min_angle)
            if not thin.any():
                break
            n_slivers += int(thin.sum())
            tri = tri[~thin]

    if tri.shape[0] == 0:
        raise MeshError(
            "no triangle is left: the triangulation has no triangle inside `polygon`/`mask` "
            "(check that the region covers the points and that (x, y) is not swapped)."
        )

    folded: list[tuple[int, int, int]] = []
    for _ in range(_MAX_FOLD_PEELS):
        if tri.shape[0] == 0:
            break
        labels = _fan_labels(tri, p)
        multi = _multi_fan_vertices(tri, labels)
        if multi.size and bowtie == "raise":
            raise MeshError(
                f"point {int(multi[0])} joins separate fans of triangles (a bowtie); move it, "
                "add points near it, or pass bowtie='split' to give each fan its own copy."
            )
        split, source = _split_by_labels(tri, p, labels)
        used = np.zeros(source.size, dtype=bool)
        used[split.ravel()] = True
        remap = np.full(source.size, -1, dtype=np.int64)
        remap[used] = np.arange(int(used.sum()))
        split = remap[split]
        source = source[used]
        if not check_folds:
            break
        peel = _fold_peel(pts[source], split, fold_levels)
        if peel.size == 0:
            break
        folded += [tuple(int(v) for v in t) for t in tri[peel]]
        tri = np.delete(tri, peel, axis=0)
    else:
        raise MeshError(
            f"the rest surface still folds after peeling {len(folded)} border triangles; the "
            "points are too irregular near the border. Add points along the border."
        )
    if tri.shape[0] == 0:
        raise MeshError(
            "no triangle is left after removing the border triangles whose rest surface "
            f"folds ({len(folded)}); add points, or pass check_folds=False."
        )
    tri = split

    kept = np.zeros(p, dtype=bool)
    kept[source] = True
    new_tags, new_ten, new_nor, dropped_tags = [], [], [], []
    for j, v in enumerate(tags.tolist()):
        copies = np.flatnonzero(source == v)
        if copies.size == 0:
            dropped_tags.append(v)
        for c in copies.tolist():
            new_tags.append(c)
            new_ten.append(ten[j])
            new_nor.append(nor[j])
    mesh = ControlMesh(
        pts[source],
        tri,
        interpolating=new_tags,
        tension=np.asarray(new_ten, dtype=np.float64),
        normal=np.asarray(new_nor, dtype=np.float64),
    )
    if not return_report:
        return mesh
    report = TriangulationReport(
        source_index=source,
        dropped_points=tuple(int(i) for i in np.flatnonzero(~kept)),
        n_degenerate=n_degenerate,
        n_outside=n_outside,
        n_slivers=n_slivers,
        split_vertices=tuple(int(v) for v in multi),
        dropped_tags=tuple(dropped_tags),
        folded=tuple(folded),
    )
    return mesh, report


def _fold_peel(points: np.ndarray, tri: np.ndarray, levels: int) -> np.ndarray:
    """Faces of a valid net to peel because its untagged rest surface folds near them.

    A folded face with a border edge is peeled itself. A folded face without one folds
    because the border moved across one of its corners (the corner sits just inside a border
    sliver): the border faces at its corners are peeled instead (or, if it has none, itself).
    """
    from diffffd._surface import untagged_rest_folds

    folds = untagged_rest_folds(ControlMesh(points, tri), levels)
    if not folds:
        return np.zeros(0, dtype=np.int64)
    border = _boundary_side_mask(tri, points.shape[0]).reshape(-1, 3).any(axis=1)
    peel = set()
    for f in folds:
        if border[f]:
            peel.add(f)
            continue
        near = np.flatnonzero(border & np.isin(tri, tri[f]).any(axis=1))
        peel.update(near.tolist() if near.size else [f])
    return np.asarray(sorted(peel), dtype=np.int64)


# =============================================================================================
# mesh_from_image
# =============================================================================================


@dataclass(frozen=True)
class ImageMeshReport:
    """What :func:`mesh_from_image` built and how well its limit border follows the outline.

    Attributes:
        n_points, n_triangles: size of the control mesh.
        spacing: control point spacing in pixels (border samples and interior lattice).
        n_outlines, n_holes: outer borders and holes found (after dropping specks).
        n_dropped_outlines: outlines dropped because they enclose less than ``min_area``.
        outlines: the object's outlines as closed ``(q, 2)`` polylines ``(x, y)`` (sub-pixel
            contours of the smoothed mask; first point not repeated).
        pinned: number of interpolating border vertices.
        unpinned: border vertices left approximating: slit tips, sharp corners (the outline
            turns by more than 75 degrees there) and their two neighbours, and vertices whose
            ghost points failed to build (:class:`~diffffd._errors.GhostError`).
        n_peeled: border triangles removed because the rest subdivided mesh inverted in them
            (a slot or spike of the outline narrower than the spacing).
        border_fitted: (unpinned meshes) whether the border control points were moved so the
            boundary limit curve passes through the outline samples.
        levels: subdivision levels of the surface used to measure the border.
        border_error_max, border_error_mean: distance (pixels) from the finest rest limit
            border points to the outline (and to any cut path, which is border too).
        outline_error_max: largest distance (pixels) from an outline point to the limit border
            (large if part of the object is not covered, e.g. a limb thinner than the spacing).
        triangulation: the :class:`TriangulationReport` of the underlying
            :func:`mesh_from_points` call.
        n_components: connected parts of the final mesh (after the cuts: a cut across the
            object makes two).
    """

    n_points: int
    n_triangles: int
    spacing: float
    n_outlines: int
    n_holes: int
    n_dropped_outlines: int
    outlines: tuple[np.ndarray, ...] = field(repr=False)
    pinned: int
    unpinned: tuple[int, ...]
    n_peeled: int
    border_fitted: bool
    levels: int
    border_error_max: float
    border_error_mean: float
    outline_error_max: float
    triangulation: TriangulationReport = field(repr=False)
    n_components: int = 1

    def summary(self) -> str:
        """A few human-readable lines (what ``diffffd mesh`` prints)."""
        lines = [
            f"control points:  {self.n_points}",
            f"triangles:       {self.n_triangles}",
            f"spacing:         {self.spacing:.2f} px",
            f"outlines:        {self.n_outlines} outer, {self.n_holes} holes"
            + (f" ({self.n_dropped_outlines} specks dropped)" if self.n_dropped_outlines else ""),
            f"components:      {self.n_components}",
            f"pinned border:   {self.pinned} vertices"
            + (f", {len(self.unpinned)} left unpinned" if self.unpinned else "")
            + (f", {self.n_peeled} border triangles peeled" if self.n_peeled else ""),
            f"border error:    max {self.border_error_max:.3f} px, mean "
            f"{self.border_error_mean:.3f} px (levels={self.levels})",
            f"outline error:   max {self.outline_error_max:.3f} px",
        ]
        return "\n".join(lines)


def _luminance(rgb: np.ndarray) -> np.ndarray:
    return rgb[..., 0] * 0.2126 + rgb[..., 1] * 0.7152 + rgb[..., 2] * 0.0722


def object_mask(image_or_mask, *, threshold: float | None = None, dark: bool = False) -> np.ndarray:
    """The object's boolean mask ``(H, W)`` from an image, its alpha, or a mask.

    - boolean ``(H, W)``: used as is.
    - with alpha (``(H, W, 2)`` or ``(H, W, 4)``): ``alpha > threshold`` (default 0.5).
    - grayscale ``(H, W)`` or colour ``(H, W, 3)`` (luminance): ``gray > threshold``
      (``gray < threshold`` with ``dark=True``); default threshold: Otsu's.

    Integer images are scaled by their dtype's maximum (uint8: 255) to ``[0, 1]``.

    Raises:
        ImageError: wrong shape, non-finite values, or an empty mask.
    """
    img = np.asarray(image_or_mask)
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (1, 2, 3, 4)):
        raise ImageError(
            f"expected an image (H, W) or (H, W, C) with C in 1..4, or a boolean mask; got shape "
            f"{img.shape}."
        )
    if img.shape[0] < 2 or img.shape[1] < 2:
        raise ImageError(f"the image is too small to hold an object: shape {img.shape}.")
    if threshold is not None and not (
        isinstance(threshold, (int, float)) and math.isfinite(threshold)
    ):
        raise ImageError(f"`threshold` must be a finite number; got {threshold!r}.")
    if img.dtype == bool:
        if img.ndim == 3:
            img = img[..., 0]
        mask = img
    else:
        if np.issubdtype(img.dtype, np.integer):
            img = img.astype(np.float64) / float(np.iinfo(img.dtype).max)
        else:
            img = img.astype(np.float64)
        if not np.isfinite(img).all():
            raise ImageError("the image has NaN or inf values; expected floats in [0, 1].")
        if img.ndim == 3 and img.shape[2] in (2, 4):
            mask = img[..., -1] > (0.5 if threshold is None else threshold)
        else:
            gray = img if img.ndim == 2 else (img[..., 0] if img.shape[2] == 1 else _luminance(img))
            if threshold is None:
                from skimage.filters import threshold_otsu

                threshold = float(threshold_otsu(gray)) if np.ptp(gray) > 0 else 0.5
            mask = gray < threshold if dark else gray > threshold
    if not mask.any():
        raise ImageError(
            f"the object mask is empty (threshold {threshold}); lower the threshold, use "
            "dark=True for dark objects, or check the alpha channel."
        )
    return np.ascontiguousarray(mask)


def _closed_contours(mask: np.ndarray, smooth: float) -> list[np.ndarray]:
    """Closed sub-pixel outlines ``(q, 2)`` in ``(x, y)`` (first point not repeated)."""
    from skimage.measure import find_contours

    field_ = mask.astype(np.float64)
    if smooth > 0:
        from scipy.ndimage import gaussian_filter

        field_ = gaussian_filter(field_, smooth, mode="nearest")
    padded = np.pad(field_, 1, mode="constant", constant_values=0.0)
    out = []
    for c in find_contours(padded, 0.5):
        xy = c[:, ::-1] - 1.0
        if np.allclose(xy[0], xy[-1]):
            xy = xy[:-1]
        if xy.shape[0] >= 3:
            out.append(np.ascontiguousarray(xy))
    return out


def _polygon_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _perimeter(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1).sum())


def _resample_closed(
    p: np.ndarray, spacing: float, *, max_turn: float, min_spacing: float
) -> np.ndarray:
    """Samples along the closed polyline ``p``: spacing ``spacing``, denser where it turns.

    The density (samples per pixel) is ``1 / spacing + |curvature| / max_turn`` (curvature
    averaged over a window of ``spacing / 4``, so pixel staircases cancel and real corners
    remain), capped at ``1 / min_spacing``: the outline turns by at most about ``max_turn``
    radians between samples where it can. At least 3 samples.
    """
    closed = np.concatenate([p, p[:1]], axis=0)
    seg = np.linalg.norm(closed[1:] - closed[:-1], axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(s[-1])
    step = float(np.clip(spacing / 16.0, 0.25, 1.0))
    nd = max(8, int(math.ceil(total / step)))
    step = total / nd
    t = np.arange(nd) * step
    q = np.stack([np.interp(t, s, closed[:, 0]), np.interp(t, s, closed[:, 1])], axis=1)
    d = np.roll(q, -1, axis=0) - q
    ang = np.arctan2(d[:, 1], d[:, 0])
    turn = np.angle(np.exp(1j * (np.roll(ang, -1) - ang)))  # signed turn per step
    w = max(1, int(round(_SAMPLE_WINDOW * spacing / step)))
    if w > 1 and nd > w:
        ext = np.concatenate([turn[-w:], turn, turn[:w]])
        c = np.cumsum(np.concatenate([[0.0], ext]))
        half = w // 2
        idx = np.arange(nd) + w
        turn = (c[idx + half + 1] - c[idx - (w - half) + 1]) / w
    density = np.minimum(1.0 / spacing + np.abs(turn) / step / max_turn, 1.0 / min_spacing)
    cum = np.concatenate([[0.0], np.cumsum(density * step)])
    k = max(3, int(round(cum[-1])))
    target = (np.arange(k) + 0.5) * (cum[-1] / k)
    arc = np.interp(target, cum, np.concatenate([t, [total]]))
    return np.stack([np.interp(arc, s, closed[:, 0]), np.interp(arc, s, closed[:, 1])], axis=1)


def _hex_lattice(lo: np.ndarray, hi: np.ndarray, spacing: float, rng, jitter: float) -> np.ndarray:
    dy = spacing * math.sqrt(3.0) / 2.0
    ys = np.arange(lo[1], hi[1] + dy, dy)
    xs = np.arange(lo[0] - spacing, hi[0] + spacing, spacing)
    gx, gy = np.meshgrid(xs, ys)
    gx = gx + (np.arange(ys.size)[:, None] % 2) * (spacing / 2.0)
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    if jitter > 0:
        pts = pts + rng.uniform(-jitter, jitter, pts.shape) * spacing
    return pts


def _spacing_for(n_points: int, area: float, perimeter: float, margin_factor: float) -> float:
    """Spacing h with ``perimeter/h + interior lattice count ~ n_points`` (bisection in log h)."""
    density = 2.0 / math.sqrt(3.0)

    def count(h):
        inner = max(area - margin_factor * h * perimeter, 0.0)
        return perimeter / h + density * inner / (h * h)

    lo, hi = 1e-3, max(math.sqrt(area), perimeter)
    for _ in range(80):
        mid = math.sqrt(lo * hi)
        if count(mid) > n_points:
            lo = mid
        else:
            hi = mid
    return math.sqrt(lo * hi)


def _segments(polylines: Sequence[np.ndarray], closed: bool) -> tuple[np.ndarray, np.ndarray]:
    a, b = [], []
    for p in polylines:
        if p.shape[0] < 2:
            continue
        a.append(p if closed else p[:-1])
        b.append(np.roll(p, -1, axis=0) if closed else p[1:])
    if not a:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.concatenate(a), np.concatenate(b)


def _densified(pl: np.ndarray, step: float) -> np.ndarray:
    """The open polyline ``pl`` with points added so no segment is longer than ``step``."""
    out = [pl[:1]]
    for p, q in zip(pl[:-1], pl[1:], strict=True):
        k = max(1, int(math.ceil(float(np.linalg.norm(q - p)) / step)))
        out.append(p + (q - p) * (np.arange(1, k + 1) / k)[:, None])
    return np.concatenate(out)


def _distance_to_segments(q: np.ndarray, a: np.ndarray, b: np.ndarray, k: int = 8) -> np.ndarray:
    """Distance from each query point to the nearest of the segments ``a[i]-b[i]``.

    The ``k`` segments with the nearest midpoints are checked exactly; the segments come from
    densely sampled polylines, so the true nearest segment is among them.
    """
    if a.shape[0] == 0 or q.shape[0] == 0:
        return np.full(q.shape[0], np.inf)
    k = min(k, a.shape[0])
    _, idx = cKDTree(0.5 * (a + b)).query(q, k=k)
    idx = idx.reshape(q.shape[0], k)
    A, B = a[idx], b[idx]
    d = B - A
    t = np.einsum("qkc,qkc->qk", q[:, None, :] - A, d) / np.maximum(
        np.einsum("qkc,qkc->qk", d, d), 1e-300
    )
    closest = A + np.clip(t, 0.0, 1.0)[..., None] * d
    return np.linalg.norm(q[:, None, :] - closest, axis=2).min(axis=1)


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


def _border_turn(points: np.ndarray, prev: np.ndarray, nxt: np.ndarray) -> np.ndarray:
    """Absolute turning angle (degrees) of the border at each vertex (0 for straight)."""
    d1 = points - points[prev]
    d2 = points[nxt] - points
    cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    return np.degrees(np.abs(np.arctan2(cross, (d1 * d2).sum(axis=1))))


def _fan_triangulable(poly: np.ndarray, tiny: float) -> bool:
    """Whether the polygon ``(L, 2)`` has a fan triangulation with all areas > ``tiny``."""
    L = poly.shape[0]
    for i in range(L):
        ok = True
        for j in range(1, L - 1):
            a, b, c = poly[i], poly[(i + j) % L], poly[(i + j + 1) % L]
            if (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]) <= 2 * tiny:
                ok = False
                break
        if ok:
            return True
    return False


def _pinnable_border(points: np.ndarray, tri: np.ndarray, pinned: np.ndarray, prev, nxt):
    """Untag border vertices whose ghosts could not be connected inside a control triangle.

    A pre-check that saves failed Surface builds (the build stays the authority): for every
    triangle, the polygon of its corners and the border ghosts on its edges
    (``G = P +- (B - A) / 6``, docs/method.md §Ghost points, tension 1, normal 0) must have a
    fan triangulation with positive areas. Where it has none, the tagged corner with the sharpest border turn
    is untagged, until every triangle passes. Returns the new ``pinned`` mask.
    """
    pinned = pinned.copy()
    scale = float(np.ptp(points, axis=0).max()) or 1.0
    tiny = 1e-12 * scale * scale
    turn = _border_turn(points, prev, nxt)
    t = (points[nxt] - points[prev]) / 6.0
    todo = set(np.flatnonzero(pinned[tri].any(axis=1)).tolist())
    faces_of: dict[int, list[int]] = {}
    for f in todo:
        for v in tri[f].tolist():
            faces_of.setdefault(v, []).append(f)
    while todo:
        f = todo.pop()
        corners = tri[f].tolist()
        while True:
            poly = []
            for j in range(3):
                u, w = corners[j], corners[(j + 1) % 3]
                poly.append(points[u])
                if pinned[u] and w in (nxt[u], prev[u]):
                    poly.append(points[u] + (t[u] if w == nxt[u] else -t[u]))
                if pinned[w] and u in (nxt[w], prev[w]):
                    poly.append(points[w] + (t[w] if u == nxt[w] else -t[w]))
            if len(poly) == 3 or _fan_triangulable(np.asarray(poly), tiny):
                break
            tagged = [v for v in corners if pinned[v]]
            worst = max(tagged, key=lambda v: turn[v])
            pinned[worst] = False
            todo.update(faces_of.get(worst, []))
            for v in (prev[worst], nxt[worst]):
                todo.update(faces_of.get(int(v), []))
    return pinned


def _fit_border(mesh: ControlMesh) -> tuple[ControlMesh, bool]:
    """Move border control points so each boundary limit curve passes through them.

    The boundary limit mask is ``(a + 4 v + b) / 6`` (docs/method.md §Limit masks and limit
    tangents); the cyclic tridiagonal system
    of each loop is solved for control points whose limits are the current positions. A loop
    whose move would invert or flatten a control triangle takes half or a quarter of the
    move, or stays. Returns the mesh and whether any loop moved.
    """
    from scipy.linalg import solve_circulant

    pts = mesh.points.copy()
    tri = mesh.triangles
    scale = float(np.ptp(pts, axis=0).max())
    eps = _DEGENERATE_REL_AREA * scale * scale
    moved_any = False
    for loop in _boundary_loops_of(tri, mesh.n_points):
        k = loop.size
        if k < 3:
            continue
        c = np.zeros(k)
        c[0], c[1], c[-1] = 4.0 / 6.0, 1.0 / 6.0, 1.0 / 6.0
        delta = solve_circulant(c, pts[loop]) - pts[loop]
        near = np.flatnonzero(np.isin(tri, loop).any(axis=1))
        for step in (1.0, 0.5, 0.25):
            trial = pts.copy()
            trial[loop] += step * delta
            if (signed_areas(trial, tri[near]) > eps).all():
                pts = trial
                moved_any = True
                break
    if not moved_any:
        return mesh, False
    return mesh.replace(points=pts), True


def _error_index(exc: Exception, attr: str) -> int | None:
    v = getattr(exc, attr, None)
    return int(v) if isinstance(v, (int, np.integer)) and not isinstance(v, bool) else None


def _peel_face(mesh: ControlMesh, f: int, flags: np.ndarray) -> tuple[ControlMesh, np.ndarray]:
    """``mesh`` without face ``f`` (bowties split, isolated vertices dropped); flags remapped."""
    keep = np.ones(mesh.n_triangles, dtype=bool)
    keep[f] = False
    tri = mesh.triangles[keep]
    tri, source = _split_by_labels(tri, mesh.n_points, _fan_labels(tri, mesh.n_points))
    used = np.zeros(source.size, dtype=bool)
    used[tri.ravel()] = True
    new = _rebuild(
        mesh, mesh.points[source], tri, mesh.layers[keep], source, context="peeling a triangle"
    )
    return new, flags[source[used]]


def _surface_with_repairs(mesh: ControlMesh, *, levels: int, unpinned, unfitted):
    """Build the Surface, repairing what makes the rest subdivided mesh invert.

    Repairs, one per failed build (at most ``_MAX_REPAIRS``): a GhostError naming a pinned
    vertex untags it; another inversion first undoes the border fit (``unfitted``), then peels
    the named control triangle if it is on the border (the border there is finer than the
    spacing: a slot or spike narrower than it).
    """
    from diffffd._surface import Surface

    flags = np.zeros(mesh.n_points, dtype=bool)
    flags[list(unpinned)] = True
    fitted = unfitted is not None
    n_peeled = 0
    for _ in range(_MAX_REPAIRS):
        try:
            surface = Surface(mesh, levels=levels)
        except GhostError as exc:
            v = _error_index(exc, "vertex")
            if v is None or v not in mesh.interpolating:
                raise
            flags[v] = True
            keep = [u for u in mesh.interpolating if u != v]
            mesh = mesh.replace(interpolating=keep, tension=None, normal=None)
            continue
        if not surface.rest_folds:
            return surface, mesh, tuple(int(v) for v in np.flatnonzero(flags)), n_peeled, fitted
        if fitted:
            mesh, fitted = mesh.replace(points=unfitted.points), False
            continue
        f = int(surface.rest_folds[0])
        if mesh.n_triangles <= 1:
            surface.check_rest("mesh_from_image")
        border = _boundary_side_mask(mesh.triangles, mesh.n_points).reshape(-1, 3)[f].any()
        if not border:
            raise MeshError(
                f"the rest subdivided mesh folds inside control triangle {f}, which is not on "
                "the border; raise n_points or smooth the mask more.",
                triangle=f,
            )
        mesh, flags = _peel_face(mesh, f, flags)
        n_peeled += 1
    raise MeshError(
        f"could not build a surface without inverted rest triangles after {_MAX_REPAIRS} "
        "repairs; raise n_points, smooth the mask more, or use pin_border=False."
    )


def mesh_from_image(
    image_or_mask,
    *,
    n_points: int = 500,
    threshold: float | None = None,
    dark: bool = False,
    pin_border: bool = True,
    margin: float | None = None,
    smooth: float | None = None,
    min_area: float | None = None,
    cuts: Sequence = (),
    levels: int = 3,
    seed: int = 0,
) -> tuple[ControlMesh, ImageMeshReport]:
    """A control mesh covering the object in an image, and a report on its border.

    Steps:

    1. The object mask (:func:`object_mask`: alpha, boolean mask, or threshold).
    2. Its outlines, holes included: ``skimage.measure.find_contours`` at level 0.5 of the
       mask smoothed by a Gaussian of ``smooth`` pixels (default ``max(1, h / 10)`` with the
       spacing ``h`` of step 3, so details far below the spacing, e.g. 1-pixel gaps, do not
       become slots the mesh cannot follow; sub-pixel, closed; the image is padded
       so objects touching the image edge are closed along it). Outlines enclosing less than
       ``min_area`` square pixels (specks, pinholes) are dropped.
    3. A spacing ``h`` so that border samples plus interior points number about ``n_points``;
       each outline is resampled at arc-length spacing ``h``; interior points lie on a
       jittered hexagonal lattice of spacing ``h`` inside the mask, at least ``margin`` pixels
       from the outline (default ``0.6 h``).
    4. :func:`mesh_from_points` constrained to the resampled outlines (triangles with centroid
       outside the object dropped; bowties split), then ``cuts`` are applied with :func:`cut`.
    5. ``pin_border=True``: every border vertex is tagged interpolating (so the limit border
       passes through the outline samples), except slit tips (whose two border neighbours
       coincide). If building the :class:`~diffffd._surface.Surface` fails with a
       :class:`~diffffd._errors.GhostError` naming a vertex, that vertex is untagged and the
       build retried (listed in ``report.unpinned``). ``pin_border=False``: the border control
       points are instead moved so the boundary limit curve (a cubic B-spline) passes through
       the samples (``report.border_fitted``).
    6. The report measures the finest rest limit border against the outlines.

    Args:
        image_or_mask: ``(H, W)`` boolean mask, grayscale or ``(H, W, C)`` image (see
            :func:`object_mask`).
        n_points: approximate number of control points (>= 8).
        threshold: threshold on alpha or gray level (see :func:`object_mask`).
        dark: the object is darker than the background (gray images).
        pin_border: tag the border interpolating (default) or fit it (see step 5).
        margin: keep-away distance (pixels) of interior points from the outline.
        smooth: Gaussian smoothing of the mask (pixels, 0 for none) before contouring;
            default ``max(1, spacing / 10)``.
        min_area: smallest outline area kept (square pixels; default ``h**2 / 2``).
        cuts: polylines ``(p, 2)`` to cut as slits (see :func:`cut`).
        levels: subdivision levels of the surface that checks the ghosts and measures the
            border.
        seed: seed of the lattice jitter (the result is deterministic for a given seed).

    Returns:
        ``(mesh, report)``: the :class:`ControlMesh` (border samples first, then interior
        points) and an :class:`ImageMeshReport`.

    Raises:
        ImageError: unusable image or empty mask. MeshError: bad options, or no mesh could be
        built (e.g. ``n_points`` too small for the object).

    Examples:
        >>> import numpy as np
        >>> from diffffd import Surface, mesh_from_image
        >>> yy, xx = np.mgrid[:40, :40]
        >>> disk = (xx - 20) ** 2 + (yy - 20) ** 2 < 15**2
        >>> mesh, report = mesh_from_image(disk, n_points=30)
        >>> report.border_error_max < 0.5, Surface(mesh).rest_folds
        (True, ())
    """
    if isinstance(n_points, bool) or not isinstance(n_points, (int, np.integer)) or n_points < 8:
        raise MeshError(f"`n_points` must be an integer >= 8; got {n_points!r}.")
    if smooth is not None and not (
        isinstance(smooth, (int, float)) and math.isfinite(smooth) and smooth >= 0
    ):
        raise MeshError(f"`smooth` must be a finite number of pixels >= 0 or None; got {smooth!r}.")
    if margin is not None and not (
        isinstance(margin, (int, float)) and math.isfinite(margin) and margin >= 0
    ):
        raise MeshError(f"`margin` must be a finite number of pixels >= 0 or None; got {margin!r}.")
    if min_area is not None and not (
        isinstance(min_area, (int, float)) and math.isfinite(min_area) and min_area >= 0
    ):
        raise MeshError(f"`min_area` must be a finite area in px^2 >= 0 or None; got {min_area!r}.")
    mask = object_mask(image_or_mask, threshold=threshold, dark=dark)
    contours = _closed_contours(mask, 1.0 if smooth is None else float(smooth))
    if not contours:
        raise ImageError("no outline found in the mask; is the object more than a pixel wide?")

    area = float(mask.sum())
    perimeter = sum(_perimeter(c) for c in contours)
    margin_factor = 0.6 if margin is None else 0.0
    h = _spacing_for(int(n_points), area, perimeter, margin_factor)
    if smooth is None and h / 10.0 > 1.0:
        contours = _closed_contours(mask, h / 10.0) or contours
    keep_area = h * h / 2.0 if min_area is None else float(min_area)
    kept = [c for c in contours if abs(_polygon_area(c)) >= keep_area]
    n_dropped = len(contours) - len(kept)
    if not kept:
        raise MeshError(
            f"every outline encloses less than {keep_area:.1f} px^2 at spacing {h:.1f} px; "
            "raise `n_points` or lower `min_area`."
        )
    depth = np.zeros(len(kept), dtype=np.int64)
    if len(kept) > 1:
        for i, c in enumerate(kept):
            depth[i] = sum(
                bool(_inside_polygons(c[:1], [o])[0]) for j, o in enumerate(kept) if j != i
            )
    n_holes = int((depth % 2 == 1).sum())

    dense = np.concatenate(kept)
    tree = cKDTree(dense)
    lo = dense.min(axis=0)
    hi = dense.max(axis=0)

    def sample(h):
        border = [
            _resample_closed(
                c, h, max_turn=math.radians(_SAMPLE_TURN), min_spacing=h * _SAMPLE_MIN_SPACING
            )
            for c in kept
        ]
        lattice = _hex_lattice(lo, hi, h, np.random.default_rng(seed), 0.08)
        m_keep = 0.6 * h if margin is None else float(margin)
        inside = _inside_mask(lattice, mask)
        lattice = lattice[inside]
        if lattice.shape[0]:
            d, _ = tree.query(lattice, k=1, distance_upper_bound=m_keep)
            lattice = lattice[~np.isfinite(d)]
        return border, lattice

    border, interior = sample(h)
    for _ in range(4):  # corner samples do not scale with h: correct the spacing a few times
        count = sum(b.shape[0] for b in border) + interior.shape[0]
        if abs(count - n_points) <= 0.03 * n_points:
            break
        h *= math.sqrt(count / n_points)
        border, interior = sample(h)
    all_pts = np.concatenate(border + [interior])
    mesh, tri_report = mesh_from_points(all_pts, polygon=border, min_angle=1.0, return_report=True)

    cut_paths = []
    for j, c in enumerate(cuts):
        pl = _as_xy(c, f"cuts[{j}]", min_rows=2)
        cut_paths.append(_densified(pl, h / 4.0))  # the slit follows the polyline (see cut)
        mesh = cut(mesh, pl)

    unpinned: list[int] = []
    fitted = False
    unfitted = None
    if pin_border:
        is_b, prev, nxt = _boundary_neighbours(mesh.triangles, mesh.n_points)
        scale = float(np.ptp(mesh.points, axis=0).max())
        gap = np.linalg.norm(mesh.points[nxt] - mesh.points[prev], axis=1)
        tips = is_b & (gap <= 1e-9 * scale)
        corner = is_b & ~tips & (_border_turn(mesh.points, prev, nxt) > _MAX_PIN_TURN)
        sharp = corner.copy()  # a sharp corner and its two border neighbours
        sharp[prev[corner]] = True
        sharp[nxt[corner]] = True
        # ear tips: a border vertex in one triangle whose border turns: its two ghosts
        # squeeze the thin ear and the rest subdivided mesh inverts there (tested)
        faces_at = np.bincount(mesh.triangles.ravel(), minlength=mesh.n_points)
        sharp |= (faces_at == 1) & (_border_turn(mesh.points, prev, nxt) > _MAX_EAR_TURN)
        sharp &= is_b & ~tips
        unpinned.extend(int(v) for v in np.flatnonzero(tips | sharp))
        pin = _pinnable_border(mesh.points, mesh.triangles, is_b & ~tips & ~sharp, prev, nxt)
        unpinned.extend(int(v) for v in np.flatnonzero(is_b & ~tips & ~sharp & ~pin))
        mesh = mesh.replace(
            interpolating=[int(v) for v in np.flatnonzero(pin)],
            tension=None,
            normal=None,
        )
    else:
        unfitted = mesh
        mesh, fitted = _fit_border(mesh)

    surface, mesh, unpinned, n_peeled, fitted = _surface_with_repairs(
        mesh, levels=int(levels), unpinned=unpinned, unfitted=unfitted if fitted else None
    )

    loops = [surface.rest[loop] for loop in surface.boundary_loops]
    limit_border = np.concatenate(loops) if loops else np.zeros((0, 2))
    oa, ob = _segments(kept, closed=True)
    ca, cb = _segments(cut_paths, closed=False)
    d = _distance_to_segments(limit_border, np.concatenate([oa, ca]), np.concatenate([ob, cb]))
    la, lb = _segments(loops, closed=True)
    d_back = _distance_to_segments(dense, la, lb)

    report = ImageMeshReport(
        n_points=mesh.n_points,
        n_triangles=mesh.n_triangles,
        spacing=float(h),
        n_outlines=len(kept) - n_holes,
        n_holes=n_holes,
        n_dropped_outlines=n_dropped,
        outlines=tuple(kept),
        pinned=len(mesh.interpolating),
        unpinned=unpinned,
        n_peeled=n_peeled,
        border_fitted=fitted,
        levels=int(levels),
        border_error_max=float(d.max()) if d.size else 0.0,
        border_error_mean=float(d.mean()) if d.size else 0.0,
        outline_error_max=float(d_back.max()) if d_back.size else 0.0,
        triangulation=tri_report,
        n_components=int(np.unique(_face_components(mesh.triangles, mesh.n_points)).size),
    )
    return mesh, report


# =============================================================================================
# Editing
# =============================================================================================


def remove_triangles(mesh: ControlMesh, faces: Sequence[int]) -> ControlMesh:
    """``mesh`` without the triangles ``faces``; vertices left in no triangle are removed.

    Surviving vertices and faces keep their relative order; tags and layers are carried.

    Raises:
        MeshError: a face index out of range or repeated, removing every face, or a removal
            that leaves a bowtie vertex (named, in ``mesh``'s numbering).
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
        raise MeshError(
            f"removing triangles {idx.tolist()} leaves vertex {v} joining separate fans of "
            "triangles (a bowtie); remove more triangles around it, or cut there first."
        )
    return _rebuild(
        mesh,
        mesh.points,
        tri,
        mesh.layers[keep],
        np.arange(mesh.n_points),
        context="remove_triangles",
    )


def _interior_edges(mesh: ControlMesh) -> np.ndarray:
    """``(E, 2)`` interior edges ``(lo, hi)`` (in two triangles)."""
    tail, head, _ = _side_keys(mesh.triangles, mesh.n_points)
    sel = ~_boundary_side_mask(mesh.triangles, mesh.n_points)
    a, b = tail[sel], head[sel]
    return np.unique(np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1), axis=0)


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    t = np.clip(((p - a) @ d) / max(float(d @ d), 1e-300), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * d), axis=1)


def cut_path(mesh: ControlMesh, polyline: Float[np.ndarray, "p 2"]) -> Int[np.ndarray, " k"]:
    """The path of mesh vertices that :func:`cut` cuts along ``polyline``.

    Each polyline point snaps to its nearest mesh vertex (intermediate points let you steer
    the path); consecutive snapped vertices are joined by the path of *interior* edges that
    minimises ``sum(length + distance of both ends from the segment)`` (Dijkstra), i.e. the
    edge path that stays closest to the polyline.

    Returns:
        ``(k,)`` vertex indices, ``k >= 2``, no vertex repeated (except first == last for a
        closed cut).

    Raises:
        MeshError: bad polyline, all points snapping to one vertex, no interior edge path, or
            a path that crosses itself.
    """
    mesh = _require_mesh(mesh)
    pl = _as_xy(polyline, "polyline", min_rows=2)
    pts = mesh.points
    snapped = cKDTree(pts).query(pl, k=1)[1].astype(np.int64)
    keep = np.concatenate([[True], snapped[1:] != snapped[:-1]])
    snapped = snapped[keep]
    if snapped.size < 2:
        raise MeshError(
            f"every polyline point snaps to vertex {int(snapped[0])}; a cut needs two or more "
            "distinct mesh vertices along it (make the polyline longer than one edge)."
        )
    edges = _interior_edges(mesh)
    if edges.shape[0] == 0:
        raise MeshError("the mesh has no interior edge to cut along.")
    n = mesh.n_points
    ln = np.linalg.norm(pts[edges[:, 0]] - pts[edges[:, 1]], axis=1)
    path = [int(snapped[0])]
    for s, t in zip(snapped[:-1].tolist(), snapped[1:].tolist(), strict=True):
        dist = _point_segment_distance(pts, pts[s], pts[t])
        w = ln + dist[edges[:, 0]] + dist[edges[:, 1]]
        g = csr_matrix((w, (edges[:, 0], edges[:, 1])), shape=(n, n))
        _, pred = dijkstra(g, directed=False, indices=s, return_predecessors=True)
        if pred[t] < 0:
            raise MeshError(
                f"no path of interior edges joins vertex {s} and vertex {t} (polyline near "
                f"{tuple(np.round(pts[s], 2))} -> {tuple(np.round(pts[t], 2))}); a cut must "
                "run through the inside of one connected part."
            )
        seg = [t]
        while seg[-1] != s:
            seg.append(int(pred[seg[-1]]))
        path.extend(seg[::-1][1:])
    arr = np.asarray(path, dtype=np.int64)
    body = arr[:-1] if arr[0] == arr[-1] and arr.size > 3 else arr
    vals, counts = np.unique(body, return_counts=True)
    if (counts > 1).any():
        v = int(vals[np.flatnonzero(counts > 1)[0]])
        raise MeshError(
            f"the cut path passes vertex {v} twice (the polyline doubles back or crosses "
            "itself); split it into separate cuts."
        )
    return arr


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
            t = ((ba[:, 0] - p[0]) * (bb[:, 1] - ba[:, 1]) - (ba[:, 1] - p[1]) * (bb[:, 0] - ba[:, 0])) / den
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


def _locate_face(mesh: ControlMesh, q) -> int:
    P = mesh.points
    a, b, c = P[mesh.triangles[:, 0]], P[mesh.triangles[:, 1]], P[mesh.triangles[:, 2]]

    def cr(u, w):
        return (w[:, 0] - u[:, 0]) * (q[1] - u[:, 1]) - (w[:, 1] - u[:, 1]) * (q[0] - u[:, 0])

    scale = float(np.ptp(P, axis=0).max()) or 1.0
    eps = -1e-12 * scale * scale
    hit = np.flatnonzero((cr(a, b) >= eps) & (cr(b, c) >= eps) & (cr(c, a) >= eps))
    return int(hit[0]) if hit.size else -1


def _insert_polyline(mesh: ControlMesh, pl: np.ndarray) -> tuple[ControlMesh, np.ndarray]:
    """``mesh`` with the polyline (clipped to the mesh) inserted as a path of edges whose
    vertices lie on it: its corners and border crossings become vertices, and every edge a
    segment crosses is split at the crossing. Returns the new mesh (new vertices appended in
    path order, untagged) and the path of vertex indices."""
    stations = _clip_to_mesh(mesh, pl)
    P = mesh.points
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
    edge_len = float(np.median(np.linalg.norm(P[mesh.triangles] - P[np.roll(mesh.triangles, 1, 1)], axis=2)))
    n0 = mesh.n_points
    for end, inner in ((-1, -2), (0, 1)):
        if len(path) < 3:
            break
        tip, before = path[end], path[inner]
        ring, is_open = faces.link(tip)
        if tip < n0 or is_open or before not in ring:
            continue  # only a fresh interior tip
        if np.linalg.norm(pts[tip] - pts[before]) >= _SHORT_TIP * edge_len:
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


def cut(mesh: ControlMesh, polyline: Float[np.ndarray, "p 2"]) -> ControlMesh:
    """``mesh`` with a straight slit cut along ``polyline`` (an explicit discontinuity).

    Slits are described in docs/method.md §Control mesh.

    The part of the polyline inside the mesh is inserted first: its corners and the points
    where it crosses the border become vertices (an existing vertex within ``1e-6`` of the
    mesh size is used instead), and every edge a segment crosses is split at the crossing,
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

    Raises:
        MeshError: a bad polyline, one that misses the mesh, leaves it and comes back, passes
            a vertex twice, or opens nothing (a path of one edge with both ends inside);
            ``mesh`` is left unchanged.
    """
    mesh = _require_mesh(mesh)
    pl = _as_xy(polyline, "polyline", min_rows=2)
    mesh, path = _insert_polyline(mesh, pl)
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


def _legalize(faces: _Faces, pts: np.ndarray, stack: list[tuple[int, int]], eps: float) -> None:
    """Lawson flips: flip edges ``(a, b)`` on the stack that are not locally Delaunay."""
    guard = 0
    while stack and guard < 100000:
        guard += 1
        a, b = stack.pop()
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
    mesh: ControlMesh, points: Float[np.ndarray, "p 2"], *, delaunay: bool = True
) -> ControlMesh:
    """``mesh`` with new vertices inserted into its triangles (appended, untagged).

    Each point is inserted into the triangle that contains it (split 1-to-3; a point on an edge
    splits the edge's triangles 1-to-2). With ``delaunay=True`` the edges around it are then
    flipped (Lawson) until they are locally Delaunay; flips never cross a border, a slit or a
    change of layer, so holes, slits and layers are kept. New faces inherit the layer of the
    face they split. Existing vertices keep their indices; faces may be renumbered.

    Raises:
        MeshError: a point outside every triangle, or on an existing vertex.
    """
    mesh = _require_mesh(mesh)
    new = _as_xy(points, "points", min_rows=1)
    pts = np.concatenate([mesh.points, new])
    scale = float(np.ptp(pts, axis=0).max()) or 1.0
    eps = _DEGENERATE_REL_AREA * scale * scale
    faces = _Faces(mesh.triangles, mesh.layers)
    n0 = mesh.n_points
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
            _legalize(faces, pts, stack, eps)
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
    mesh: ControlMesh, vertices: Sequence[int], positions: Float[np.ndarray, "k 2"]
) -> ControlMesh:
    """``mesh`` with ``vertices`` moved to ``positions`` (pixels); topology and tags kept.

    Raises:
        MeshError: bad indices or positions (shape, NaN), or a move that would invert or
            flatten a triangle (named, with the moved vertex).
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


def set_interpolating(
    mesh: ControlMesh, vertices: Sequence[int], *, tension=1.0, normal=0.0
) -> ControlMesh:
    """``mesh`` with ``vertices`` tagged interpolating with the given tension and normal.

    Already tagged vertices keep their place in ``interpolating`` and get the new values; new
    ones are appended in the given order.

    Args:
        tension: one positive number or one per listed vertex (default 1, the rest spread).
        normal: one angle (radians) or one per listed vertex (default 0).

    Raises:
        MeshError: bad indices or values.
    """
    mesh = _require_mesh(mesh)
    idx = _as_indices(vertices, mesh.n_points, "vertices")
    ten = _per_entry(tension, idx.size, "tension", 1.0)
    nor = _per_entry(normal, idx.size, "normal", 0.0)
    interp = list(mesh.interpolating)
    t_all, n_all = list(mesh.tension), list(mesh.normal)
    where = {v: j for j, v in enumerate(interp)}
    for v, t, a in zip(idx.tolist(), ten.tolist(), nor.tolist(), strict=True):
        if v in where:
            t_all[where[v]], n_all[where[v]] = t, a
        else:
            where[v] = len(interp)
            interp.append(v)
            t_all.append(t)
            n_all.append(a)
    return mesh.replace(interpolating=interp, tension=np.array(t_all), normal=np.array(n_all))


def unset_interpolating(mesh: ControlMesh, vertices: Sequence[int]) -> ControlMesh:
    """``mesh`` with the tags of ``vertices`` removed (the others keep order and values).

    Raises:
        MeshError: bad indices, or a listed vertex that is not interpolating.
    """
    mesh = _require_mesh(mesh)
    idx = _as_indices(vertices, mesh.n_points, "vertices")
    tagged = set(mesh.interpolating)
    for v in idx.tolist():
        if v not in tagged:
            raise MeshError(f"vertex {v} is not interpolating; nothing to unset.")
    drop = set(idx.tolist())
    keep = [j for j, v in enumerate(mesh.interpolating) if v not in drop]
    return mesh.replace(
        interpolating=[mesh.interpolating[j] for j in keep],
        tension=mesh.tension[keep],
        normal=mesh.normal[keep],
    )


def set_layers(mesh: ControlMesh, faces: Sequence[int], layer: int) -> ControlMesh:
    """``mesh`` with triangles ``faces`` on ``layer`` (higher is drawn on top).

    Raises:
        MeshError: bad face indices or a non-integer layer.
    """
    mesh = _require_mesh(mesh)
    idx = _as_indices(faces, mesh.n_triangles, "faces", what="triangle")
    if isinstance(layer, bool) or not isinstance(layer, (int, np.integer)):
        raise MeshError(f"`layer` must be an integer; got {layer!r}.")
    lay = mesh.layers.copy()
    lay[idx] = int(layer)
    return mesh.replace(layers=lay)
