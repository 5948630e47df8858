"""Push render: rasterize the deformed finest mesh and texture it from the source image.

Every output pixel centre covered by a deformed finest triangle takes that triangle's
barycentric combination of its vertices' rest positions (the texture coordinates) and samples
the source image there bilinearly (:func:`diffffd._warp.sample_bilinear`). Pixel ``(i, j)`` has
its centre at ``(x, y) = (j, i)``; deformed positions are in output pixels.

**Coverage (fill rule).** A pixel centre ``p`` is in a triangle where its three edge functions
are positive. The edge function of every edge is evaluated from the edge's canonical endpoint
order (lower vertex index first) with one expression, so the two triangles of a shared edge see
bit-identical values of opposite sign. A centre exactly on an edge (value 0) is decided by a
top-left rule: it belongs to the triangle that holds the point nudged infinitesimally right
and, by far less, down, ``p + eps (1, eta)``, so a triangle owns its left edges and its
horizontal top edges. *Boundary* edges of the mesh (one face) are closed instead, so the
silhouette keeps the pixels that lie exactly on it. Hence a centre on a shared edge or at an
interior vertex is covered exactly once: no cracks, no double coverage. (Only a centre exactly
at a boundary vertex may be claimed twice; the overlap order below picks one.) The values are
bit-identical within one compiled pass; the passes for small and large triangles are separate
XLA fusions, which could round a product differently only for a centre within float rounding
of an edge through non-representable coordinates.

Folded (inverted, negative signed area) deformed triangles are drawn too, with their edge
functions negated; degenerate and non-finite triangles are not drawn.

**Overlap order.** Where triangles overlap (parts drawn over each other, fold-overs) the pixel
takes the triangle with the higher ``layer``; among equal layers, the **higher triangle index**
is on top. It is a z-buffer: an integer key ``rank + 1`` per triangle (``rank`` = position in
the order sorted by ``(layer, index)``) scatter-maxed into the pixel grid.

**Gradients.** Which triangle covers a pixel is a discrete choice (no gradient); the texture
coordinate is then recomputed differentiably as ``uv = uv_a + J (p - a)`` with the triangle's
affine map ``J`` from deformed to rest, so the render is differentiable in the deformed
positions (inside triangles) and in the source image.

**Alpha.** Colours are premultiplied by alpha internally (images without alpha are opaque),
sampled, box-filtered (antialiasing) and composited over the background, then converted back
to straight alpha for RGBA output: no dark halos. Texture samples off the source image (see
:func:`sample_bilinear`) are transparent.

**Antialiasing** (optional) is supersampling: ``k x k`` sample centres per output pixel,
rendered as above and averaged with a box filter in premultiplied space. It smooths the
silhouette (coverage is the fraction of covered samples) and the boundaries between
overlapping parts alike. It costs about ``k^2`` times a plain render.

**Implementation.** Everything per frame is one jitted JAX function. Each triangle's pixel
bounding box is cut into ``tile x tile`` blocks; one dense pass draws every triangle's first
block, and the further blocks, listed flat for all triangles, go in dense passes over the first
``capacity`` of them (planned from the rest pose) and, only as far as a pose needs, passes of a
quarter of it in a ``lax.while_loop``, so a triangle of any size is drawn; the keys are
scatter-maxed into an int32 z-buffer. Shading (texture coordinates, bilinear sampling, compositing) runs on
bands of rows for large outputs. Under ``jax.vmap`` (a batch of poses) the z-buffer is built
pose by pose (a ``lax.map``: batched scatters are slower on CPU) and the shading is batched.

**Diverged poses.** A pose whose triangles need more than about ``2**31`` pixel blocks (block
numbers are int32; only a diverged pose, triangles spread over the whole output, gets there)
renders as NaN everywhere and counts coverage -1 everywhere, at once, instead of running for
hours (writing such a frame to a film is refused, :mod:`diffffd._io.film`). It is a value, not
a runtime error check: ``equinox.error_if`` calls back into Python, and a program with a
callback gets a new persistent-cache key in every process (:mod:`diffffd._cache`), so every
process compiled its renders again.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int, Real

from diffffd._checks import checked_finite, checked_unit_range
from diffffd._errors import DiffffdError, ImageError
from diffffd._stencil import shared_buckets
from diffffd._surface import _pad_rows
from diffffd._typing import ArrayInput, LayeredRestMesh
from diffffd._warp import _check_image, sample_bilinear

__all__ = ["Renderer", "render", "render_mesh"]

# Candidate pixels per while-loop step of the large-triangle pass, and at most per piece of the
# first pass.
_CHUNK_PIXELS = 1 << 16
_FIRST_PASS_PIXELS = 1 << 22
# The fixed cost of a pixel block in candidate pixels and the stretch of the rest triangles
# the tile cost model assumes (a tile that just fits the rest triangles is a bad bet); the
# margin of the first dense pass over the rest pose's blocks (measured: bench_render_gl.py).
_BLOCK_COST = 5.0
_TILE_STRETCH = 1.1
_CAPACITY_MARGIN = 1.05
# At most this many dense passes (unrolled) before the loop takes the remaining blocks.
_DENSE_PASSES = 8
# Samples shaded at once; larger outputs are shaded in bands of rows.
_SHADE_SAMPLES = 1 << 20
# The largest output Renderer.build accepts (8192 x 8192); larger is taken for a mistake.
_MAX_OUTPUT_PIXELS = 1 << 26
# More pixel blocks than this in one pose (int32 block numbers) is a diverged pose: the render
# is NaN, the coverage -1 (no equinox error_if: its callback kept renders out of the cache).
_MAX_BLOCKS = 2.0**31 - 2.0**24


def _edge_topology(
    triangles: Int[np.ndarray, "M 3"],
) -> tuple[
    Int[np.ndarray, "M 3"],
    Int[np.ndarray, "M 3"],
    Float[np.ndarray, "M 3"],
    Bool[np.ndarray, "M 3"],
]:
    """Canonical endpoints ``lo, hi`` ``(M, 3)``, sign ``(M, 3)`` (+1 where the triangle runs
    lo -> hi) and the boundary flag ``(M, 3)`` of the directed edges ab, bc, ca."""
    start = triangles
    end = np.roll(triangles, -1, axis=1)
    lo = np.minimum(start, end)
    hi = np.maximum(start, end)
    sign = np.where(start < end, 1.0, -1.0)
    n = int(triangles.max()) + 1 if triangles.size else 1
    code = (lo * n + hi).ravel()
    _, inverse, counts = np.unique(code, return_inverse=True, return_counts=True)
    boundary = (counts[inverse] == 1).reshape(triangles.shape)
    return lo, hi, sign, boundary


def _extents(
    rest: Float[np.ndarray, "N 2"], triangles: Int[np.ndarray, "M 3"]
) -> Float[np.ndarray, "M 2"]:
    """Bounding-box width and height of every rest triangle (corner by corner: a reduction
    over the corner axis of ``rest[triangles]`` is several times slower)."""
    a, b, c = (rest[triangles[:, i]] for i in range(3))
    return np.maximum(np.maximum(a, b), c) - np.minimum(np.minimum(a, b), c)


def _blocks(extent: Float[np.ndarray, "M 2"], tile: int, stretch: float) -> Float[np.ndarray, " M"]:
    """Expected pixel blocks of side ``tile`` a triangle of box ``extent`` needs when a pose
    stretches it by ``stretch`` and places it at random on the pixel grid: a box of extent
    ``L`` holds ``floor(L) + 1`` pixel centres along an axis with probability ``frac(L)``,
    else ``floor(L)``."""
    extent = extent * stretch
    whole = np.floor(extent)
    frac = extent - whole
    per_axis = frac * np.ceil((whole + 1.0) / tile) + (1.0 - frac) * np.ceil(whole / tile)
    per_axis = np.maximum(per_axis, 1.0)
    return per_axis[:, 0] * per_axis[:, 1]


def _default_tile(extent: Float[np.ndarray, "M 2"]) -> int:
    """Block size minimising a cost model of the rasterizer on rest triangles of box
    ``extent`` (in samples): a block costs a fixed amount (its triangle's edge data,
    gathered) plus a test and a z-buffer update per candidate pixel, measured at about five
    candidates' worth."""
    best, best_cost = 2, np.inf
    for tile in (2, 4, 8, 16, 32, 64):
        cost = np.sum(_blocks(extent, tile, _TILE_STRETCH)) * (tile * tile + _BLOCK_COST)
        if cost < best_cost:
            best, best_cost = tile, cost
    return best


def _default_capacity(extent: Float[np.ndarray, "M 2"], tile: int) -> int:
    """Blocks of the rasterizer's first dense pass over the further blocks (past each
    triangle's first): those of the rest triangles of box ``extent`` (in samples), with a
    small margin (the passes after it take poses that stretch further)."""
    blocks = float(np.sum(_blocks(extent, tile, 1.0) - 1.0))
    return int(min(np.ceil(_CAPACITY_MARGIN * blocks) + 64, 2**30))


class Renderer(eqx.Module):
    """A push renderer for one finest mesh topology and output shape (host setup, JAX calls).

    Build once (``Renderer.build`` or ``Renderer.from_surface``), then call
    ``renderer(positions, image)`` per frame; the call is jitted, compiles once per
    ``(shapes, background, antialias)`` and can be ``jax.vmap``-ped over poses.

    Attributes:
        shape: ``(H, W)`` of the output.
        tiles: side of the rasterizer's pixel blocks for 1, 2, 3, ... samples per axis (a
            speed knob with no effect on the output).
        capacities: blocks of the rasterizer's dense pass for 1, 2, 3, ... samples per axis
            (a speed knob with no effect on the output: a pose that needs more blocks draws
            the rest in a slower loop).
        triangles, rest, key, by_key, lo, hi, sign, closed: static topology as arrays.

    Examples:
        Build once for a surface, then render poses (here: one pixel up, on white):

        >>> import numpy as np
        >>> from diffffd import ControlMesh, Renderer, Surface
        >>> points = np.array([[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]])
        >>> triangles = [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]
        >>> surface = Surface(ControlMesh(points, triangles), levels=1)
        >>> renderer = Renderer.from_surface(surface, shape=(16, 16))
        >>> image = np.linspace(0, 1, 16 * 16, dtype=np.float32).reshape(16, 16)
        >>> out = renderer(surface.evaluate(points - [0.0, 1.0]), image, background=1.0)
        >>> renderer.shape, out.shape
        ((16, 16), (16, 16))
        >>> print(round(float(out[7, 8]), 4), round(float(image[8, 8]), 4), float(out[15, 8]))
        0.5333 0.5333 1.0
    """

    shape: tuple[int, int] = eqx.field(static=True)
    tiles: tuple[int, ...] = eqx.field(static=True)
    capacities: tuple[int, ...] = eqx.field(static=True)
    triangles: Int[Array, "M 3"]
    rest: Float[Array, "N 2"]
    key: Int[Array, " M"]
    by_key: Int[Array, " M"]
    lo: Int[Array, "M 3"]
    hi: Int[Array, "M 3"]
    sign: Float[Array, "M 3"]
    closed: Bool[Array, "M 3"]

    @classmethod
    def build(
        cls,
        rest: Real[ArrayLike, "N 2"] | ArrayInput,
        triangles: Int[ArrayLike, "M 3"] | ArrayInput,
        layers: Int[ArrayLike, " M"] | ArrayInput | None = None,
        *,
        shape: tuple[int, ...],
        tile: int | None = None,
    ) -> Renderer:
        """Set up rendering of a mesh into images of ``shape`` (host NumPy work).

        Args:
            rest: ``(N, 2)`` rest finest positions = texture coordinates in source pixels.
            triangles: ``(M, 3)`` finest triangles, positive signed area at rest.
            layers: ``(M,)`` integer layer per triangle (higher on top); default all 0.
            shape: output ``(H, W)`` (or ``(H, W, C)``; C is ignored).
            tile: rasterizer block size (in samples) for every sample count; default chosen
                per sample count (1 to 4 per axis; more samples use the choice for 4) from the
                rest triangle sizes by a cost model.
        """
        rest = np.asarray(rest, dtype=np.float64)
        tri = np.asarray(triangles)
        if rest.ndim != 2 or rest.shape[1] != 2:
            raise DiffffdError(f"`rest` must have shape (N, 2); got {rest.shape}.")
        if not np.all(np.isfinite(rest)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(rest), axis=1))[0])
            raise DiffffdError(f"`rest` vertex {bad} is not finite ({rest[bad].tolist()}).")
        if tri.ndim != 2 or tri.shape[1] != 3 or (tri.size and tri.dtype.kind not in "iu"):
            raise DiffffdError(f"`triangles` must be integers of shape (M, 3); got {tri.shape}.")
        tri = tri.astype(np.int64)
        if tri.size and (tri.min() < 0 or tri.max() >= len(rest)):
            bad = int(np.flatnonzero((tri < 0).any(1) | (tri >= len(rest)).any(1))[0])
            raise DiffffdError(
                f"triangle {bad} = {tri[bad].tolist()} has a vertex index outside [0, {len(rest)})."
            )
        m = len(tri)
        if m == 0:
            raise DiffffdError("`triangles` is empty; there is nothing to render.")
        if m >= 2**31 - 1:
            raise DiffffdError(f"too many triangles ({m}); at most 2**31 - 2 can be rendered.")
        if layers is None:
            layers = np.zeros(m, np.int64)
        layers = np.asarray(layers)
        if layers.shape != (m,) or layers.dtype.kind not in "iu":
            raise DiffffdError(
                f"`layers` must be integers of shape ({m},); got {layers.dtype} {layers.shape}."
            )
        try:
            h, w = (int(s) for s in tuple(shape)[:2])
        except (TypeError, ValueError):
            raise ImageError(f"`shape` must be (H, W) or (H, W, C); got {shape!r}.") from None
        if h <= 0 or w <= 0:
            raise ImageError(f"`shape` must have positive height and width; got {shape!r}.")
        if h * w > _MAX_OUTPUT_PIXELS:
            raise ImageError(
                f"`shape` {h} x {w} is {h * w} pixels; at most {_MAX_OUTPUT_PIXELS} "
                "(8192 x 8192) can be rendered. Give a smaller output shape."
            )
        extent = _extents(rest, tri)
        if tile is None:
            tiles = tuple(_default_tile(extent * k) for k in range(1, 5))
        elif isinstance(tile, int | np.integer) and 1 <= tile <= 256:
            tiles = (int(tile),) * 4
        else:
            raise DiffffdError(f"`tile` must be an integer in [1, 256]; got {tile!r}.")
        capacities = tuple(_default_capacity(extent * k, t) for k, t in enumerate(tiles, 1))
        order = np.lexsort((np.arange(m), layers))  # by layer, then triangle index
        key = np.empty(m, np.int64)
        key[order] = np.arange(1, m + 1)
        lo, hi, sign, boundary = _edge_topology(tri)

        # Converted on the host and transferred (jnp.asarray with a dtype compiles one small
        # XLA conversion per array shape: a stall for every new topology).
        def dev(a, dtype):
            return jax.device_put(np.ascontiguousarray(a, dtype=dtype))

        i32, real = np.int32, jnp.dtype(jnp.result_type(float))
        return cls(
            shape=(h, w),
            tiles=tiles,
            capacities=capacities,
            triangles=dev(tri, i32),
            rest=dev(rest, real),
            key=dev(key, i32),
            by_key=dev(order, i32),
            lo=dev(lo, i32),
            hi=dev(hi, i32),
            sign=dev(sign, np.float32),
            closed=dev(boundary, bool),
        )

    @classmethod
    def from_surface(
        cls, surface: LayeredRestMesh, *, shape: tuple[int, ...], tile: int | None = None
    ) -> Renderer:
        """:meth:`build` from a ``diffffd.Surface`` (reads ``rest``, ``triangles``, ``layers``).

        Raises MeshError (naming the control triangle) if the surface's rest folds. Built once
        per surface, output ``(H, W)`` and tile (kept on the surface: a surface's rest and
        triangles never change)."""
        _check_rest(surface, "rendering")

        def build() -> Renderer:
            return cls.build(
                np.asarray(surface.rest),
                np.asarray(surface.triangles),
                np.asarray(surface.layers),
                shape=shape,
                tile=tile,
            )

        cache = getattr(surface, "__dict__", {}).setdefault("_built_renderers", {})
        try:
            key = (tuple(int(v) for v in tuple(shape)[:2]), tile)
            hash(key)
        except (TypeError, ValueError):
            return build()  # (which names the bad argument)
        if key not in cache:
            cache[key] = build()
        return cache[key]

    def __call__(
        self,
        positions: Real[ArrayLike, "N 2"] | ArrayInput,
        image: Float[ArrayLike, "Hs Ws *C"] | ArrayInput,
        *,
        background: (
            float | int | Float[ArrayLike, " C"] | Float[ArrayLike, "H W *C"] | ArrayInput | None
        ) = None,
        antialias: bool | int = False,
    ) -> Float[Array, "H W *C"]:
        """Render the mesh deformed to ``positions`` (output pixels), textured by ``image``.

        Args:
            positions: ``(N, 2)`` deformed finest positions in output pixel coordinates.
            image: source ``(Hs, Ws)`` or ``(Hs, Ws, C)``, ``C`` in {1, 2, 3, 4} (2 and 4 carry
                straight alpha in the last channel), values in [0, 1].
            background: what shows outside the object: a scalar (all channels), a ``(C,)``
                colour in the image's channel layout (straight alpha), or a backdrop image
                ``(H, W)`` / ``(H, W, C)`` of the output's shape (e.g. the source itself, so a
                deformed part is composited back into its picture). Default 0: black, or
                transparent when the image has alpha.
            antialias: ``False`` (1 sample per pixel), ``True`` (3 x 3 samples) or an integer
                ``k`` (``k x k`` samples).

        Returns:
            ``(H, W)`` or ``(H, W, C)`` image like ``image``. Differentiable in ``positions``,
            ``image`` and ``background``.
        """
        k = _samples(antialias)
        image = jnp.asarray(image)
        _check_image(image)
        image = checked_unit_range(image, "image", ImageError)
        c = 1 if image.ndim == 2 else image.shape[2]
        bg = _background(background, c, image.dtype, self.shape)
        positions = jnp.asarray(positions)
        _check_positions(self, positions)
        positions = checked_finite(
            positions,
            "positions",
            DiffffdError,
            "the deformed positions must be finite (check the pose: points, tension, normal).",
        )
        return _render_jit(self, positions, image, bg, k)

    def coverage_count(self, positions: Real[ArrayLike, "N 2"] | ArrayInput) -> Int[Array, "H W"]:
        """How many deformed triangles cover each pixel centre ``(H, W)`` (int32), by the fill
        rule of the renderer (a diagnostic: 1 everywhere inside a mesh without overlaps; -1
        everywhere for a diverged pose, see the module docstring)."""
        positions = jnp.asarray(positions)
        _check_positions(self, positions)
        h, w = self.shape
        return _count_jit(self, positions).reshape(h, w)


def _background(background, c: int, like, shape: tuple[int, int]) -> Array:
    """``(C,)`` colour, or ``(H, W, C)`` image for a backdrop picture of the output's shape."""
    # A concrete (not weakly typed) dtype, so 0.3 and None share one compiled render.
    dtype = like if jnp.issubdtype(like, jnp.floating) else jnp.result_type(float)
    bg = jnp.zeros((c,), dtype) if background is None else jnp.asarray(background, dtype)
    if bg.ndim >= 2:
        img = bg[..., None] if bg.ndim == 2 else bg
        if img.ndim != 3 or tuple(img.shape[:2]) != tuple(shape) or img.shape[2] != c:
            raise DiffffdError(
                f"a background image must have the output's shape {tuple(shape)} and the "
                f"source's {c} channel(s); got shape {tuple(bg.shape)}."
            )
        return img
    if bg.ndim == 1 and bg.shape[0] != c:
        raise DiffffdError(
            f"`background` must be a scalar, {c} values (the image's channels) or an image of "
            f"the output's shape; got shape {tuple(bg.shape)}."
        )
    return jnp.broadcast_to(bg, (c,))


def _check_positions(r: Renderer, positions: Array) -> None:
    if positions.shape != (r.rest.shape[0], 2):
        raise DiffffdError(
            f"`positions` must have shape ({r.rest.shape[0]}, 2) like the rest mesh; "
            f"got {tuple(positions.shape)}."
        )


def _samples(antialias: bool | int) -> int:
    if isinstance(antialias, bool | np.bool_):
        return 3 if antialias else 1
    if isinstance(antialias, int | np.integer) and 1 <= antialias <= 16:
        return int(antialias)
    raise DiffffdError(
        f"`antialias` must be False, True or a sample count per axis in [1, 16]; got {antialias!r}."
    )


# --- rasterization -----------------------------------------------------------------------------


def _edge_hits(sx, sy, lx, ly, own, px, py):
    """Inside test of pixel centres ``(px, py)`` for edge data broadcast against them.

    ``sx, sy, lx, ly, own``: per edge, last axis 3; ``px, py`` float, broadcast. One
    expression for every pass, so shared edges get bit-identical values.
    """
    g = sx * (py - ly) - sy * (px - lx)
    return jnp.all((g > 0) | ((g == 0) & own), axis=-1)


def _triangle_boxes(r: Renderer, pos: Array, h: int, w: int, tile: int) -> tuple:
    """Per triangle of the pose ``pos``: pixel box origin ``x0, y0`` and size ``bw, bh``
    (0 where nothing is drawn: folded to a line, off the output, not finite), its blocks per
    axis ``ntx, nty`` and the edge data ``(sx, sy, lx, ly, own)`` of :func:`_edge_hits`."""
    dtype = pos.dtype
    x, y = pos[:, 0], pos[:, 1]
    cx, cy = x[r.triangles], y[r.triangles]  # (M, 3)
    finite = jnp.all(jnp.isfinite(cx) & jnp.isfinite(cy), axis=1)
    area2 = (cx[:, 1] - cx[:, 0]) * (cy[:, 2] - cy[:, 0]) - (cy[:, 1] - cy[:, 0]) * (
        cx[:, 2] - cx[:, 0]
    )
    orient = jnp.where(finite, jnp.sign(area2), 0.0).astype(dtype)  # +1, -1 (folded), 0

    lx, ly = x[r.lo], y[r.lo]
    s = r.sign.astype(dtype) * orient[:, None]
    sx = s * (x[r.hi] - lx)
    sy = s * (y[r.hi] - ly)
    # Top-left rule on the effective directed edge (sx, sy): a centre on the edge belongs to
    # the side of p + eps (1, eta), i.e. g(p + eps d) = eps (eta sx - sy) > 0. Boundary edges
    # are closed.
    own = r.closed | (sy < 0) | ((sy == 0) & (sx > 0))

    big = float(max(h, w) + 1)
    xmin = jnp.where(finite, jnp.min(cx, axis=1), big)
    xmax = jnp.where(finite, jnp.max(cx, axis=1), -big)
    ymin = jnp.where(finite, jnp.min(cy, axis=1), big)
    ymax = jnp.where(finite, jnp.max(cy, axis=1), -big)
    x0 = jnp.clip(jnp.ceil(xmin), 0, w).astype(jnp.int32)
    x1 = jnp.clip(jnp.floor(xmax), -1, w - 1).astype(jnp.int32)
    y0 = jnp.clip(jnp.ceil(ymin), 0, h).astype(jnp.int32)
    y1 = jnp.clip(jnp.floor(ymax), -1, h - 1).astype(jnp.int32)
    bw = jnp.maximum(x1 - x0 + 1, 0)
    bh = jnp.maximum(y1 - y0 + 1, 0)
    visible = (orient != 0) & (bh > 0)
    bw = jnp.where(visible, bw, 0)
    bh = jnp.where(visible, bh, 0)
    ntx = (bw + tile - 1) // tile
    nty = (bh + tile - 1) // tile
    return x0, y0, bw, bh, ntx, nty, (sx, sy, lx, ly, own)


def _dense_segments(capacity: int, per: int) -> tuple[list[tuple[int, int]], int]:
    """The rasterizer's unrolled dense passes ``(start, size)`` over the flat block list: the
    planned ``capacity`` cut to passes of at most ``per`` blocks (at most ``_DENSE_PASSES``);
    and the blocks they cover."""
    segments, covered = [], 0
    while covered < capacity and len(segments) < _DENSE_PASSES:
        size = min(capacity - covered, per)
        segments.append((covered, size))
        covered += size
    return segments, covered


def _in_pieces(zbuf: Array, rows: tuple, per: int, draw) -> Array:
    """``draw(zbuf, rows)`` over the rows (per triangle, first axis) in pieces of at most
    ``per`` (one piece is faster than a loop; the bound keeps huge renders' temporaries small)."""
    m = rows[0].shape[0]
    if per >= m:
        return draw(zbuf, rows)
    pieces = -(-m // per)
    pad = pieces * per - m
    rows = tuple(jnp.pad(v, [(0, pad)] + [(0, 0)] * (v.ndim - 1)) for v in rows)

    def piece(i, zb):
        return draw(zb, tuple(jax.lax.dynamic_slice_in_dim(v, i * per, per) for v in rows))

    return jax.lax.fori_loop(0, pieces, piece, zbuf)


def _rasterize(
    r: Renderer,
    positions: Array,
    h: int,
    w: int,
    tile: int,
    capacity: int,
    count: bool = False,
) -> Int[Array, " HW"]:
    """Z-buffer ``(h * w,)`` int32 of the winning triangle key per pixel (0 = empty), or with
    ``count`` the number of triangles covering each pixel."""
    pos = jax.lax.stop_gradient(positions)
    dtype = pos.dtype
    m = r.triangles.shape[0]
    x0, y0, bw, bh, ntx, nty, edges = _triangle_boxes(r, pos, h, w, tile)

    ax = jnp.arange(tile, dtype=jnp.int32)
    none = h * w  # scatter index that is dropped

    def block_keys(t_key, ox, oy, rw, rh, e):
        """Keys and flat pixel indices of blocks with origins ``(ox, oy)``, shape (B, T, T)."""
        px = ox[:, None, None] + ax[None, None, :]
        py = oy[:, None, None] + ax[None, :, None]
        hit = _edge_hits(
            *(v[:, None, None, :] for v in e),
            px.astype(dtype)[..., None],
            py.astype(dtype)[..., None],
        )
        hit &= (ax[None, None, :] < rw[:, None, None]) & (ax[None, :, None] < rh[:, None, None])
        idx = jnp.where(hit, py * w + px, none)
        return idx.ravel(), jnp.broadcast_to(t_key[:, None, None], hit.shape).ravel()

    def combine(zb, idx, keys):
        if count:
            return zb.at[idx].add(1, mode="drop")
        return zb.at[idx].max(keys, mode="drop")

    zbuf = jnp.zeros(h * w, jnp.int32)

    # First block of every triangle, in pieces of at most _FIRST_PASS_PIXELS candidates (one
    # piece is faster than a loop; the bound keeps the temporaries of huge renders small).
    first = (r.key, x0, y0, jnp.minimum(bw, tile), jnp.minimum(bh, tile), *edges)
    per = max(1, _FIRST_PASS_PIXELS // (tile * tile))
    zbuf = _in_pieces(
        zbuf, first, per, lambda zb, part: combine(zb, *block_keys(*part[:5], part[5:]))
    )

    # The further blocks of all triangles in one flat list: triangle t owns [start_t, end_t)
    # of it, its blocks 1, 2, ... (block 0 is drawn above).
    blocks = jnp.where(bw > 0, ntx * nty - 1, 0)
    too_many = jnp.sum(blocks.astype(jnp.float32)) > _MAX_BLOCKS
    # (An associative scan: XLA's CPU cumsum is several times slower.)
    ends = jax.lax.associative_scan(jnp.add, blocks)
    total = jnp.where(too_many, 0, ends[-1])  # (then no further blocks: marked -1 below)
    starts = ends - blocks

    def draw(zb, k, t):
        """Draw the blocks ``k`` (flat numbers) of triangles ``t``; ``k >= total``: none."""
        ok = k < total
        b = k - _take(starts, t) + 1
        nx = jnp.maximum(_take(ntx, t), 1)
        bx, by = b % nx, b // nx
        ox = _take(x0, t) + bx * tile
        oy = _take(y0, t) + by * tile
        rw = jnp.where(ok, jnp.minimum(_take(bw, t) - bx * tile, tile), 0)
        rh = jnp.minimum(_take(bh, t) - by * tile, tile)
        e = tuple(_take(v, t) for v in edges)
        # Gathered once per block: fused into the per-pixel loop they would be redone for
        # every candidate pixel.
        key = _take(r.key, t)
        idx, keys = block_keys(key, ox, oy, rw, rh, e)
        return combine(zb, idx, keys)

    def dense(zb, base: int | Array, size: int):
        """Draw blocks ``[base, base + size)`` in one vectorized pass. The owner of block
        ``k`` is the last triangle starting at or before ``k``: a max-scan of the starts
        marked in the range, from the owner of ``base``."""
        # (A count, not a binary search: that is a loop of dynamic slices, and with many of
        # them XLA:CPU 0.10 named one of its own like one of JAX's in a fusion, whose
        # kernel then called itself until the stack overflowed.)
        owner0 = jnp.sum(ends <= base, dtype=jnp.int32)
        at = jnp.where(starts >= base, starts - base, size)  # (negative ones would wrap)
        marks = (
            jnp.zeros(size, jnp.int32)
            .at[at]
            .max(jnp.arange(1, m + 1, dtype=jnp.int32), mode="drop")
            .at[0]
            .max(owner0 + 1)
        )
        owner = jnp.clip(jax.lax.associative_scan(jnp.maximum, marks) - 1, 0, m - 1)
        return draw(zb, base + jnp.arange(size, dtype=jnp.int32), owner)

    # Dense passes over the list: the planned capacity (a pass costs its size whether its
    # blocks are used or not; small chunks of a loop cost far more per block on CPU), then,
    # only as far as a pose that stretches further needs, passes of a quarter of it in a loop
    # (one body: compiled once).
    segments, covered = _dense_segments(capacity, per)
    for start, size in segments:
        if start == 0:
            zbuf = dense(zbuf, 0, size)
        else:
            zbuf = jax.lax.cond(
                total > start, functools.partial(dense, base=start, size=size), lambda zb: zb, zbuf
            )
    step = min(max(-(-capacity // 4), _CHUNK_PIXELS // (tile * tile), 1), per)

    def body(carry):
        base, zb = carry
        return base + step, dense(zb, base, step)

    _, zbuf = jax.lax.while_loop(lambda c: c[0] < total, body, (jnp.int32(covered), zbuf))
    return jnp.where(too_many, -1, zbuf)


def _take(x, index):
    """``x[index]`` along the first axis for indices in range by construction."""
    return x.at[index].get(mode="clip")


# --- shading -----------------------------------------------------------------------------------


def _texture_maps(r: Renderer, positions: Array, dtype) -> tuple[Array, ...]:
    """Per triangle: deformed corner ``a``, rest corner ``uv_a`` and ``J`` (deformed -> rest)."""
    p = positions[r.triangles]  # (M, 3, 2)
    uv = r.rest.astype(dtype)[r.triangles]
    d1, d2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    det = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    ok = jnp.isfinite(det) & (det != 0)
    inv = 1.0 / jnp.where(ok, det, 1.0)
    # D^-1 = [[d2y, -d2x], [-d1y, d1x]] / det, D = [d1 d2] (columns); J = [e1 e2] D^-1.
    i00, i01 = d2[:, 1] * inv, -d2[:, 0] * inv
    i10, i11 = -d1[:, 1] * inv, d1[:, 0] * inv
    j00 = e1[:, 0] * i00 + e2[:, 0] * i10
    j01 = e1[:, 0] * i01 + e2[:, 0] * i11
    j10 = e1[:, 1] * i00 + e2[:, 1] * i10
    j11 = e1[:, 1] * i01 + e2[:, 1] * i11
    zero = jnp.zeros_like(j00)
    j00, j01, j10, j11 = (jnp.where(ok, v, zero) for v in (j00, j01, j10, j11))
    return p[:, 0, 0], p[:, 0, 1], uv[:, 0, 0], uv[:, 0, 1], j00, j01, j10, j11


def _nan_if(flag: Array, x: Array) -> Array:
    """``x``, or NaN everywhere where the scalar ``flag`` is set (fused into ``x``'s pass)."""
    return jnp.where(flag, jnp.asarray(jnp.nan, x.dtype), x)


def _premultiplied(image: Array) -> Array:
    """``(..., C)`` image with straight alpha last -> premultiplied."""
    alpha = image[..., -1:]
    return jnp.concatenate([image[..., :-1] * alpha, alpha], axis=-1)


def _render(r: Renderer, positions: Array, image: Array, background: Array, k: int) -> Array:
    _check_positions(r, positions)
    dtype = jnp.result_type(positions.dtype, image.dtype, jnp.float32)
    positions = positions.astype(dtype)
    gray = image.ndim == 2
    src = (image[..., None] if gray else image).astype(dtype)
    c = src.shape[2]
    has_alpha = c in (2, 4)
    bg = background.astype(dtype)
    bg_image = bg.ndim == 3

    h, w = r.shape
    hs, ws = h * k, w * k
    pos_k = positions * k + (k - 1) / 2.0 if k > 1 else positions
    zbuf = _zbuffer(hs, ws, *_plan(r, k), False)(r, jax.lax.stop_gradient(pos_k))
    diverged = zbuf[0] < 0
    # One row of the eight texture-map values per z-buffer key (row 0: no triangle; any
    # finite row, masked below), so a pixel gathers one contiguous row instead of a triangle
    # index and then eight scattered values.
    table = jnp.stack(_texture_maps(r, pos_k, dtype), axis=1)[r.by_key]
    table = jnp.concatenate([table[:1], table], axis=0)
    pre_src = _premultiplied(src) if has_alpha else src
    bg_pre = _premultiplied(bg) if has_alpha else bg

    band = max(1, _SHADE_SAMPLES // (k * k * w))
    bands = 1 if band >= h else -(-h // band)
    if bg_image:
        bg_rows = jnp.pad(bg, ((0, bands * min(band, h) - h), (0, 0), (0, 0)))
        bg_pre_rows = _premultiplied(bg_rows) if has_alpha else bg_rows

    def shade(z: Array, row0) -> Array:
        """Output rows ``(R, w, c)`` from the z-buffer ``z`` of supersampled rows from row0."""
        rows = z.shape[0] // ws
        if bg_image:
            zero = jnp.zeros((), jnp.int32)
            start = (jnp.asarray(row0 // k, jnp.int32), zero, zero)
            bg_, bg_pre_ = (
                jax.lax.dynamic_slice(b, start, (rows // k, w, c)) for b in (bg_rows, bg_pre_rows)
            )
        else:
            bg_, bg_pre_ = bg, bg_pre
        # Keys are 0..M by construction (-1 everywhere: a diverged pose, drawn as NaN).
        row = table.at[jnp.maximum(z, 0)].get(mode="promise_in_bounds")
        ax_, ay_, u0, v0, j00, j01, j10, j11 = (row[:, i] for i in range(8))
        pix = jnp.arange(z.shape[0], dtype=jnp.int32)
        dx = (pix % ws).astype(dtype) - ax_
        dy = (row0 + pix // ws).astype(dtype) - ay_
        uv = jnp.stack([u0 + j00 * dx + j01 * dy, v0 + j10 * dx + j11 * dy], axis=-1)
        # Materialize uv once: the sampler's cell (floor) and its weights must come from the
        # same rounded value; recomputed in two fusions they can round apart and a sample on a
        # pixel centre then takes the next pixel's value.
        uv = jax.lax.optimization_barrier(uv)
        value, valid = sample_bilinear(pre_src, uv)
        mask = (z > 0) & valid
        if not has_alpha and k == 1:  # opaque texture, one sample: alpha is the coverage
            flat_bg = bg_.reshape(-1, c) if bg_image else bg_
            return _nan_if(diverged, jnp.where(mask[:, None], value, flat_bg).reshape(rows, w, c))
        cover = mask.astype(dtype)[:, None]
        pre = (value * cover).reshape(rows // k, k, w, k, c).mean(axis=(1, 3))
        if has_alpha:
            out = pre + (1.0 - pre[..., -1:]) * bg_pre_
            a = out[..., -1:]
            ok = a > 0
            colour = jnp.where(ok, out[..., :-1] / jnp.where(ok, a, 1.0), 0.0)
            return _nan_if(diverged, jnp.concatenate([colour, a], axis=-1))
        alpha = cover.reshape(rows // k, k, w, k, 1).mean(axis=(1, 3))
        return _nan_if(diverged, pre + (1.0 - alpha) * bg_)

    # Shade in bands of output rows so that large outputs keep small temporaries.
    if bands == 1:
        out = shade(zbuf, 0)
    else:
        z = jnp.pad(zbuf, (0, bands * band * k * ws - zbuf.shape[0]))
        z = z.reshape(bands, band * k * ws)
        starts = jnp.arange(bands, dtype=jnp.int32) * (band * k)
        out = jax.lax.map(lambda a: shade(*a), (z, starts))
        out = out.reshape(bands * band, w, c)[:h]
    return out[..., 0] if gray else out


_render_jit = jax.jit(_render, static_argnames=("k",))


def render_unchecked(
    renderer: Renderer, positions: Array, image: Array, *, background=None, antialias=False
) -> Array:
    """``renderer(positions, image, ...)`` without its value checks, for compiled callers
    (films, puppets) whose inputs were checked on the host: on traced values a check is an
    ``equinox.error_if``, whose Python callback keeps the whole program out of JAX's
    persistent cache (a new key in every process). Shapes are still checked."""
    image = jnp.asarray(image)
    _check_image(image)
    c = 1 if image.ndim == 2 else image.shape[2]
    bg = _background(background, c, image.dtype, renderer.shape)
    return _render(renderer, jnp.asarray(positions), image, bg, _samples(antialias))


@jax.jit
def _count_jit(r: Renderer, positions: Array) -> Array:
    h, w = r.shape
    return _zbuffer(h, w, *_plan(r, 1), True)(r, jax.lax.stop_gradient(positions))


def _plan(r: Renderer, k: int) -> tuple[int, int]:
    """Block side and dense-pass capacity for ``k`` samples per axis (past the planned
    counts: the last plan's tile, its capacity scaled by the samples)."""
    i = min(k, len(r.tiles)) - 1
    scale = (k / (i + 1)) ** 2
    return r.tiles[i], int(min(np.ceil(r.capacities[i] * scale), 2**30))


@functools.cache
def _zbuffer(h: int, w: int, tile: int, capacity: int, count: bool):
    """:func:`_rasterize` for one static configuration, vmapped as a sequential ``lax.map``.

    Batched scatters and gathers are about three times slower on CPU than a loop over the
    batch, so ``jax.vmap`` of a render (an animation) rasterizes frame by frame. The z-buffer
    is integer and carries no gradient.
    """

    @jax.custom_batching.custom_vmap
    def zbuffer(r, positions):
        return _rasterize(r, positions, h, w, tile, capacity, count)

    @zbuffer.def_vmap
    def zbuffer_vmap(axis_size, in_batched, r, positions):
        def batched(x, b):
            return x if b else jnp.broadcast_to(x, (axis_size, *x.shape))

        r_b, p_b = in_batched
        args = (jax.tree.map(batched, r, r_b), batched(positions, p_b))
        return jax.lax.map(lambda a: zbuffer(*a), args), True

    return zbuffer


# --- convenience -------------------------------------------------------------------------------


def _check_rest(surface: Any, purpose: str) -> None:
    """Refuse a surface whose rest folds (invariant rest-pose, docs/method.md), naming it."""
    check = getattr(surface, "check_rest", None)
    if check is not None:
        check(purpose)


def render_mesh(
    positions: Real[ArrayLike, "N 2"] | ArrayInput,
    image: Float[ArrayLike, "Hs Ws *C"] | ArrayInput,
    rest: Real[ArrayLike, "N 2"] | ArrayInput,
    triangles: Int[ArrayLike, "M 3"] | ArrayInput,
    layers: Int[ArrayLike, " M"] | ArrayInput | None = None,
    *,
    shape: tuple[int, ...] | None = None,
    background: (
        float | int | Float[ArrayLike, " C"] | Float[ArrayLike, "H W *C"] | ArrayInput | None
    ) = None,
    antialias: bool | int = False,
) -> Float[Array, "H W *C"]:
    """Array core of :func:`render`: push-render a finest mesh given as arrays.

    Builds a :class:`Renderer` (host work) and calls it; for many frames of one mesh build the
    :class:`Renderer` once instead. ``shape`` is the output ``(H, W)``, default the image's.
    See :meth:`Renderer.__call__` for the other arguments.

    Examples:
        Two triangles carrying an 8 x 8 gradient, moved one pixel right over a gray backdrop:

        >>> import numpy as np
        >>> from diffffd import render_mesh
        >>> rest = np.array([[0.0, 0.0], [7.0, 0.0], [7.0, 7.0], [0.0, 7.0]])
        >>> image = np.linspace(0, 1, 8 * 8, dtype=np.float32).reshape(8, 8)
        >>> out = render_mesh(rest + [1.0, 0.0], image, rest, [[0, 1, 2], [0, 2, 3]],
        ...                   background=0.5)
        >>> out.shape
        (8, 8)
        >>> print(float(out[4, 0]), round(float(out[4, 5]), 4), round(float(image[4, 4]), 4))
        0.5 0.5714 0.5714
    """
    image = jnp.asarray(image)
    _check_image(image)
    shape = tuple(image.shape[:2]) if shape is None else shape
    renderer = Renderer.build(rest, triangles, layers, shape=shape)
    return renderer(jnp.asarray(positions), image, background=background, antialias=antialias)


def render(
    surface: LayeredRestMesh,
    positions: Real[ArrayLike, "N 2"] | ArrayInput,
    image: Float[ArrayLike, "Hs Ws *C"] | ArrayInput,
    *,
    shape: tuple[int, ...] | None = None,
    background: (
        float | int | Float[ArrayLike, " C"] | Float[ArrayLike, "H W *C"] | ArrayInput | None
    ) = None,
    antialias: bool | int = False,
) -> Float[Array, "H W *C"]:
    """Push-render ``surface`` deformed to ``positions`` (e.g. ``surface.evaluate(...)``).

    Reads ``surface.rest``, ``surface.triangles`` and ``surface.layers`` only. ``shape`` is
    the output ``(H, W)``, default the image's; see :meth:`Renderer.__call__` for the rest.
    Differentiable in ``positions`` and ``image``. Raises MeshError (naming the control
    triangle) if the surface's rest folds (``surface.rest_folds``).

    Examples:
        Move a 16 x 16 gradient two pixels right and one down:

        >>> import numpy as np
        >>> from diffffd import ControlMesh, Surface, render
        >>> points = np.array([[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]])
        >>> triangles = [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]
        >>> surface = Surface(ControlMesh(points, triangles), levels=1)
        >>> image = np.linspace(0, 1, 16 * 16, dtype=np.float32).reshape(16, 16)
        >>> out = render(surface, surface.evaluate(points + [2.0, 1.0]), image)
        >>> out.shape
        (16, 16)
        >>> print(round(float(out[8, 9]), 4), round(float(image[7, 7]), 4))
        0.4667 0.4667
    """
    _check_rest(surface, "rendering")
    image = jnp.asarray(image)
    _check_image(image)
    shape = tuple(image.shape[:2]) if shape is None else shape
    renderer, n = _surface_renderer(surface, shape)
    pos = positions if isinstance(positions, jax.Array) else jnp.asarray(positions)
    if pos.shape != (n, 2):
        raise DiffffdError(
            f"`positions` must have shape ({n}, 2) like the rest mesh; got {tuple(pos.shape)}."
        )
    pos = _pad_rows(pos, renderer.rest.shape[0], 0.0)
    return renderer(pos, image, background=background, antialias=antialias)


_PLANS: dict = {}


def shared_plan(key: Any, build) -> Renderer:
    """``build(tile)`` with the rasterizer plan (tiles, capacities: static, so part of the
    compiled render) of the first renderer built under ``key``: renderers of similar meshes
    share one compiled render. ``build(None)`` plans the first one."""
    plan = _PLANS.get(key)
    if plan is None:
        r = build(None)
        _PLANS[key] = (r.tiles, r.capacities)
        return r
    r = build(plan[0][0])
    return dataclasses.replace(r, tiles=plan[0], capacities=plan[1])


def _surface_renderer(surface: Any, shape: tuple[int, ...]) -> tuple[Renderer, int]:
    """The renderer of ``surface`` for output ``shape``, built once per surface and padded to
    size buckets (:func:`diffffd._stencil.size_bucket`): a new surface of similar size reuses
    the compiled render of the last one. Padded triangles are degenerate (never drawn) and
    padded vertices unreferenced. Returns it and the real vertex count."""
    cache = surface.__dict__.setdefault("_renderers", {}) if hasattr(surface, "__dict__") else {}
    h, w = (int(v) for v in tuple(shape)[:2])
    if (h, w) not in cache:
        rest = np.asarray(surface.rest)
        tri = np.asarray(surface.triangles)
        n_b, m_b = shared_buckets(("render", (h, w)), (len(rest), len(tri)))
        # The rasterizer plan (static: tiles, capacities) of the first mesh in these buckets
        # serves the later ones: one compiled render per bucket, and no cost model per edit.
        r = shared_plan(
            ("surface", h, w, n_b, m_b),
            lambda tile: Renderer.build(
                rest, tri, np.asarray(surface.layers), shape=(h, w), tile=tile
            ),
        )

        def pad(a, size):
            a = np.asarray(a)
            extra = np.zeros((size - a.shape[0],) + a.shape[1:], dtype=a.dtype)
            return jax.device_put(np.concatenate([a, extra]))

        fields = ("triangles", "rest", "key", "by_key", "lo", "hi", "sign", "closed")
        r = eqx.tree_at(
            lambda r: tuple(getattr(r, f) for f in fields),
            r,
            tuple(pad(getattr(r, f), n_b if f == "rest" else m_b) for f in fields),
        )
        cache[(h, w)] = (r, len(rest))
    return cache[(h, w)]
