"""Building a control mesh from an image's outline: :func:`mesh_from_image`, its
:class:`OutlineOptions`, :func:`object_mask` and the :class:`ImageMeshReport`."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from diffffd._authoring._shared import (
    _DEGENERATE_REL_AREA,
    _MAX_EAR_TURN,
    _MAX_PIN_TURN,
    _MAX_REPAIRS,
    _SAMPLE_MIN_SPACING,
    _SAMPLE_TURN,
    _SAMPLE_WINDOW,
    _as_xy,
    _boundary_loops_of,
    _boundary_neighbours,
    _boundary_side_mask,
    _fan_labels,
    _polygon_area,
    _rebuild,
    _split_by_labels,
)
from diffffd._authoring.editing import _insert_polyline, cut
from diffffd._authoring.points import (
    Cleanup,
    TriangulationReport,
    _inside_mask,
    _inside_polygons,
    mesh_from_points,
)
from diffffd._deprecate import settings_keywords
from diffffd._errors import GhostError, ImageError, MeshError
from diffffd._mesh import ControlMesh, _face_components, signed_areas

__all__ = ["ImageMeshReport", "OutlineOptions", "mesh_from_image", "object_mask"]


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
        n_dropped_outlines: outlines dropped because they enclose less than ``outline.min_area``.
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
                "the border; raise n_points or smooth the mask more "
                "(outline=OutlineOptions(smooth=...)).",
                triangle=f,
            )
        mesh, flags = _peel_face(mesh, f, flags)
        n_peeled += 1
    raise MeshError(
        f"could not build a surface without inverted rest triangles after {_MAX_REPAIRS} "
        "repairs; raise n_points, smooth the mask more (outline=OutlineOptions(smooth=...)), "
        "or use pin_border=False."
    )


def _finite_at_least_zero(x) -> bool:
    return (
        isinstance(x, (int, float, np.integer, np.floating))
        and not isinstance(x, bool)
        and math.isfinite(x)
        and x >= 0
    )


@dataclass(frozen=True, kw_only=True)
class OutlineOptions:
    """How :func:`mesh_from_image` finds the object's outline and keeps interior points off it.

    Attributes:
        threshold: threshold on alpha or gray level (see :func:`object_mask`); ``None``: 0.5
            on alpha, Otsu's threshold on gray levels.
        dark: the object is darker than the background (gray and colour images).
        smooth: Gaussian smoothing of the mask (pixels, 0 for none) before contouring;
            ``None``: ``max(1, spacing / 10)``.
        min_area: smallest outline area kept (square pixels), smaller outlines (specks,
            pinholes) are dropped; ``None``: ``spacing**2 / 2``.
        margin: keep-away distance (pixels) of interior points from the outline; ``None``:
            ``0.6 * spacing``.

    Raises:
        ImageError: a threshold that is not a finite number.
        MeshError: another value outside its range (the message names the field).

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> yy, xx = np.mgrid[:40, :40]
        >>> dark_disk = np.where((xx - 20) ** 2 + (yy - 20) ** 2 < 15**2, 0.1, 0.9)
        >>> outline = diffffd.OutlineOptions(dark=True, smooth=1.0)
        >>> mesh, report = diffffd.mesh_from_image(dark_disk, n_points=30, outline=outline)
        >>> report.n_outlines, report.n_holes
        (1, 0)
        >>> try:
        ...     diffffd.OutlineOptions(smooth=-1)
        ... except diffffd.MeshError as e:
        ...     print(e)
        `smooth` must be a finite number of pixels >= 0 or None; got -1.
    """

    threshold: float | int | None = None
    dark: bool = False
    smooth: float | int | None = None
    min_area: float | int | None = None
    margin: float | int | None = None

    def __post_init__(self):
        t = self.threshold
        if t is not None and not (
            isinstance(t, (int, float, np.integer, np.floating))
            and not isinstance(t, bool)
            and math.isfinite(t)
        ):
            raise ImageError(f"`threshold` must be a finite number; got {t!r}.")
        if not isinstance(self.dark, (bool, np.bool_)):
            raise MeshError(
                f"`dark` must be True (a dark object on a light background) or False; got "
                f"{self.dark!r}."
            )
        if self.smooth is not None and not _finite_at_least_zero(self.smooth):
            raise MeshError(
                f"`smooth` must be a finite number of pixels >= 0 or None; got {self.smooth!r}."
            )
        if self.margin is not None and not _finite_at_least_zero(self.margin):
            raise MeshError(
                f"`margin` must be a finite number of pixels >= 0 or None; got {self.margin!r}."
            )
        if self.min_area is not None and not _finite_at_least_zero(self.min_area):
            raise MeshError(
                f"`min_area` must be a finite area in px^2 >= 0 or None; got {self.min_area!r}."
            )
        for name in ("threshold", "smooth", "min_area", "margin"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, float(getattr(self, name)))
        object.__setattr__(self, "dark", bool(self.dark))


@settings_keywords("outline", OutlineOptions)
def mesh_from_image(
    image_or_mask,
    *,
    n_points: int = 500,
    pin_border: bool = True,
    outline: OutlineOptions | None = None,
    cuts: Sequence = (),
    levels: int = 3,
    seed: int = 0,
) -> tuple[ControlMesh, ImageMeshReport]:
    """A control mesh covering the object in an image, and a report on its border.

    Steps:

    1. The object mask (:func:`object_mask`: alpha, boolean mask, or ``outline.threshold``
       and ``outline.dark``).
    2. Its outlines, holes included: ``skimage.measure.find_contours`` at level 0.5 of the
       mask smoothed by a Gaussian of ``outline.smooth`` pixels (default ``max(1, h / 10)`` with the
       spacing ``h`` of step 3, so details far below the spacing, e.g. 1-pixel gaps, do not
       become slots the mesh cannot follow; sub-pixel, closed; the image is padded
       so objects touching the image edge are closed along it). Outlines enclosing less than
       ``outline.min_area`` square pixels (specks, pinholes) are dropped.
    3. A spacing ``h`` so that border samples plus interior points number about ``n_points``;
       each outline is resampled at arc-length spacing ``h``; interior points lie on a
       jittered hexagonal lattice of spacing ``h`` inside the mask, at least
       ``outline.margin`` pixels from the outline (default ``0.6 h``); a part of the mask that
       holds no lattice point (smaller than the spacing) gets its deepest pixel instead.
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
        pin_border: tag the border interpolating (default) or fit it (see step 5).
        outline: the :class:`OutlineOptions` (``threshold``, ``dark``, ``smooth``,
            ``min_area``, ``margin``) of steps 1-3; ``None``: ``OutlineOptions()``. Its fields
            are also accepted as keywords (``threshold=``, ``dark=``...), deprecated.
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
    outline = OutlineOptions() if outline is None else outline
    if not isinstance(outline, OutlineOptions):
        raise MeshError(
            f"`outline` must be a diffffd.OutlineOptions or None; got {type(outline).__name__}."
        )
    if isinstance(n_points, bool) or not isinstance(n_points, (int, np.integer)) or n_points < 8:
        raise MeshError(f"`n_points` must be an integer >= 8; got {n_points!r}.")
    mask = object_mask(image_or_mask, threshold=outline.threshold, dark=outline.dark)
    kept, n_dropped, n_holes, h = _outlines_and_spacing(mask, int(n_points), outline)
    border, interior, h = _control_points(kept, mask, h, int(n_points), outline.margin, seed)
    all_pts = np.concatenate(border + [interior])
    mesh, tri_report = mesh_from_points(
        all_pts, polygon=border, cleanup=Cleanup(min_angle=1.0), return_report=True
    )
    mesh, cut_paths = _cut_slits(mesh, cuts, h)

    fitted = False
    unfitted = None
    if pin_border:
        mesh, unpinned = _pin_border(mesh)
    else:
        unpinned = []
        unfitted = mesh
        mesh, fitted = _fit_border(mesh)
    surface, mesh, unpinned, n_peeled, fitted = _surface_with_repairs(
        mesh, levels=int(levels), unpinned=unpinned, unfitted=unfitted if fitted else None
    )
    d, d_back = _border_errors(surface, kept, cut_paths)

    return mesh, ImageMeshReport(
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


def _outlines_and_spacing(mask: np.ndarray, n_points: int, outline: OutlineOptions):
    """Steps 2-3 of :func:`mesh_from_image`: the outlines kept, how many were dropped, how
    many are holes, and the first estimate of the spacing."""
    smooth = outline.smooth
    contours = _closed_contours(mask, 1.0 if smooth is None else float(smooth))
    if not contours:
        raise ImageError(
            "no outline found in the mask; is the object more than a pixel wide? (Lower "
            "`smooth` for thin objects.)"
        )
    area = float(mask.sum())
    perimeter = sum(_perimeter(c) for c in contours)
    margin_factor = 0.6 if outline.margin is None else 0.0
    h = _spacing_for(n_points, area, perimeter, margin_factor)
    if smooth is None and h / 10.0 > 1.0:
        contours = _closed_contours(mask, h / 10.0) or contours
    keep_area = h * h / 2.0 if outline.min_area is None else float(outline.min_area)
    kept = [c for c in contours if abs(_polygon_area(c)) >= keep_area]
    if not kept:
        raise MeshError(
            f"every outline encloses less than {keep_area:.1f} px^2 at spacing {h:.1f} px; "
            "raise `n_points` or lower `outline=OutlineOptions(min_area=...)`."
        )
    depth = np.zeros(len(kept), dtype=np.int64)
    if len(kept) > 1:
        for i, c in enumerate(kept):
            depth[i] = sum(
                bool(_inside_polygons(c[:1], [o])[0]) for j, o in enumerate(kept) if j != i
            )
    n_holes = int((depth % 2 == 1).sum())
    return kept, len(contours) - len(kept), n_holes, h


def _control_points(kept, mask: np.ndarray, h: float, n_points: int, margin, seed: int):
    """Step 3: outline samples and interior lattice points at spacing ``h``, the spacing
    corrected a few times so that they number about ``n_points``; returns
    ``(border, interior, h)``."""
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
        return border, _with_part_centres(lattice, mask, h)

    border, interior = sample(h)
    for _ in range(4):  # corner samples do not scale with h: correct the spacing a few times
        count = sum(b.shape[0] for b in border) + interior.shape[0]
        if abs(count - n_points) <= 0.03 * n_points:
            break
        h *= math.sqrt(count / n_points)
        border, interior = sample(h)
    return border, interior, h


def _with_part_centres(lattice: np.ndarray, mask: np.ndarray, h: float) -> np.ndarray:
    """``lattice`` plus, for each part of the mask (8-connected) that holds no lattice point,
    the pixel deepest inside it (largest distance to the background) where that is at least
    ``h / 4`` inside: a part smaller than the spacing (a coin among many) otherwise gets no
    interior point, its outline samples are triangulated among themselves into ears whose tips
    cannot be pinned, and its limit border shrinks inside the outline."""
    from scipy.ndimage import distance_transform_edt, label, maximum_position

    parts, n = label(mask, structure=np.ones((3, 3), dtype=bool))
    if n == 0:
        return lattice
    held = np.zeros(n + 1, dtype=bool)
    if lattice.shape[0]:
        c = np.clip(np.rint(lattice).astype(np.int64), 0, [mask.shape[1] - 1, mask.shape[0] - 1])
        held[parts[c[:, 1], c[:, 0]]] = True
    empty = [k for k in range(1, n + 1) if not held[k]]
    if not empty:
        return lattice
    depth = distance_transform_edt(np.pad(mask, 1))[1:-1, 1:-1]
    where = maximum_position(depth, parts, empty)
    extra = [(float(x), float(y)) for y, x in where if depth[y, x] >= h / 4.0]
    if not extra:
        return lattice
    return np.concatenate([lattice.reshape(-1, 2), np.asarray(extra)])


def _cut_slits(mesh: ControlMesh, cuts: Sequence, h: float):
    """Step 4: the ``cuts`` applied with :func:`cut`; returns the mesh and each slit's path,
    densified to ``h / 4`` (border too, for the report)."""
    cut_paths = []
    for j, c in enumerate(cuts):
        pl = _as_xy(c, f"cuts[{j}]", min_rows=2)
        with_path, path = _insert_polyline(mesh, pl)  # the slit, exactly as cut makes it
        cut_paths.append(_densified(with_path.points[path], h / 4.0))
        mesh = cut(mesh, pl)
    return mesh, cut_paths


def _pin_border(mesh: ControlMesh) -> tuple[ControlMesh, list[int]]:
    """Step 5 (``pin_border=True``): every border vertex tagged interpolating except slit tips,
    sharp corners and their two neighbours, ear tips, and vertices whose ghosts could not be
    connected (:func:`_pinnable_border`); returns the mesh and the border vertices left
    unpinned."""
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
    unpinned = [int(v) for v in np.flatnonzero(tips | sharp)]
    pin = _pinnable_border(mesh.points, mesh.triangles, is_b & ~tips & ~sharp, prev, nxt)
    unpinned.extend(int(v) for v in np.flatnonzero(is_b & ~tips & ~sharp & ~pin))
    mesh = mesh.replace(
        interpolating=[int(v) for v in np.flatnonzero(pin)],
        tension=None,
        normal=None,
    )
    return mesh, unpinned


def _border_errors(surface, kept, cut_paths) -> tuple[np.ndarray, np.ndarray]:
    """Step 6: distances from the finest rest limit border to the outlines and cut paths, and
    from the outline points to the limit border."""
    loops = [surface.rest[loop] for loop in surface.boundary_loops]
    limit_border = np.concatenate(loops) if loops else np.zeros((0, 2))
    oa, ob = _segments(kept, closed=True)
    ca, cb = _segments(cut_paths, closed=False)
    d = _distance_to_segments(limit_border, np.concatenate([oa, ca]), np.concatenate([ob, cb]))
    la, lb = _segments(loops, closed=True)
    d_back = _distance_to_segments(np.concatenate(kept), la, lb)
    return d, d_back
