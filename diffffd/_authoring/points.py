"""Building a control mesh from points: :func:`mesh_from_points` (Delaunay, region, slivers,
rest folds, bowties), its :class:`Cleanup` settings and its :class:`TriangulationReport`."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from jaxtyping import Bool, Int, Real
from scipy.spatial import Delaunay, QhullError

from diffffd._authoring._shared import (
    _DEGENERATE_REL_AREA,
    _MAX_FOLD_PEELS,
    _as_indices,
    _as_xy,
    _boundary_side_mask,
    _fan_labels,
    _min_angles,
    _multi_fan_vertices,
    _per_entry,
    _split_by_labels,
)
from diffffd._deprecate import settings_keywords
from diffffd._errors import MeshError
from diffffd._mesh import ControlMesh, corner_angles, signed_areas
from diffffd._typing import AnyArray, ArrayInput

__all__ = ["Cleanup", "TriangulationReport", "mesh_from_points"]

_BOWTIE_MODES = ("split", "raise")


class _NotOnePolygon(Exception):
    """Control flow of :func:`_polygon_list`: the input is not one ``(p, 2)`` array."""


def _is_real(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)


@dataclass(frozen=True, kw_only=True)
class Cleanup:
    """How :func:`mesh_from_points` cleans up its Delaunay triangulation (its steps 4-6).

    Attributes:
        min_angle: border sliver threshold in degrees, in ``[0, 60)``: a border triangle whose
            smallest angle is below it is peeled (0 disables peeling slivers).
        max_cap_angle: border cap threshold in degrees, in ``(90, 180]``: a border triangle
            whose angle opposite a border side is at least this is peeled (180 disables).
        bowtie: what to do with a vertex that joins separate fans of triangles: ``"split"``
            it into one copy per fan (default), or ``"raise"`` a :class:`MeshError`.
        check_folds: peel border triangles where the untagged rest surface folds (default).
        fold_levels: deepest subdivision level checked for folds, an integer in ``[1, 6]``.

    Raises:
        MeshError: a value outside its range (the message names the field).

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> pts = np.random.default_rng(0).uniform(0, 100, (30, 2))
        >>> raw = diffffd.Cleanup(min_angle=0, max_cap_angle=180, check_folds=False)
        >>> raw
        Cleanup(min_angle=0.0, max_cap_angle=180.0, bowtie='split', check_folds=False,
                fold_levels=3)
        >>> mesh = diffffd.mesh_from_points(pts, cleanup=raw)  # the bare Delaunay triangles
        >>> mesh.n_triangles >= diffffd.mesh_from_points(pts).n_triangles
        True
        >>> try:
        ...     diffffd.Cleanup(bowtie="merge")
        ... except diffffd.MeshError as e:
        ...     print(e)
        `bowtie` must be 'split' or 'raise'; got 'merge'.
    """

    min_angle: float | int = 1.0
    max_cap_angle: float | int = 150.0
    bowtie: str = "split"
    check_folds: bool = True
    fold_levels: int = 3

    def __post_init__(self):
        if not (_is_real(self.min_angle) and 0 <= self.min_angle < 60):
            raise MeshError(
                f"`min_angle` must be a number of degrees in [0, 60); got {self.min_angle!r}."
            )
        if not (_is_real(self.max_cap_angle) and 90 < self.max_cap_angle <= 180):
            raise MeshError(
                "`max_cap_angle` must be a number of degrees in (90, 180]; got "
                f"{self.max_cap_angle!r}."
            )
        if self.bowtie not in _BOWTIE_MODES:
            raise MeshError(f"`bowtie` must be 'split' or 'raise'; got {self.bowtie!r}.")
        if not isinstance(self.check_folds, (bool, np.bool_)):
            raise MeshError(f"`check_folds` must be True or False; got {self.check_folds!r}.")
        lv = self.fold_levels
        if isinstance(lv, bool) or not isinstance(lv, (int, np.integer)) or not 1 <= lv <= 6:
            raise MeshError(f"`fold_levels` must be an integer in [1, 6]; got {lv!r}.")
        object.__setattr__(self, "min_angle", float(self.min_angle))
        object.__setattr__(self, "max_cap_angle", float(self.max_cap_angle))
        object.__setattr__(self, "check_folds", bool(self.check_folds))
        object.__setattr__(self, "fold_levels", int(lv))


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
        n_caps: border caps dropped (peeled): border triangles whose angle opposite a border
            side is at least ``max_cap_angle``.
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
    n_caps: int = 0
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
            ("border cap", self.n_caps),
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
            raise _NotOnePolygon
    except (TypeError, ValueError, _NotOnePolygon):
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


@settings_keywords("cleanup", Cleanup)
def mesh_from_points(
    points: Real[AnyArray, "p 2"] | ArrayInput,
    *,
    polygon=None,
    mask: Bool[AnyArray, "H W"] | ArrayInput | None = None,
    interpolating: Sequence[int] = (),
    tension=None,
    normal=None,
    cleanup: Cleanup | None = None,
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
    4. Border slivers: triangles on the border whose smallest angle is below
       ``cleanup.min_angle`` degrees are peeled off, repeatedly (interior thin triangles are
       kept: dropping them would punch holes); so are border *caps*, whose angle opposite a
       border side is at least ``cleanup.max_cap_angle`` degrees (a vertex just inside a
       nearly straight border: its
       ghosts cannot be placed without folding the rest surface, so it could not be tagged;
       peeling the cap puts it on the border, where it can).
    5. Bowtie vertices (one vertex joining separate fans of triangles, e.g. two limbs touching
       at a corner) are split into one copy per fan (``bowtie="split"``, the copies coincide
       in the rest pose: a slit) or reported as a :class:`MeshError` (``bowtie="raise"``;
       ``cleanup.bowtie``).
    6. Rest folds (the real test, invariant rest-pose; ``cleanup.check_folds``): the untagged
       rest surface is subdivided (levels 1 to ``cleanup.fold_levels``, level meshes and limit
       positions); a border triangle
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
        cleanup: the :class:`Cleanup` of steps 4-6 (sliver and cap angles, bowties, rest
            folds); ``None``: ``Cleanup()``. Its fields are also accepted as keywords
            (``min_angle=``, ``max_cap_angle=``, ``bowtie=``, ``check_folds=``,
            ``fold_levels=``), deprecated.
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
    cleanup = Cleanup() if cleanup is None else cleanup
    if not isinstance(cleanup, Cleanup):
        raise MeshError(
            f"`cleanup` must be a diffffd.Cleanup or None; got {type(cleanup).__name__}."
        )
    pts = _as_xy(points, "points", min_rows=3)
    p = pts.shape[0]
    tags = _as_indices(interpolating, p, "interpolating", allow_empty=True)
    ten = _per_entry(tension, tags.size, "tension", 1.0)
    nor = _per_entry(normal, tags.size, "normal", 0.0)

    tri, n_degenerate = _delaunay(pts)
    tri, n_outside = _in_region(pts, tri, polygon, mask)
    tri, n_slivers, n_caps = _peel_thin_border(pts, tri, cleanup)
    if tri.shape[0] == 0:
        raise MeshError(
            "no triangle is left: the triangulation has no triangle inside `polygon`/`mask` "
            "(check that the region covers the points and that (x, y) is not swapped)."
        )
    tri, source, multi, folded = _split_and_peel_folds(pts, tri, cleanup)

    new_tags, new_ten, new_nor, dropped_tags = _carried_tags(source, tags, ten, nor)
    mesh = ControlMesh(
        pts[source],
        tri,
        interpolating=new_tags,
        tension=np.asarray(new_ten, dtype=np.float64),
        normal=np.asarray(new_nor, dtype=np.float64),
    )
    if not return_report:
        return mesh
    kept = np.zeros(p, dtype=bool)
    kept[source] = True
    report = TriangulationReport(
        source_index=source,
        dropped_points=tuple(int(i) for i in np.flatnonzero(~kept)),
        n_degenerate=n_degenerate,
        n_outside=n_outside,
        n_slivers=n_slivers,
        n_caps=n_caps,
        split_vertices=tuple(int(v) for v in multi),
        dropped_tags=tuple(dropped_tags),
        folded=tuple(folded),
    )
    return mesh, report


def _delaunay(pts: np.ndarray) -> tuple[np.ndarray, int]:
    """Steps 1-2 of :func:`mesh_from_points`: the Delaunay triangles without the (numerically)
    zero-area ones, oriented to positive area; and how many were dropped."""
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
    return tri, int(degenerate.sum())


def _in_region(pts: np.ndarray, tri: np.ndarray, polygon, mask) -> tuple[np.ndarray, int]:
    """Step 3: the triangles whose centroid is inside ``polygon`` and ``mask`` (either may be
    ``None``), and how many were dropped."""
    if polygon is None and mask is None:
        return tri, 0
    centroids = pts[tri].mean(axis=1)
    inside = np.ones(tri.shape[0], dtype=bool)
    if polygon is not None:
        inside &= _inside_polygons(centroids, _polygon_list(polygon))
    if mask is not None:
        mk = np.asarray(mask)
        if mk.ndim != 2 or mk.dtype != bool:
            raise MeshError(f"`mask` must be a 2D boolean array; got {mk.dtype} {mk.shape}.")
        inside &= _inside_mask(centroids, mk)
    return tri[inside], int((~inside).sum())


def _peel_thin_border(
    pts: np.ndarray, tri: np.ndarray, cleanup: Cleanup
) -> tuple[np.ndarray, int, int]:
    """Step 4: border slivers and caps peeled, repeatedly; returns the triangles left and the
    number of slivers and of caps peeled."""
    p = pts.shape[0]
    n_slivers = n_caps = 0
    if not (cleanup.min_angle > 0 or cleanup.max_cap_angle < 180):
        return tri, 0, 0
    while tri.shape[0]:
        side = _boundary_side_mask(tri, p).reshape(-1, 3)
        thin = side.any(axis=1) & (_min_angles(pts, tri) < cleanup.min_angle)
        # the angle opposite side j (tri[j] -> tri[j + 1]) is at corner j + 2
        opposite = corner_angles(pts, tri)[:, [2, 0, 1]]
        cap = ~thin & (side & (opposite >= cleanup.max_cap_angle)).any(1)
        if cap.all():
            cap[:] = False  # a net of caps only (nearly collinear points): keep it
        if not (thin.any() or cap.any()):
            break
        n_slivers += int(thin.sum())
        n_caps += int(cap.sum())
        tri = tri[~(thin | cap)]
    return tri, n_slivers, n_caps


def _split_and_peel_folds(pts: np.ndarray, tri: np.ndarray, cleanup: Cleanup):
    """Steps 5-7: bowties split (or reported), folding border triangles peeled until nothing
    folds, unused points dropped.

    Returns ``(triangles, source, multi, folded)``: the triangles in the new numbering, the
    input index of each new vertex, the bowtie vertices and the peeled triangles (both in
    input indices).
    """
    p = pts.shape[0]
    folded: list[tuple[int, int, int]] = []
    for _ in range(_MAX_FOLD_PEELS):
        if tri.shape[0] == 0:
            break
        labels = _fan_labels(tri, p)
        multi = _multi_fan_vertices(tri, labels)
        if multi.size and cleanup.bowtie == "raise":
            raise MeshError(
                f"point {int(multi[0])} joins separate fans of triangles (a bowtie); move it, "
                "add points near it, or pass cleanup=Cleanup(bowtie='split') to give each fan "
                "its own copy."
            )
        split, source = _split_by_labels(tri, p, labels)
        used = np.zeros(source.size, dtype=bool)
        used[split.ravel()] = True
        remap = np.full(source.size, -1, dtype=np.int64)
        remap[used] = np.arange(int(used.sum()))
        split = remap[split]
        source = source[used]
        if not cleanup.check_folds:
            break
        peel = _fold_peel(pts[source], split, cleanup.fold_levels)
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
            f"folds ({len(folded)}); add points, or pass cleanup=Cleanup(check_folds=False)."
        )
    return split, source, multi, folded


def _carried_tags(source: np.ndarray, tags: np.ndarray, ten, nor):
    """The tags of the input points moved onto their kept copies (every copy of a split vertex
    is tagged); returns ``(tags, tension, normal, dropped_tags)``."""
    new_tags, new_ten, new_nor, dropped_tags = [], [], [], []
    for j, v in enumerate(tags.tolist()):
        copies = np.flatnonzero(source == v)
        if copies.size == 0:
            dropped_tags.append(v)
        for c in copies.tolist():
            new_tags.append(c)
            new_ten.append(ten[j])
            new_nor.append(nor[j])
    return new_tags, new_ten, new_nor, dropped_tags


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
