"""One-call image registration: :func:`register` (docs/method.md §Registration).

``register(source, target)`` makes a control mesh covering the source (a regular triangle grid
a margin beyond every image edge), estimates the motion quickly (:mod:`diffffd._fit.flow`:
OpenCV DIS when installed, else a coarse-to-fine search of this package's own), cuts slits
along the motion boundaries that estimate shows, fits the mesh to the estimate (one sparse
linear least-squares solve: the flow at every other pixel as landmarks, weighted by its
forward-backward consistency), refines photometrically (the redescending Cauchy penalty with
its scale estimated from the residuals, and the consistent part of the estimate as weak
landmarks), then inserts control points where the warped residual stays high and refits from
the current pose, within a budget. The result is an ordinary :class:`FitResult` that carries
its own (refined, possibly slit) surface: ``result.field()``, ``result.report()`` and
``result.mesh()`` need nothing else.

Grid surfaces are cached per image shape and spacing (a second call on the same shapes skips
building them); the pixel rows of each surface are cached by the image fit.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import numpy as np
import scipy.sparse as sp

from diffffd._errors import FitError
from diffffd._fit.flow import Flow, initial_flow, median5
from diffffd._fit.options import as_weight
from diffffd._fit.report import FitResult
from diffffd._mesh import ControlMesh
from diffffd._surface import Surface

__all__ = ["RegisterSettings", "register", "grid_mesh"]

INITIAL = ("auto", "dis", "search", "none")
SLIT_TRUST = 0.1  # both faces of a cut edge: the mean squared confidence near each above this


@dataclasses.dataclass(frozen=True)
class RegisterSettings:
    """The settings of :func:`register`; the defaults serve photographs and smooth pairs alike.

    Attributes:
        spacing: control point spacing (px) of the grid made when no mesh is given;
            ``"auto"``: ``clip(min(H, W) / 32, 6, 12)``.
        subdivision: Loop subdivision levels of the surface.
        initial: the fast initial estimate: ``"auto"`` (OpenCV DIS when installed, else the
            search), ``"dis"``, ``"search"`` or ``"none"`` (start at rest).
        levels: pyramid levels of the photometric refinement (``"auto"``: 1 after an initial
            estimate, else 3 with L2 on the coarse levels: graduated robustness).
        smoothness: weight of the control Laplacian in the photometric refinement.
        flow_smoothness: its weight in the fit to the initial flow.
        flow_weight: the largest weight of the consistent initial flow as landmarks in the
            refinement, used in full where the warped images still disagree (median
            absolute residual after the estimate >= 0.008: real stereo, non-Lambertian
            scenes) and not at all where they agree (<= 0.004: the photometric term is the
            better judge), linearly between (0: photometric only).
        foldover: weight of the fold-over barrier.
        max_steps: host solver steps per pyramid level and per refinement round.
        refine_rounds: rounds of residual-driven refinement (0: none).
        refine_fraction: at most this share of the control triangles is split per round.
        refine_residual: refine only where the warped images still disagree after the
            initial estimate: its median absolute residual at least this (real stereo,
            non-Lambertian scenes; below it the residual left is noise and refining it costs
            time for nothing; 0: always).
        slits: cut slits along motion boundaries of the initial estimate (made meshes only).
        slit_jump: the flow difference (px) between neighbouring control triangles that
            counts as a motion boundary.
        occlusion_weights: weight each source pixel of the photometric refinement by the
            initial flow's forward-backward confidence (``1 / (1 + e^2)``, ``e`` in px): the
            pixels that the target occludes, whose flow does not return, pull little, and the
            mesh there follows its visible neighbours.

    Examples:
        >>> RegisterSettings(refine_rounds=0).refine_rounds
        0
    """

    spacing: float | str = "auto"
    subdivision: int = 1
    initial: str = "auto"
    levels: int | str = "auto"
    smoothness: float = 1e-3
    flow_smoothness: float = 1e-3
    flow_weight: float = 1e-2
    foldover: float = 1e-3
    max_steps: int = 30
    refine_rounds: int = 1
    refine_fraction: float = 0.1
    refine_residual: float = 0.004
    slits: bool = True
    slit_jump: float = 3.0
    occlusion_weights: bool = True

    def __post_init__(self):
        if self.initial not in INITIAL:
            raise FitError(f"`initial` must be one of {INITIAL}; got {self.initial!r}.")
        if not (self.spacing == "auto" or as_weight("spacing", self.spacing) >= 2):
            raise FitError(f"`spacing` must be 'auto' or at least 2 px; got {self.spacing!r}.")
        for name in ("smoothness", "flow_smoothness", "flow_weight", "foldover", "slit_jump",
                     "refine_residual"):  # fmt: skip
            as_weight(name, getattr(self, name))
        for name, lo in (("subdivision", 0), ("max_steps", 1), ("refine_rounds", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise FitError(f"`{name}` must be an integer >= {lo}; got {v!r}.")
        lv = self.levels
        if lv != "auto" and (isinstance(lv, bool) or not isinstance(lv, (int, np.integer))
                             or lv < 1):  # fmt: skip
            raise FitError(f"`levels` must be 'auto' or a positive integer; got {lv!r}.")
        if not 0 < float(self.refine_fraction) <= 1:
            raise FitError(f"`refine_fraction` must be in (0, 1]; got {self.refine_fraction!r}.")


# --- the mesh ---------------------------------------------------------------------------------


def _auto_spacing(shape) -> float:
    return float(np.clip(min(shape) / 32.0, 6.0, 12.0))


def grid_mesh(shape: tuple[int, int], spacing: float) -> ControlMesh:
    """A regular triangle grid covering an ``(H, W)`` image and a margin beyond each edge
    (alternating diagonals): ``margin = min(spacing, max(2, min(H, W) / 8))`` px, so that on
    small pictures most of the mesh still lies over the image; the points are spread evenly
    over ``[-margin, W - 1 + margin]`` (and likewise in y), at most ``spacing`` apart.

    Examples:
        >>> grid_mesh((20, 30), 10.0).n_points
        20
    """
    h, w = int(shape[0]), int(shape[1])
    margin = min(float(spacing), max(2.0, min(h, w) / 8.0))
    nx = int(np.ceil((w - 1 + 2 * margin) / spacing)) + 1
    ny = int(np.ceil((h - 1 + 2 * margin) / spacing)) + 1
    xs = np.linspace(-margin, w - 1 + margin, nx)
    ys = np.linspace(-margin, h - 1 + margin, ny)
    gx, gy = np.meshgrid(xs, ys)
    points = np.stack([gx.ravel(), gy.ravel()], 1)
    j, i = np.mgrid[0 : ny - 1, 0 : nx - 1]
    a = (j * nx + i).ravel()
    b, c, e = a + 1, a + nx, a + nx + 1
    even = ((i + j) % 2 == 0).ravel()
    t1 = np.where(even[:, None], np.stack([a, b, e], 1), np.stack([a, b, c], 1))
    t2 = np.where(even[:, None], np.stack([a, e, c], 1), np.stack([b, e, c], 1))
    tri = np.stack([t1, t2], 1).reshape(-1, 3)
    return ControlMesh(points, tri)


@functools.lru_cache(maxsize=8)
def _grid_surface(shape: tuple[int, int], spacing: float, levels: int) -> Surface:
    """The grid surface of a shape (cached: a second call on the same shapes reuses it)."""
    return Surface(grid_mesh(shape, spacing), levels=levels)


_SURFACES: dict = {}  # (points, triangles, levels) bytes -> Surface, the latest 8


def _surface_of(mesh: ControlMesh, levels: int) -> Surface:
    """``Surface(mesh, levels=levels)``, reused when the same slit or refined mesh comes again
    (a second registration of the same shapes and motion; the image fit's pixel rows are
    cached on the surface)."""
    key = (mesh.points.tobytes(), np.asarray(mesh.triangles).tobytes(), int(levels))
    hit = _SURFACES.pop(key, None)
    if hit is None:
        hit = Surface(mesh, levels=levels)
    _SURFACES[key] = hit
    while len(_SURFACES) > 8:
        _SURFACES.pop(next(iter(_SURFACES)))
    return hit


def _edge_faces(triangles: np.ndarray):
    """``(edges (E, 2) sorted, faces (E, 2))`` of the interior edges (two faces each)."""
    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    f = np.tile(np.arange(triangles.shape[0]), 3)
    key = np.sort(e, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, f = key[order], f[order]
    same = np.all(key[1:] == key[:-1], axis=1)
    idx = np.flatnonzero(same)
    return key[idx], np.stack([f[idx], f[idx + 1]], 1)


def slit_mesh(mesh: ControlMesh, cut_edges: np.ndarray) -> tuple[ControlMesh, np.ndarray]:
    """``mesh`` cut open along interior edges ``(K, 2)``: every vertex whose faces fall into
    several fans (joined across edges that are not cut) gets one copy per further fan (a slit;
    the copies coincide). Returns ``(mesh, origin)``, ``origin[v]`` the input vertex of ``v``.

    Examples:
        >>> m = grid_mesh((10, 10), 5.0)
        >>> edges, _ = _edge_faces(m.triangles)
        >>> y = np.unique(m.points[:, 1])[1]  # the second row of grid points
        >>> row = edges[np.all(np.isclose(m.points[edges][:, :, 1], y), axis=1)]
        >>> cut, origin = slit_mesh(m, row)
        >>> cut.n_points > m.n_points, origin.shape == (cut.n_points,)
        (True, True)
    """
    tri = np.asarray(mesh.triangles)
    edges, faces = _edge_faces(tri)
    cut = np.unique(np.sort(np.asarray(cut_edges, np.int64).reshape(-1, 2), axis=1), axis=0)
    n, m = mesh.n_points, tri.shape[0]
    keep = ~_rows_in(edges, cut)
    # the corners (vertex, face) of one fan are joined across the uncut edges through the vertex
    ke, kf = edges[keep], faces[keep]
    a = np.concatenate([_corner(tri, kf[:, 0], ke[:, 0]), _corner(tri, kf[:, 0], ke[:, 1])])
    b = np.concatenate([_corner(tri, kf[:, 1], ke[:, 0]), _corner(tri, kf[:, 1], ke[:, 1])])
    graph = sp.coo_matrix((np.ones(a.size), (a, b)), shape=(3 * m, 3 * m))
    from scipy.sparse.csgraph import connected_components

    _, fan = connected_components(graph, directed=False)
    corners = tri.reshape(-1)
    # one (vertex, fan) pair per copy; the fan a vertex's first corner lies in keeps the vertex,
    # the others get new vertices in the order their first corner comes
    pair, first, back = np.unique(corners * (3 * m) + fan, return_index=True, return_inverse=True)
    owner = pair // (3 * m)
    order = np.argsort(first, kind="stable")
    seen = np.zeros(n, bool)
    new_id = np.empty(pair.size, np.int64)
    extra = []
    for q in order:  # pairs in order of their first corner
        v = int(owner[q])
        if not seen[v]:
            seen[v], new_id[q] = True, v
        else:
            new_id[q] = n + len(extra)
            extra.append(v)
    origin = np.concatenate([np.arange(n), np.asarray(extra, np.int64)])
    points = np.asarray(mesh.points)[origin]
    out = ControlMesh(points, new_id[back.reshape(-1)].reshape(-1, 3), layers=mesh.layers)
    return out, origin


def _rows_in(rows: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Whether each row ``(a, b)`` of ``rows`` is a row of ``table`` (both int, sorted pairs)."""
    if table.size == 0:
        return np.zeros(rows.shape[0], bool)
    big = int(max(rows.max(initial=0), table.max(initial=0))) + 1
    return np.isin(rows[:, 0] * big + rows[:, 1], table[:, 0] * big + table[:, 1])


def _corner(tri: np.ndarray, face: np.ndarray, vertex: np.ndarray) -> np.ndarray:
    """The corner index ``3 face + slot`` of ``vertex`` in ``face`` (arrays)."""
    return 3 * face + np.argmax(tri[face] == vertex[:, None], axis=1)


def _motion_cuts(mesh: ControlMesh, flow: Flow, jump: float) -> np.ndarray:
    """Interior edges of ``mesh`` across which the initial flow jumps by more than ``jump`` px,
    kept only in chains of at least two edges (single edges are noise).

    A face's flow is the confidence-weighted mean (weights ``c^2``, a 7 px box) of the
    median-filtered (5 px) flow about its centroid, and the face is trusted where that box's
    mean ``c^2`` exceeds ``SLIT_TRUST``: beside a motion boundary the estimate's confidence
    dips in a thin band (its window straddles both motions), so one pixel's confidence would
    leave the boundary uncut, while a face at an occluder's rim reads the confident flow
    outside the occluder and does not jump against its neighbours there."""
    from scipy.ndimage import uniform_filter

    tri = np.asarray(mesh.triangles)
    pts = np.asarray(mesh.points)
    weight = flow.confidence**2
    mass = uniform_filter(weight, 7, mode="nearest")
    f = np.stack([median5(flow.flow[..., k]) for k in range(2)], -1)
    f = np.stack([uniform_filter(weight * f[..., k], 7, mode="nearest") for k in range(2)], -1)
    f /= np.maximum(mass, 1e-12)[..., None]
    h, w = f.shape[:2]
    c = pts[tri].mean(axis=1)
    ix = np.clip(np.rint(c[:, 0]).astype(int), 0, w - 1)
    iy = np.clip(np.rint(c[:, 1]).astype(int), 0, h - 1)
    fc = f[iy, ix]
    conf = mass[iy, ix]
    edges, faces = _edge_faces(tri)
    d = np.linalg.norm(fc[faces[:, 0]] - fc[faces[:, 1]], axis=1)
    trusted = np.minimum(conf[faces[:, 0]], conf[faces[:, 1]]) > SLIT_TRUST
    sel = edges[(d > jump) & trusted]
    if sel.size == 0:
        return sel.reshape(0, 2)
    n = mesh.n_points
    adj = sp.coo_matrix((np.ones(len(sel)), (sel[:, 0], sel[:, 1])), shape=(n, n))
    from scipy.sparse.csgraph import connected_components

    _, label = connected_components(adj, directed=False)
    size = np.bincount(label[sel[:, 0]], minlength=label.max() + 1)
    return sel[size[label[sel[:, 0]]] >= 2]


def slit_without_islands(mesh: ControlMesh, cuts: np.ndarray, min_faces: int = 12):
    """:func:`slit_mesh` along ``cuts``, less the cut edges that would cut off a piece of fewer
    than ``min_faces`` control triangles (such a piece has too few pixels to be determined).
    Returns ``(mesh, cuts kept)``."""
    from diffffd._mesh import _face_components

    cuts = np.asarray(cuts, np.int64).reshape(-1, 2)
    for _ in range(4):
        if len(cuts) == 0:
            return mesh, cuts
        slit, origin = slit_mesh(mesh, cuts)
        labels = _face_components(np.asarray(slit.triangles), slit.n_points)
        size = np.bincount(labels)
        small = size[labels] < min_faces
        if not small.any():
            return slit, cuts
        island = np.zeros(mesh.n_points, bool)
        island[origin[np.asarray(slit.triangles)[small]].ravel()] = True
        cuts = cuts[~(island[cuts[:, 0]] & island[cuts[:, 1]])]
    return mesh, cuts[:0]


# --- the stages ---------------------------------------------------------------------------------


def _grey(image: np.ndarray) -> np.ndarray:
    return image[..., :3].mean(axis=2) if image.ndim == 3 else image


def _flow_landmarks(surface: Surface, flow: Flow, step: int = 2, min_confidence: float = 0.0):
    """``(source (P, 2), target (P, 2), weights (P,))``: the flow every ``step`` px, where
    the rest surface covers the pixel (not in a slit's gap)."""
    from diffffd._locate import locate_points

    h, w = flow.flow.shape[:2]
    yy, xx = np.mgrid[step // 2 : h : step, step // 2 : w : step]
    yy, xx = yy.ravel(), xx.ravel()
    src = np.stack([xx, yy], 1).astype(np.float64)
    wts = flow.confidence[yy, xx]
    inside = locate_points(src, np.asarray(surface.rest), np.asarray(surface.triangles)).inside
    keep = (wts > min_confidence) & inside
    return src[keep], (src + flow.flow[yy, xx])[keep], wts[keep]


def _fit_to_flow(surface: Surface, flow: Flow, settings: RegisterSettings) -> FitResult:
    from diffffd._fit.api import fit_landmarks

    src, tgt, wts = _flow_landmarks(surface, flow)
    return fit_landmarks(
        surface, src, tgt, weights=wts, smoothness=settings.flow_smoothness, max_steps=1
    )


def estimate_residual(source, target, flow: Flow) -> float:
    """The median absolute residual ``|target(p + f(p)) - source(p)|`` (grey) of the initial
    flow ``f``: how much the warped images still disagree after the estimate."""
    from diffffd._fit.flow import _sample

    h, w = flow.flow.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    warped = _sample(_grey(target), xx + flow.flow[..., 0], yy + flow.flow[..., 1])
    return float(np.median(np.abs(warped - _grey(source))))


def prior_weight(source, target, flow: Flow, largest: float) -> float:
    """The weight of the initial flow as landmarks: ``largest * clip((m - 0.004) / 0.004, 0,
    1)`` with ``m`` the median absolute residual ``|target(p + f(p)) - source(p)|`` (grey,
    :func:`estimate_residual`)."""
    m = estimate_residual(source, target, flow)
    return largest * float(np.clip((m - 0.004) / 0.004, 0.0, 1.0))


def _refine_rounds(source, target, flow, settings: RegisterSettings, notes: list) -> int:
    """``settings.refine_rounds``, or 0 where the warped images agree after the initial
    estimate (median residual below ``settings.refine_residual``: the residual left is noise,
    and new control points would only chase it)."""
    if flow is None or settings.refine_rounds == 0:
        return settings.refine_rounds
    m = estimate_residual(source, target, flow)
    if m >= settings.refine_residual:
        return settings.refine_rounds
    notes.append(f"no refinement: the estimate leaves a median residual {m:.4f} < "
                 f"refine_residual {settings.refine_residual:g}")  # fmt: skip
    return 0


def _photometric(surface, source, target, points0, settings, flow, levels, penalty):
    from diffffd._fit.api import fit_image

    landmarks = None
    if flow is not None and settings.flow_weight > 0:
        src, tgt, _ = _flow_landmarks(surface, flow, step=4, min_confidence=0.5)
        landmarks = (src, tgt) if len(src) else None
    return fit_image(
        surface,
        source,
        target,
        penalty=penalty,
        penalty_scale="auto" if penalty != "l2" else 0.05,
        landmarks=landmarks,
        landmark_weight=settings.flow_weight or 1e-3,
        pixel_weights=flow.confidence if flow is not None and settings.occlusion_weights else None,
        points0=points0,
        smoothness=settings.smoothness,
        foldover=settings.foldover,
        levels=levels,
        max_steps=settings.max_steps,
        progress=False,
    )


def _face_residuals(result: FitResult, source, target) -> np.ndarray:
    """Mean absolute warped residual over the source pixels of each control triangle."""
    from diffffd._fit.flow import _sample

    surface = result.surface
    field = result.field()
    h, w = source.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    d = field.source_to_target
    g_src, g_tgt = _grey(source), _grey(target)
    warped = _sample(g_tgt, xx + d[..., 0], yy + d[..., 1])
    r = np.abs(warped - g_src)
    mesh = surface.mesh
    from diffffd._locate import locate_points

    loc = locate_points(np.stack([xx.ravel(), yy.ravel()], 1), mesh.points, mesh.triangles)
    inside = loc.inside & field.source_valid.ravel()
    sums = np.bincount(loc.triangle[inside], r.ravel()[inside], minlength=mesh.n_triangles)
    count = np.bincount(loc.triangle[inside], minlength=mesh.n_triangles)
    return np.where(count > 0, sums / np.maximum(count, 1), 0.0)


def _refined(result: FitResult, residual: np.ndarray, settings: RegisterSettings):
    """``(mesh, points0)`` with a control point inserted at the centroid of every triangle
    whose residual is above ``2 x`` the median and in the top ``refine_fraction`` (the
    triangle split 1-to-3); the new
    points start at the barycentric mean of their triangle's fitted displacement. ``None``
    when no triangle qualifies."""
    mesh = result.surface.mesh
    med = float(np.median(residual[residual > 0])) if np.any(residual > 0) else 0.0
    k = max(1, int(settings.refine_fraction * mesh.n_triangles))
    tris = np.asarray(mesh.triangles)
    x = mesh.points[tris]
    e1, e2 = x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    edges2 = (np.sum((x[:, [1, 2, 0]] - x) ** 2, axis=-1)).sum(axis=1)
    quality = 4.0 * np.sqrt(3.0) * area / edges2  # 1 equilateral; splits of slivers fold
    order = np.argsort(np.where(quality > 0.5, residual, -1.0))[::-1][:k]
    pick = order[(residual[order] > 2.0 * med) & (quality[order] > 0.5)]
    if pick.size == 0 or med == 0:
        return None
    tri = tris[pick]
    centres = mesh.points[tri].mean(axis=1)
    disp = (result.points - mesh.points)[tri].mean(axis=1)
    v = mesh.n_points + np.arange(pick.size)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    split = np.concatenate([np.stack([a, b, v], 1), np.stack([b, c, v], 1), np.stack([c, a, v], 1)])
    rest = np.delete(tris, pick, axis=0)
    layers = (
        None
        if mesh.layers is None
        else np.concatenate(
            [np.delete(mesh.layers, pick), np.tile(np.asarray(mesh.layers)[pick], 3)]
        )
    )
    new = ControlMesh(
        np.concatenate([mesh.points, centres]), np.concatenate([rest, split]), layers=layers
    )
    points0 = np.concatenate([result.points, centres + disp])
    return new, points0


def _combined(result: FitResult, stages: list, notes: list, started: float) -> FitResult:
    history = []
    for name, r in stages:
        for h in r.history or ({"stage": "linear", "steps": r.steps, "cost": r.cost,
                                "message": r.message, "success": r.success},):  # fmt: skip
            history.append({**h, "stage": f"{name}: {h['stage']}"})
    history.append({"stage": "register", "steps": 0, "cost": result.cost, "success": True,
                    "message": "; ".join(notes), "seconds": time.perf_counter() - started})  # fmt: skip
    return dataclasses.replace(result, history=tuple(history))


def brightness_matched(source, target, flow: Flow):
    """``(target', gain, bias)``: ``target' = gain * target + bias`` with ``gain, bias`` the
    least-squares fit of ``source(p) ~ gain * target(p + f(p)) + bias`` over the trusted
    (``c > 0.5``) pixels of the initial flow ``f``, per channel pooled (a global brightness
    and contrast change, which the photometric term would otherwise read as motion)."""
    from diffffd._fit.flow import _sample

    h, w = flow.flow.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    keep = flow.confidence > 0.5
    if keep.sum() < 100:
        return target, 1.0, 0.0
    qx, qy = (xx + flow.flow[..., 0])[keep], (yy + flow.flow[..., 1])[keep]
    t = target if target.ndim == 3 else target[..., None]
    s_ = source if source.ndim == 3 else source[..., None]
    a = np.concatenate([_sample(t[..., c], qx, qy) for c in range(t.shape[2])])
    b = np.concatenate([s_[..., c][keep] for c in range(t.shape[2])])
    A = np.stack([a, np.ones_like(a)], 1)
    (gain, bias), *_ = np.linalg.lstsq(A, b, rcond=None)
    if not (np.isfinite(gain) and 0.2 < gain < 5.0):
        return target, 1.0, 0.0
    return gain * target + bias, float(gain), float(bias)


def _check(name: str, image) -> np.ndarray:
    from diffffd._fit.image import _as_image

    a = _as_image(name, image)
    return a[:, :, 0] if a.shape[2] == 1 else a


def register(
    source,
    target,
    *,
    mesh: ControlMesh | None = None,
    settings: RegisterSettings | None = None,
) -> FitResult:
    """Register ``source`` onto ``target`` in one call: mesh, fast estimate, fit, refinement.

    Args:
        source, target: float images ``(H, W)`` or ``(H, W, C)`` in [0, 1] of one size.
        mesh: the control mesh (rest pose in source pixels); ``None``: a grid covering the
            source (``settings.spacing``), cut along motion boundaries (``settings.slits``)
            and refined where the residual stays high.
        settings: :class:`RegisterSettings` (default ``RegisterSettings()``).

    Returns:
        A :class:`FitResult` whose ``surface`` is the fitted (refined, possibly slit) surface:
        ``result.field()`` is the dense displacement, ``result.mesh()`` the fitted mesh;
        ``history`` lists every stage, the last entry names the initial estimate used.

    Raises:
        FitError: bad images or settings; ``initial="dis"`` without OpenCV.

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> yy, xx = np.mgrid[0:48, 0:48]
        >>> source = 0.5 + 0.4 * np.sin(xx / 3.0) * np.cos(yy / 4.0)
        >>> target = 0.5 + 0.4 * np.sin((xx - 1.5) / 3.0) * np.cos(yy / 4.0)  # 1.5 px right
        >>> r = diffffd.register(source, target)
        >>> r.success, round(float(np.median(r.field().source_to_target[..., 0])), 1)
        (True, 1.5)
    """
    started = time.perf_counter()
    settings = RegisterSettings() if settings is None else settings
    if not isinstance(settings, RegisterSettings):
        raise FitError(f"`settings` must be a diffffd.RegisterSettings; got {type(settings)}.")
    src, tgt = _check("source", source), _check("target", target)
    if src.shape[:2] != tgt.shape[:2] and settings.initial != "none":
        raise FitError(
            f"register needs source and target of one size for its initial estimate; got "
            f"{src.shape[:2]} and {tgt.shape[:2]}: resize one, or pass "
            "settings=RegisterSettings(initial='none')."
        )
    notes, stages = [], []
    flow = None
    if settings.initial != "none":
        flow = initial_flow(_grey(src), _grey(tgt), settings.initial)
        notes.append(flow.note)
        tgt, gain, bias = brightness_matched(src, tgt, flow)
        if abs(gain - 1.0) > 0.02 or abs(bias) > 0.01:
            notes.append(f"target brightness matched: {gain:.3f} t + {bias:.3f}")
        if settings.flow_weight > 0:
            weight = prior_weight(src, tgt, flow, settings.flow_weight)
            settings = dataclasses.replace(settings, flow_weight=weight)
            notes.append(f"flow prior weight {weight:.3g}")
    spacing = (
        _auto_spacing(src.shape[:2]) if settings.spacing == "auto" else float(settings.spacing)
    )
    made = mesh is None
    if made:
        surface = _grid_surface(tuple(src.shape[:2]), spacing, int(settings.subdivision))
        if flow is not None and settings.slits:
            cuts = _motion_cuts(surface.mesh, flow, settings.slit_jump)
            slit, cuts = slit_without_islands(surface.mesh, cuts)
            if len(cuts):
                surface = _surface_of(slit, settings.subdivision)
                notes.append(f"{len(cuts)} slit edges along motion boundaries")
    else:
        if not isinstance(mesh, ControlMesh):
            raise FitError(f"`mesh` must be a diffffd.ControlMesh or None; got {type(mesh)}.")
        surface = Surface(mesh, levels=settings.subdivision)
    points0 = None
    if flow is not None:
        r0 = _fit_to_flow(surface, flow, settings)
        stages.append(("initial fit", r0))
        points0 = r0.points
    levels = settings.levels
    if levels == "auto":
        levels = 1 if flow is not None else 3
    if flow is None and levels > 1:  # graduated robustness: L2 coarse, robust at the finest
        coarse = _photometric(surface, src, tgt, None, settings, None, levels, "l2")
        stages.append(("coarse l2", coarse))
        points0, levels = coarse.points, 1
    result = _photometric(surface, src, tgt, points0, settings, flow, levels, "cauchy")
    stages.append(("photometric", result))
    for rnd in range(_refine_rounds(src, tgt, flow, settings, notes) if made else 0):
        out = _refined(result, _face_residuals(result, src, tgt), settings)
        if out is None:
            break
        new_mesh, p0 = out
        added = new_mesh.n_points - result.points.shape[0]
        surface = _surface_of(new_mesh, settings.subdivision)
        if surface.rest_folds:
            notes.append(f"refine {rnd + 1}: stopped (the refined rest surface folds)")
            break
        result = _photometric(surface, src, tgt, p0, settings, flow, 1, "cauchy")
        stages.append((f"refine {rnd + 1}", result))
        notes.append(f"refine {rnd + 1}: +{added} control points")
    return _combined(result, stages, notes, started)
