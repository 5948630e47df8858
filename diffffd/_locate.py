"""Point location in a rest (texture) triangle mesh.

Which finest rest triangle holds a point is topology, not geometry: it is computed once on the
host with NumPy (float64) and is not differentiable. The barycentric coordinates it returns are
fixed weights; combining them with deformed vertex positions in JAX is what carries gradients
(see :mod:`diffffd._warp`).

Conventions (those of the whole package): points are ``(x, y)`` in pixel units, x to the right,
y down, the centre of the top-left pixel is ``(0, 0)``. Triangles are oriented so that the signed
area ``cross(b - a, c - a) = (b - a)_x (c - a)_y - (b - a)_y (c - a)_x`` is positive.

**Inside test and tie rule.** Each triangle is *closed*: a point on its edge or corner belongs
to it. The edge function of every edge is evaluated from the same canonical endpoint order
(lower vertex index first), so the two triangles of a shared edge see bit-identical values of
opposite sign and no point falls between them. A point that lies in several triangles (on a
shared edge or vertex, or where rest triangles overlap) is assigned to the **lowest triangle
index** among them.

**Outside points** are reported by ``Location.inside == False``; they are never snapped to the
nearest triangle. Their fill values are ``triangle = 0`` and ``barycentric = (0, 0, 0)``: the
weights are zero (finite, and visibly not a valid combination, whose weights sum to 1), so
forgetting the mask gives zeros rather than a plausible wrong point.

**Zero-area triangles** contain no points (their neighbours cover their edges); inverted
triangles (negative signed area) are an error.

Spatial index: a uniform grid of square cells (about one triangle per cell); each cell lists
the triangles whose bounding box meets it in increasing index order. :func:`locate_pixels`
rasterizes the triangles into the pixel grid instead (each triangle tests only the pixel
centres of its bounding box), which is what a query of all pixel centres wants.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from jaxtyping import Bool, Float, Int, Real

from diffffd._errors import DiffffdError
from diffffd._typing import AnyArray, ArrayInput

__all__ = ["Location", "locate_points", "locate_pixels", "pixel_rows"]

# Work arrays are processed in pieces of about this many (point, candidate) pairs.
_PAIRS_PER_CHUNK = 1 << 21
# locate_pixels splits bounding boxes into tiles of at most this many pixels per side.
_TILE = 64


@dataclasses.dataclass(frozen=True)
class Location:
    """Where points lie in a triangle mesh (host NumPy arrays, not differentiable).

    Attributes:
        triangle: ``(P,)`` int64 index of the triangle holding each point; ``0`` where
            ``inside`` is False (fill value, not a valid answer).
        barycentric: ``(P, 3)`` float64 weights of the triangle's three vertices (in the
            order of ``triangles[triangle]``), non-negative and summing to 1 inside;
            ``(0, 0, 0)`` where ``inside`` is False.
        inside: ``(P,)`` bool, True where the point lies in (the closure of) some triangle.

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> rest = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]])
        >>> triangles = np.array([[0, 1, 2]])
        >>> loc = diffffd.locate_points([[1.0, 2.0]], rest, triangles)
        >>> isinstance(loc, diffffd.Location), loc.triangle, loc.vertices(triangles)
        (True, array([0]), array([[0, 1, 2]]))
        >>> print(loc.barycentric @ rest)  # the weights give the point back
        [[1. 2.]]
    """

    triangle: Int[np.ndarray, " P"]
    barycentric: Float[np.ndarray, "P 3"]
    inside: Bool[np.ndarray, " P"]

    def vertices(self, triangles: Int[AnyArray, "M 3"]) -> Int[np.ndarray, "P 3"]:
        """Vertex indices ``(P, 3)`` of each point's triangle (rows of outside points: those of
        triangle 0, paired with zero weights)."""
        return np.asarray(triangles)[self.triangle]


# --- validation --------------------------------------------------------------------------------


def _check_mesh(
    rest: ArrayInput, triangles: ArrayInput
) -> tuple[Float[np.ndarray, "N 2"], Int[np.ndarray, "M 3"]]:
    rest = np.asarray(rest, dtype=np.float64)
    if rest.ndim != 2 or rest.shape[1] != 2:
        raise DiffffdError(f"`rest` must have shape (N, 2); got {rest.shape}.")
    if not np.all(np.isfinite(rest)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(rest), axis=1))[0])
        raise DiffffdError(f"`rest` vertex {bad} is not finite ({rest[bad].tolist()}).")
    tri = np.asarray(triangles)
    if tri.ndim != 2 or tri.shape[1] != 3:
        raise DiffffdError(f"`triangles` must have shape (M, 3); got {tri.shape}.")
    if tri.size and not np.issubdtype(tri.dtype, np.integer):
        raise DiffffdError(f"`triangles` must be integer indices; got dtype {tri.dtype}.")
    tri = tri.astype(np.int64)
    if tri.size and (tri.min() < 0 or tri.max() >= len(rest)):
        bad = int(np.flatnonzero((tri < 0).any(1) | (tri >= len(rest)).any(1))[0])
        raise DiffffdError(
            f"triangle {bad} = {tri[bad].tolist()} has a vertex index outside [0, {len(rest)})."
        )
    return rest, tri


def _check_points(points: ArrayInput) -> Float[np.ndarray, "P 2"]:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise DiffffdError(f"`points` must have shape (P, 2); got {pts.shape}.")
    return pts


def _check_shape(shape: object) -> tuple[int, int]:
    try:
        h, w = (int(s) for s in tuple(shape)[:2])
    except (TypeError, ValueError):
        raise DiffffdError(f"`shape` must be (H, W) or (H, W, C); got {shape!r}.") from None
    if h <= 0 or w <= 0:
        raise DiffffdError(f"`shape` must have positive height and width; got {shape!r}.")
    return h, w


# --- edge functions ----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Edges:
    """Canonical edge data of every triangle, float64.

    Edge ``k`` of triangle ``(a, b, c)`` is the directed edge ``(a, b)``, ``(b, c)``, ``(c, a)``
    for ``k = 0, 1, 2`` (opposite vertex ``c``, ``a``, ``b``). ``lo``/``hi`` are its endpoints
    by vertex index and ``s = +1`` where the triangle runs lo -> hi, else -1. The inside-positive
    edge function is ``g_k(p) = s (hi - lo) x (p - lo) = sd_x (p_y - lo_y) - sd_y (p_x - lo_x)``
    with ``sd = s (hi - lo)``: the sign flip is exact, so the two triangles of a shared edge get
    bit-identical values of opposite sign.
    """

    table: np.ndarray  # (M, 12): lo_x (3), lo_y (3), sd_x (3), sd_y (3)
    area2: np.ndarray  # (M,) twice the signed area


def _edges(rest: np.ndarray, tri: np.ndarray) -> _Edges:
    start = tri
    end = np.roll(tri, -1, axis=1)
    lo = np.minimum(start, end)
    hi = np.maximum(start, end)
    sign = np.where(start < end, 1.0, -1.0)
    lo_x, lo_y = rest[lo, 0], rest[lo, 1]
    sd_x = sign * (rest[hi, 0] - lo_x)
    sd_y = sign * (rest[hi, 1] - lo_y)
    a, b, c = rest[tri[:, 0]], rest[tri[:, 1]], rest[tri[:, 2]]
    area2 = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    if np.any(area2 < 0):
        bad = int(np.flatnonzero(area2 < 0)[0])
        raise DiffffdError(
            f"triangle {bad} = {tri[bad].tolist()} is inverted (signed area {area2[bad] / 2:.3g});"
            " rest triangles must satisfy cross(b - a, c - a) > 0 in (x, y) pixel coordinates."
        )
    return _Edges(np.concatenate([lo_x, lo_y, sd_x, sd_y], axis=1), area2)


def _edge_values(rows: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Inside-positive edge functions ``(..., 3)`` from table rows ``(..., 12)`` at points
    ``px, py`` (broadcast against ``(..., 1)``)."""
    return rows[..., 6:9] * (py - rows[..., 3:6]) - rows[..., 9:12] * (px - rows[..., 0:3])


def _barycentric(g: np.ndarray) -> np.ndarray:
    # Vertex k is opposite edge k + 1 (edges ab, bc, ca are opposite c, a, b).
    g = g[:, [1, 2, 0]]
    return g / np.sum(g, axis=1, keepdims=True)


def _first_per_group(group: np.ndarray) -> np.ndarray:
    """Mask of the first element of each run of equal values in ``group`` (sorted by group)."""
    first = np.ones(len(group), dtype=bool)
    first[1:] = group[1:] != group[:-1]
    return first


def _expand(counts: np.ndarray):
    """Yield ``(owner, local)`` for the ``sum(counts)`` items of ``counts`` ``(n,)`` in order,
    in pieces of at most ``_PAIRS_PER_CHUNK``: item ``i`` belongs to ``owner[i]`` and is its
    ``local[i]``-th item."""
    ends = np.cumsum(counts)
    total = int(ends[-1]) if len(ends) else 0
    for k0 in range(0, total, _PAIRS_PER_CHUNK):
        k = np.arange(k0, min(k0 + _PAIRS_PER_CHUNK, total), dtype=np.int64)
        owner = np.searchsorted(ends, k, side="right")
        yield owner, k - (ends[owner] - counts[owner])


def _expand_all(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    owner = np.repeat(np.arange(len(counts)), counts)
    starts = np.cumsum(counts) - counts
    return owner, np.arange(len(owner)) - starts[owner]


# --- general points: uniform grid ------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Grid:
    origin: np.ndarray  # (2,)
    cell: float
    nx: int
    ny: int
    starts: np.ndarray  # (nx * ny + 1,) CSR offsets
    tris: np.ndarray  # triangle indices, increasing within a cell


def _grid(rest: np.ndarray, tri: np.ndarray, e: _Edges) -> _Grid:
    corners = rest[tri]  # (M, 3, 2)
    lo = corners.min(axis=1)
    hi = corners.max(axis=1)
    keep = e.area2 > 0
    lo, hi, ids = lo[keep], hi[keep], np.flatnonzero(keep)
    if len(ids) == 0:
        return _Grid(np.zeros(2), 1.0, 1, 1, np.zeros(2, np.int64), np.zeros(0, np.int64))
    origin = lo.min(axis=0)
    extent = np.maximum(hi.max(axis=0) - origin, 1e-12)
    size = np.maximum(hi - lo, 0.0).max(axis=1)
    cell = max(0.5 * float(np.median(size)), 1e-12)
    # Cap the number of cells at a few per triangle (long thin meshes, outliers).
    max_cells = 4 * len(ids) + 16
    cell = max(cell, float(np.sqrt(extent[0] * extent[1] / max_cells)))
    cell = max(cell, float(max(extent) / 4096.0))
    nx = int(extent[0] // cell) + 1
    ny = int(extent[1] // cell) + 1
    c0 = np.floor((lo - origin) / cell).astype(np.int64)
    c1 = np.floor((hi - origin) / cell).astype(np.int64)
    c1[:, 0] = np.minimum(c1[:, 0], nx - 1)
    c1[:, 1] = np.minimum(c1[:, 1], ny - 1)
    wx = c1[:, 0] - c0[:, 0] + 1
    wy = c1[:, 1] - c0[:, 1] + 1
    owner, local = _expand_all(wx * wy)
    cx = c0[owner, 0] + local % wx[owner]
    cy = c0[owner, 1] + local // wx[owner]
    cells = cy * nx + cx
    order = np.argsort(cells, kind="stable")  # stable: triangle index increases within a cell
    counts = np.bincount(cells, minlength=nx * ny)
    starts = np.concatenate([[0], np.cumsum(counts)])
    return _Grid(origin, cell, nx, ny, starts, ids[owner[order]])


def locate_points(
    points: Real[AnyArray, "P 2"] | ArrayInput,
    rest: Real[AnyArray, "N 2"] | ArrayInput,
    triangles: Int[AnyArray, "M 3"] | ArrayInput,
) -> Location:
    """Find the rest triangle and barycentric coordinates of each point.

    Args:
        points: ``(P, 2)`` query points ``(x, y)`` in pixels. Non-finite points are outside.
        rest: ``(N, 2)`` rest vertex positions (texture coordinates), pixels.
        triangles: ``(M, 3)`` vertex indices with positive signed area
            (``cross(b - a, c - a) > 0``).

    Returns:
        A :class:`Location`; see the module docstring for the closed inside test, the
        lowest-index tie rule and the fill values of outside points. Host arrays, not
        differentiable.

    Raises:
        DiffffdError: bad shapes, non-finite rest positions, out-of-range indices, inverted
            triangles.

    Examples:
        >>> import numpy as np
        >>> from diffffd import locate_points
        >>> rest = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]])
        >>> loc = locate_points([[1.0, 1.0], [5.0, 5.0]], rest, np.array([[0, 1, 2]]))
        >>> loc.inside
        array([ True, False])
        >>> print(np.round(loc.barycentric, 3))  # outside points get zero weights
        [[0.5  0.25 0.25]
         [0.   0.   0.  ]]
    """
    rest, tri = _check_mesh(rest, triangles)
    pts = _check_points(points)
    n = len(pts)
    out_t = np.zeros(n, np.int64)
    out_b = np.zeros((n, 3), np.float64)
    out_in = np.zeros(n, bool)
    if n == 0 or len(tri) == 0:
        return Location(out_t, out_b, out_in)
    e = _edges(rest, tri)
    grid = _grid(rest, tri, e)

    finite = np.all(np.isfinite(pts), axis=1)
    rel = np.where(finite[:, None], (pts - grid.origin) / grid.cell, -1.0)
    cx = np.floor(rel[:, 0])
    cy = np.floor(rel[:, 1])
    # Points on the far border of the grid belong to the last cell.
    cx = np.where(cx == grid.nx, grid.nx - 1, cx)
    cy = np.where(cy == grid.ny, grid.ny - 1, cy)
    ok = finite & (cx >= 0) & (cx < grid.nx) & (cy >= 0) & (cy < grid.ny)
    query = np.flatnonzero(ok)
    cell = (cy[query] * grid.nx + cx[query]).astype(np.int64)
    start = grid.starts[cell]
    count = grid.starts[cell + 1] - start
    # Test candidate slot j of every still-unresolved point; a cell lists its triangles in
    # increasing index order, so a point's first hit is its lowest containing triangle.
    active = np.flatnonzero(count > 0)
    j = 0
    while len(active):
        t = grid.tris[start[active] + j]
        p = query[active]
        g = _edge_values(e.table[t], pts[p, :1], pts[p, 1:])
        hit = np.all(g >= 0.0, axis=1)
        out_t[p[hit]] = t[hit]
        out_b[p[hit]] = _barycentric(g[hit])
        out_in[p[hit]] = True
        j += 1
        active = active[~hit & (count[active] > j)]
    return Location(out_t, out_b, out_in)


# --- pixel centres: rasterization ------------------------------------------------------------


def locate_pixels(
    shape: tuple[int, ...],
    rest: Real[AnyArray, "N 2"] | ArrayInput,
    triangles: Int[AnyArray, "M 3"] | ArrayInput,
) -> Location:
    """Locate every pixel centre of an image of ``shape`` (``(H, W)`` or ``(H, W, C)``).

    Equivalent to ``locate_points`` on the ``H * W`` centres ``(x, y) = (j, i)`` in row-major
    order (pixel ``(i, j)`` is entry ``i * W + j``), with the same inside test, tie rule and
    fill values, but rasterizes the triangles into the pixel grid instead of querying a grid.

    Returns:
        A :class:`Location` with ``P = H * W`` entries.

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> rest = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]])
        >>> loc = diffffd.locate_pixels((4, 4), rest, np.array([[0, 1, 2]]))
        >>> loc.inside.reshape(4, 4).astype(int)  # pixel centres x + y <= 3
        array([[1, 1, 1, 1],
               [1, 1, 1, 0],
               [1, 1, 0, 0],
               [1, 0, 0, 0]])
    """
    h, w = _check_shape(shape)
    rest, tri = _check_mesh(rest, triangles)
    n = h * w
    out_t = np.zeros(n, np.int64)
    out_b = np.zeros((n, 3), np.float64)
    out_in = np.zeros(n, bool)
    if len(tri) == 0:
        return Location(out_t, out_b, out_in)
    e = _edges(rest, tri)
    corners = rest[tri]
    x0 = np.clip(np.ceil(corners[..., 0].min(1)), 0, w).astype(np.int64)
    x1 = np.clip(np.floor(corners[..., 0].max(1)), -1, w - 1).astype(np.int64)
    y0 = np.clip(np.ceil(corners[..., 1].min(1)), 0, h).astype(np.int64)
    y1 = np.clip(np.floor(corners[..., 1].max(1)), -1, h - 1).astype(np.int64)
    bw = np.maximum(x1 - x0 + 1, 0)
    bh = np.maximum(y1 - y0 + 1, 0)
    bw[e.area2 <= 0] = 0

    # Split bounding boxes into tiles of at most _TILE x _TILE pixels, group the tiles by
    # size class (powers of two per axis) and test each class as one broadcast array.
    ntx = -(-bw // _TILE)
    nty = -(-bh // _TILE)
    rec_t, local = _expand_all(ntx * nty)
    ti = local % ntx[rec_t]
    tj = local // ntx[rec_t]
    rx0 = x0[rec_t] + _TILE * ti
    ry0 = y0[rec_t] + _TILE * tj
    rw = np.minimum(_TILE, bw[rec_t] - _TILE * ti)
    rh = np.minimum(_TILE, bh[rec_t] - _TILE * tj)
    sizes = 2 ** np.arange(int(np.log2(_TILE)) + 1)
    kx = np.searchsorted(sizes, rw)
    ky = np.searchsorted(sizes, rh)
    size_class = kx * len(sizes) + ky
    order = np.argsort(size_class, kind="stable")
    class_ends = np.cumsum(np.bincount(size_class, minlength=len(sizes) ** 2))

    owner_pix = np.full(n, len(tri), np.int64)  # lowest containing triangle, M = none
    start = 0
    for cls, end in enumerate(class_ends):
        if end == start:
            continue
        tx, ty = int(sizes[cls // len(sizes)]), int(sizes[cls % len(sizes)])
        ax = np.arange(tx)[None, None, :]
        ay = np.arange(ty)[None, :, None]
        step = max(1, _PAIRS_PER_CHUNK // (tx * ty))
        for lo in range(start, end, step):
            r = order[lo : min(lo + step, end)]
            t = rec_t[r]
            rows = e.table[t][:, None, None, :]  # (m, 1, 1, 12)
            px = rx0[r, None, None] + ax  # (m, 1, tx)
            py = ry0[r, None, None] + ay  # (m, ty, 1)
            hit = (ax < rw[r, None, None]) & (ay < rh[r, None, None])
            for k in range(3):  # the expression of _edge_values, one edge at a time
                dy = py - rows[..., 3 + k]
                dx = px - rows[..., k]
                hit &= rows[..., 6 + k] * dy - rows[..., 9 + k] * dx >= 0.0
            pix = np.broadcast_to(py * w + px, hit.shape)[hit]
            np.minimum.at(owner_pix, pix, np.broadcast_to(t[:, None, None], hit.shape)[hit])
        start = end

    pix = np.flatnonzero(owner_pix < len(tri))
    t = owner_pix[pix]
    g = _edge_values(e.table[t], (pix % w).astype(np.float64)[:, None], (pix // w)[:, None] * 1.0)
    out_t[pix] = t
    out_b[pix] = _barycentric(g)
    out_in[pix] = True
    return Location(out_t, out_b, out_in)


def pixel_rows(
    rest: Real[AnyArray, "N 2"] | ArrayInput,
    triangles: Int[AnyArray, "M 3"] | ArrayInput,
    shape: tuple[int, ...],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pixel centres of an image of ``shape`` that lie in the rest mesh, host NumPy:
    ``pixels (P,)`` flat indices, ``vertices (P, 3)`` the finest vertices of the triangle
    each lies in (int64), ``weights (P, 3)`` its barycentric coordinates (float64) (the rows of
    :class:`diffffd.PullWarp`).

    Examples:
        >>> pix, vertices, weights = pixel_rows([[0, 0], [3, 0], [0, 3]], [[0, 1, 2]], (4, 4))
        >>> pix.tolist(), bool(np.allclose(weights.sum(axis=1), 1.0))
        ([0, 1, 2, 3, 4, 5, 6, 8, 9, 12], True)
    """
    loc = locate_pixels(shape, np.asarray(rest), np.asarray(triangles))
    pix = np.flatnonzero(loc.inside)
    tri = np.asarray(triangles, dtype=np.int64)
    return pix, tri[loc.triangle[pix]], np.asarray(loc.barycentric[pix], np.float64)
