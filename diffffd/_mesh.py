"""The control mesh: a validated, immutable 2D triangle mesh with per-vertex tags.

Conventions (stated once for the whole package):

- Points are ``(x, y)`` in image pixel units; x grows to the right, y grows down; the
  centre of the top-left pixel is ``(0, 0)``.
- Triangles are oriented so that their signed area
  ``((b - a) x (c - a)) / 2`` is **positive** in ``(x, y)`` coordinates. With y pointing
  down this is clockwise *on screen*. A connected component given in the other
  orientation is re-oriented as a whole (reversing every face of it); a single face that
  disagrees with its component is an error, never silently repaired.
- Boundary loops run along the boundary edges in the direction of their faces, so the
  surface lies to the left of the loop in the (x right, y up) frame.

Holes, several components, limbs and slits (explicit discontinuities: boundary vertices
that are coincident, or nearly so, but distinct and share no edge) are all valid.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from jaxtyping import Float, Int, Real

from diffffd._errors import MeshError
from diffffd._typing import AnyArray, ArrayInput

__all__ = ["ControlMesh", "TENSION_MIN", "TENSION_MAX", "TENSION_RULE", "tension_ok"]

_REL_AREA_EPS = 1e-12

#: The accepted tension range (docs/file-format.md): tension divides the rest spread of the
#: ghost points, so 1e-3 already spreads them a thousand times wider than at rest; outside
#: this range a limit surface is a spike thousands of times the mesh's size, or collapses.
TENSION_MIN = 1e-3
TENSION_MAX = 1e3
TENSION_RULE = (
    f"tension must be a finite number in [{TENSION_MIN:g}, {TENSION_MAX:g}] (1 is the rest "
    "spread; larger pulls the surface tighter to the vertex)"
)


def tension_ok(tension) -> np.ndarray:
    """Elementwise: finite and within ``[TENSION_MIN, TENSION_MAX]`` (host NumPy)."""
    t = np.asarray(tension, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.isfinite(t) & (t >= TENSION_MIN) & (t <= TENSION_MAX)


def _as_points(points) -> np.ndarray:
    try:
        pts = np.array(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise MeshError(f"`points` must be a numeric array of shape (n, 2); {exc}") from None
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise MeshError(f"`points` must have shape (n, 2); got {pts.shape}.")
    if pts.shape[0] < 3:
        raise MeshError(f"`points` must hold at least 3 points; got {pts.shape[0]}.")
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise MeshError(
            f"point {i} is not finite: {tuple(pts[i])}; every coordinate must be a finite "
            "number (no NaN or inf)."
        )
    return pts


def _as_triangles(triangles, n: int) -> np.ndarray:
    tri = np.asarray(triangles)
    if tri.ndim != 2 or tri.shape[1] != 3:
        raise MeshError(f"`triangles` must have shape (m, 3); got {tri.shape}.")
    if tri.shape[0] == 0:
        raise MeshError("`triangles` is empty; a control mesh needs at least one triangle.")
    if not (np.issubdtype(tri.dtype, np.integer)):
        as_int = np.asarray(tri, dtype=np.float64)
        if not np.all(np.isfinite(as_int)) or np.any(as_int != np.round(as_int)):
            raise MeshError(f"`triangles` must hold integer vertex indices; got dtype {tri.dtype}.")
        tri = as_int
    tri = tri.astype(np.int64)
    out = (tri < 0) | (tri >= n)
    if out.any():
        f, c = (int(x) for x in np.argwhere(out)[0])
        raise MeshError(
            f"triangle {f} = {tuple(int(v) for v in tri[f])} has vertex index {int(tri[f, c])} "
            f"outside [0, {n}); indices refer to rows of `points`."
        )
    rep = (tri[:, 0] == tri[:, 1]) | (tri[:, 1] == tri[:, 2]) | (tri[:, 0] == tri[:, 2])
    if rep.any():
        f = int(np.flatnonzero(rep)[0])
        raise MeshError(
            f"triangle {f} = {tuple(int(v) for v in tri[f])} repeats a vertex index; a triangle "
            "needs three distinct vertices."
        )
    return tri


def signed_areas(
    points: Real[AnyArray, "N 2"], triangles: Int[AnyArray, "M 3"]
) -> Float[AnyArray, " M"]:
    """Signed areas ``((b - a) x (c - a)) / 2`` of ``triangles`` (positive = diffffd's orientation;
    host NumPy: one gather per coordinate, then columns)."""
    points = np.asarray(points)
    x = np.ascontiguousarray(points[:, 0])[triangles]
    y = np.ascontiguousarray(points[:, 1])[triangles]
    return 0.5 * (
        (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (y[:, 1] - y[:, 0]) * (x[:, 2] - x[:, 0])
    )


def corner_angles(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """``(m, 3)`` interior angle (degrees) at each corner ``tri[:, j]`` of each triangle."""
    p = points[tri]
    a = np.roll(p, -1, axis=1) - p  # corner j to corner j + 1
    b = np.roll(p, 1, axis=1) - p  # corner j to corner j - 1
    cross = np.abs(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0])
    dot = np.sum(a * b, axis=-1)
    return np.degrees(np.arctan2(cross, dot))


def _face_components(triangles: np.ndarray, n: int) -> np.ndarray:
    """Connected component label of each face (faces connected through shared vertices)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    m = triangles.shape[0]
    rows = np.repeat(np.arange(m), 3)
    inc = coo_matrix((np.ones(3 * m), (rows, triangles.ravel())), shape=(m, n)).tocsr()
    adj = inc @ inc.T
    _, labels = connected_components(adj, directed=False)
    return labels


def _edge_runs(triangles: np.ndarray):
    """Directed edges grouped by undirected edge: ``(directed, face_of, lo, order, start,
    counts)`` (``order`` sorts the directed edges by edge; run ``j`` starts at ``start[j]``)."""
    m = triangles.shape[0]
    directed = triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    face_of = np.repeat(np.arange(m), 3)
    lo, hi = directed.min(axis=1), directed.max(axis=1)
    key = lo * (int(triangles.max()) + 1) + hi
    order = np.argsort(key, kind="stable")
    _, start, counts = np.unique(key[order], return_index=True, return_counts=True)
    return directed, face_of, lo, order, start, counts


def _check_fins(triangles: np.ndarray) -> None:
    """Non-manifold (fin) edges, in three or more triangles. Checked before orientation, whose
    messages would otherwise blame a "flipped" triangle around the fin. Duplicate triangles
    too (one listed in the other orientation would look flipped)."""
    m = triangles.shape[0]
    _, first, inverse = np.unique(
        np.sort(triangles, axis=1), axis=0, return_index=True, return_inverse=True
    )
    dup = np.flatnonzero(first[inverse.ravel()] != np.arange(m))
    if dup.size:
        f1 = int(dup[0])
        f0 = int(first[inverse.ravel()[f1]])
        raise MeshError(f"triangles {f0} and {f1} are duplicates; remove one of them.", triangle=f1)
    directed, face_of, _, order, start, counts = _edge_runs(triangles)
    fin = np.flatnonzero(counts > 2)
    if fin.size:
        j = fin[0]
        faces = sorted(int(f) for f in face_of[order[start[j] : start[j] + counts[j]]])
        a, b = directed[order[start[j]]]
        e = (int(min(a, b)), int(max(a, b)))
        raise MeshError(
            f"non-manifold edge {e}: it is shared by {counts[j]} triangles {faces}; a Loop "
            "control mesh must be manifold (every edge in one or two triangles). Remove the "
            "extra triangles, or split them off with their own copies of the edge's vertices.",
            triangle=faces[2],
        )


def _check_edges(triangles: np.ndarray) -> None:
    """Inconsistent orientation (after component orientation; fins and duplicates are
    checked before, by :func:`_check_fins`)."""
    directed, face_of, lo, order, start, counts = _edge_runs(triangles)
    two = np.flatnonzero(counts == 2)
    i0, i1 = order[start[two]], order[start[two] + 1]
    same_dir = directed[i0, 0] == directed[i1, 0]
    if same_dir.any():
        j = int(np.flatnonzero(same_dir)[0])
        f0, f1 = int(face_of[i0[j]]), int(face_of[i1[j]])
        e = (int(directed[i0[j], 0]), int(directed[i0[j], 1]))
        t0, t1 = set(triangles[f0].tolist()), set(triangles[f1].tolist())
        if t0 == t1:
            raise MeshError(f"triangles {f0} and {f1} are duplicates; remove one of them.")
        raise MeshError(
            f"triangles {f0} and {f1} both traverse edge {e} in the same direction: they overlap "
            "(lie on the same side of the edge) or one is flipped. Fix the vertex order or remove "
            "one of them."
        )


def _one_fan_each(triangles: np.ndarray) -> bool:
    """Whether every vertex's corners form one fan: the corners ``3 f + k`` joined across each
    interior edge (the two faces' corners at each end; orientation and manifold edges checked
    before) give one connected component per vertex."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    m = triangles.shape[0]
    _, _, _, order, start, counts = _edge_runs(triangles)
    two = np.flatnonzero(counts == 2)
    i0, i1 = order[start[two]], order[start[two] + 1]  # (a, b) in one face, (b, a) in the other

    def end(i):  # the corner where directed edge i ends
        return 3 * (i // 3) + (i % 3 + 1) % 3

    a = np.concatenate([i0, end(i0)])
    b = np.concatenate([end(i1), i1])
    graph = coo_matrix((np.ones(a.size), (a, b)), shape=(3 * m, 3 * m))
    _, label = connected_components(graph, directed=False)
    corners = triangles.ravel().astype(np.int64)
    fans = np.unique(corners * (3 * m) + label).size
    return fans == np.unique(corners).size


def _check_vertex_fans(triangles: np.ndarray, n: int) -> None:
    """Each vertex's faces must form a single fan (no bowtie / pinched vertex)."""
    if _one_fan_each(triangles):
        return  # the common case, vectorised; the walk below names the offender
    # Link of vertex v in face (v, b, c): directed edge b -> c. Orientation is consistent and
    # edges are manifold, so each link vertex has in- and out-degree <= 1: the link is a union
    # of paths and cycles; one fan means exactly one path or exactly one cycle.
    centre = triangles.ravel()
    nxt = np.roll(triangles, -1, axis=1).ravel()
    prv = np.roll(triangles, -2, axis=1).ravel()
    faces_at = np.bincount(centre, minlength=n)
    # Boundary edges: directed edge whose reverse is absent.
    directed = set(
        zip(
            triangles[:, [0, 1, 2]].ravel().tolist(),
            triangles[:, [1, 2, 0]].ravel().tolist(),
            strict=False,
        )
    )
    out_boundary = np.zeros(n, dtype=np.int64)
    for a, b in directed:
        if (b, a) not in directed:
            out_boundary[a] += 1
    multi = np.flatnonzero(out_boundary > 1)
    if multi.size:
        v = int(multi[0])
        raise MeshError(
            f"vertex {v} joins {int(out_boundary[v])} separate fans of triangles (a bowtie); a "
            "Loop control mesh must be manifold. Duplicate the vertex, one copy per fan (a slit), "
            "or connect the fans."
        )
    # Walk each vertex's link from one start and check every face is reached.
    link_next: dict[tuple[int, int], int] = {}
    for v, b, c in zip(centre.tolist(), nxt.tolist(), prv.tolist(), strict=False):
        link_next[(v, b)] = c
    starts: dict[int, int] = {}
    for v, b in link_next:
        if v not in starts:
            starts[v] = b
    # Prefer the start of the open path (a link vertex with no incoming link edge).
    has_in = {(v, c) for (v, _b), c in link_next.items()}
    for v, b in link_next:
        if (v, b) not in has_in:
            starts[v] = b
    for v, b0 in starts.items():
        count, b = 0, b0
        while True:
            c = link_next.get((v, b))
            if c is None:
                break
            count += 1
            b = c
            if b == b0 or count > faces_at[v]:
                break
        if count != faces_at[v]:
            raise MeshError(
                f"vertex {v} joins separate fans of triangles (a pinched vertex); a Loop control "
                "mesh must be manifold. Duplicate the vertex, one copy per fan."
            )


@dataclass(frozen=True, eq=False)
class ControlMesh:
    """A validated, immutable triangle control mesh in the image plane.

    Args:
        points: ``(n, 2)`` control point positions ``(x, y)`` in pixels.
        triangles: ``(m, 3)`` vertex indices. A component in clockwise-in-math orientation
            (negative signed area) is re-oriented as a whole.
        interpolating: vertex indices made locally interpolating with ghost points (border or
            interior vertices, docs/method.md §Ghost points). Order matters: ``tension`` and
            ``normal`` follow it.
        tension: ``(k,)`` tension per interpolating vertex, in ``[1e-3, 1e3]`` (default 1, the
            rest spread).
        normal: ``(k,)`` angle in radians added to the frame the mesh implies (default 0).
        layers: ``(m,)`` integer layer per triangle (default 0); higher is drawn on top.

    Raises:
        MeshError: for any invalid input; the message names the offending index and the fix.

    Examples:
        A square of four triangles around a centre vertex, made locally interpolating:

        >>> from diffffd import ControlMesh
        >>> points = [[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]]
        >>> triangles = [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]
        >>> mesh = ControlMesh(points, triangles, interpolating=[4])
        >>> mesh
        ControlMesh(n_points=5, n_triangles=4, interpolating=[4])
        >>> mesh.tension, mesh.normal  # one entry per interpolating vertex
        (array([1.]), array([0.]))

        Edits return a new, validated mesh:

        >>> mesh.replace(points=mesh.points * 2).points[4]
        array([15., 15.])
    """

    points: Float[np.ndarray, "n 2"]
    triangles: Int[np.ndarray, "m 3"]
    interpolating: tuple[int, ...] = ()
    tension: Float[np.ndarray, " k"] | None = None
    normal: Float[np.ndarray, " k"] | None = None
    layers: Int[np.ndarray, " m"] | None = None
    reoriented: tuple[int, ...] = field(default=(), repr=False)

    def __init__(
        self,
        points: Real[AnyArray, "n 2"] | ArrayInput,
        triangles: Int[AnyArray, "m 3"] | ArrayInput,
        *,
        interpolating: Sequence[int | np.integer] | Int[np.ndarray, " k"] = (),
        tension: float | Real[AnyArray, " k"] | ArrayInput | None = None,
        normal: float | Real[AnyArray, " k"] | ArrayInput | None = None,
        layers: Int[AnyArray, " m"] | ArrayInput | None = None,
    ):
        pts = _as_points(points)
        n = pts.shape[0]
        tri = _as_triangles(triangles, n)
        m = tri.shape[0]

        scale = float(np.ptp(pts, axis=0).max()) or 1.0
        area = signed_areas(pts, tri)
        tiny = np.abs(area) <= _REL_AREA_EPS * scale * scale
        if tiny.any():
            f = int(np.flatnonzero(tiny)[0])
            raise MeshError(
                f"triangle {f} = {tuple(int(v) for v in tri[f])} has zero area (its vertices are "
                "collinear or coincident); remove it or move a vertex."
            )

        _check_fins(tri)
        labels = _face_components(tri, n)
        flipped_components = []
        for comp in np.unique(labels):
            faces = np.flatnonzero(labels == comp)
            pos = int((area[faces] > 0).sum())
            neg = faces.size - pos
            if pos and neg:
                minority = faces[area[faces] < 0] if neg <= pos else faces[area[faces] > 0]
                f = int(minority[0])
                a, b, c = (int(v) for v in tri[f])
                raise MeshError(
                    f"triangle {f} = ({a}, {b}, {c}) is flipped: its orientation disagrees with "
                    f"the rest of its component; list it as ({a}, {c}, {b})."
                )
            if neg:
                flipped_components.append(int(comp))
                tri[faces] = tri[faces][:, [0, 2, 1]]
        _check_edges(tri)
        _check_vertex_fans(tri, n)

        used = np.zeros(n, dtype=bool)
        used[tri.ravel()] = True
        if not used.all():
            v = int(np.flatnonzero(~used)[0])
            raise MeshError(
                f"vertex {v} is isolated (in no triangle); remove it from `points` or connect it."
            )

        interp = _as_interpolating(interpolating, n)
        k = len(interp)
        ten = _as_per_tag(tension, k, "tension", default=1.0)
        bad = ~tension_ok(ten)
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            raise MeshError(
                f"tension of interpolating vertex {interp[j]} (entry {j}) is {ten[j]}; "
                f"{TENSION_RULE}.",
                vertex=interp[j],
            )
        nor = _as_per_tag(normal, k, "normal", default=0.0)
        bad = ~np.isfinite(nor)
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            raise MeshError(
                f"normal of interpolating vertex {interp[j]} (entry {j}) is {nor[j]}; normal is "
                "a finite angle in radians."
            )
        lay = _as_layers(layers, m)

        for arr in (pts, tri, ten, nor, lay):
            arr.setflags(write=False)
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "triangles", tri)
        object.__setattr__(self, "interpolating", interp)
        object.__setattr__(self, "tension", ten)
        object.__setattr__(self, "normal", nor)
        object.__setattr__(self, "layers", lay)
        object.__setattr__(self, "reoriented", tuple(flipped_components))

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def n_triangles(self) -> int:
        return int(self.triangles.shape[0])

    def replace(self, **changes) -> ControlMesh:
        """A new validated mesh with some fields replaced (``points``, ``triangles``, ...).

        Tags are kept when the vertex set is unchanged; pass them explicitly otherwise.
        """
        kw = dict(
            points=self.points,
            triangles=self.triangles,
            interpolating=self.interpolating,
            tension=self.tension,
            normal=self.normal,
            layers=self.layers,
        )
        unknown = set(changes) - set(kw)
        if unknown:
            raise TypeError(f"ControlMesh.replace got unknown fields {sorted(unknown)}")
        kw.update(changes)
        pts = kw.pop("points")
        tri = kw.pop("triangles")
        return ControlMesh(pts, tri, **kw)

    def __repr__(self) -> str:
        return (
            f"ControlMesh(n_points={self.n_points}, n_triangles={self.n_triangles}, "
            f"interpolating={list(self.interpolating)})"
        )


def _as_interpolating(interpolating, n: int) -> tuple[int, ...]:
    arr = np.asarray(
        list(interpolating) if not isinstance(interpolating, np.ndarray) else interpolating
    )
    if arr.size == 0:
        return ()
    if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer):
        raise MeshError(
            f"`interpolating` must be a sequence of integer vertex indices; got {arr.tolist()!r}."
        )
    for j, v in enumerate(arr.tolist()):
        if not 0 <= v < n:
            raise MeshError(
                f"`interpolating` entry {j} tags vertex {v}, which does not exist (valid "
                f"indices are 0..{n - 1})."
            )
    seen: dict[int, int] = {}
    for j, v in enumerate(arr.tolist()):
        if v in seen:
            raise MeshError(
                f"`interpolating` lists vertex {v} twice (entries {seen[v]} and {j}); tag each "
                "vertex once."
            )
        seen[v] = j
    return tuple(int(v) for v in arr.tolist())


def _as_per_tag(values, k: int, name: str, *, default: float) -> np.ndarray:
    if values is None:
        return np.full(k, default, dtype=np.float64)
    try:
        arr = np.array(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise MeshError(
            f"`{name}` must be numeric with one entry per interpolating vertex."
        ) from None
    if arr.ndim == 0:
        arr = np.full(k, float(arr))
    if arr.shape != (k,):
        raise MeshError(
            f"`{name}` must have shape ({k},), one entry per interpolating vertex in the order of "
            f"`interpolating`; got {arr.shape}."
        )
    return arr


def _as_layers(layers, m: int) -> np.ndarray:
    if layers is None:
        return np.zeros(m, dtype=np.int64)
    arr = np.asarray(layers)
    if arr.shape != (m,):
        raise MeshError(
            f"`layers` must have shape ({m},), one integer per triangle; got {arr.shape}."
        )
    if not np.issubdtype(arr.dtype, np.integer):
        f = np.asarray(arr, dtype=np.float64)
        if not np.all(np.isfinite(f)) or np.any(f != np.round(f)):
            j = int(np.flatnonzero(~np.isfinite(f) | (f != np.round(f)))[0])
            raise MeshError(f"`layers` entry {j} is {arr[j]!r}; layers must be integers.")
    return np.asarray(arr, dtype=np.int64).copy()
