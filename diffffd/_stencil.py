"""Stencils: static sparse linear maps, built on the host and applied in JAX.

A stencil is data (OpenSubdiv's ``StencilTable``), built once in float64 on the host. A
:class:`Factor` is one level's map as blocks of fixed-width rows (what evaluation applies, one
factor after the other, with :func:`factor_product`, a JAX primitive whose transpose applies
the factor's transposed tables, built with it by :func:`factor_arrays`); a :class:`Stencil` is
a composed map as a COO triple ``rows``, ``cols``, ``weights`` with rows sorted (what
host-side sparse work and the compiled fits use, applied with :func:`jax.ops.segment_sum`).
Both differentiate under ``jit``, ``grad``, ``jacfwd``, ``linearize`` and ``vmap``. Size
buckets (:func:`shared_buckets`) let surfaces of similar size share one compiled evaluation."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp

from diffffd._errors import DiffffdError
from diffffd._lazy import lazy

jax, jnp = lazy("jax"), lazy("jax.numpy")  # imported on first use: host stencils need neither

__all__ = [
    "Stencil",
    "Factor",
    "FactorArrays",
    "factor_arrays",
    "factor_product",
    "transposed_sizes",
    "compose",
    "StencilArrays",
    "size_bucket",
    "shared_buckets",
]


@dataclass(frozen=True, eq=False)
class Stencil:
    """A ``(n_out, n_in)`` sparse linear map; ``rows`` sorted ascending (host, float64)."""

    rows: np.ndarray
    cols: np.ndarray
    weights: np.ndarray
    shape: tuple[int, int]

    @classmethod
    def from_sparse(cls, matrix: sp.spmatrix) -> Stencil:
        coo = sp.csr_matrix(matrix)
        coo.sum_duplicates()
        coo.sort_indices()
        coo = coo.tocoo()
        return cls(
            rows=coo.row.astype(np.int32),
            cols=coo.col.astype(np.int32),
            weights=coo.data.astype(np.float64),
            shape=(int(coo.shape[0]), int(coo.shape[1])),
        )

    def to_csr(self) -> sp.csr_matrix:
        return sp.csr_matrix((self.weights, (self.rows, self.cols)), shape=self.shape)

    @property
    def nnz(self) -> int:
        return int(self.weights.size)

    def row_sums(self) -> np.ndarray:
        return np.bincount(self.rows, weights=self.weights, minlength=self.shape[0])


@dataclass(frozen=True, eq=False)
class Factor:
    """A ``(n_out, n_in)`` sparse linear map as blocks of rows of fixed width (ELL), host.

    Block ``b`` holds the next ``R_b`` output rows, stored entry-major: ``cols[b]`` and
    ``weights[b]`` of shape ``(K_b, R_b)`` (entry ``k`` of every row is contiguous, so
    applying a block is ``K_b`` contiguous gathers and multiply-adds); padding entries have
    weight 0 (and some valid column). One Loop step is a few blocks (vertex points, width
    the largest valence; edge points, width 4), built without sorting; a surface keeps its
    map as factors, one per level and the limit masks, and applies them one after the other
    (factorized stencils: the composed map of a deep level has several times the entries of
    its factors together).
    """

    cols: tuple[np.ndarray, ...]
    weights: tuple[np.ndarray, ...]
    n_in: int

    @property
    def n_out(self) -> int:
        return int(sum(c.shape[1] for c in self.cols))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.n_out, int(self.n_in))

    def apply(self, x: np.ndarray) -> np.ndarray:
        """``S x`` on the host (``x`` ``(n_in, d)``, float64)."""
        out = np.empty((self.n_out, x.shape[1]), dtype=np.float64)
        columns = [np.ascontiguousarray(x[:, j], dtype=np.float64) for j in range(x.shape[1])]
        first = 0
        for c, w in zip(self.cols, self.weights, strict=True):
            for j, xj in enumerate(columns):
                acc = w[0] * xj[c[0]]
                for k in range(1, c.shape[0]):
                    acc += w[k] * xj[c[k]]
                out[first : first + c.shape[1], j] = acc
            first += c.shape[1]
        return out

    def to_csr(self) -> sp.csr_matrix:
        """The same map as a CSR matrix (padding dropped, duplicates summed)."""
        blocks = []
        for c, w in zip(self.cols, self.weights, strict=True):
            k, r = c.shape
            indptr = np.arange(r + 1, dtype=np.int64) * k
            m = sp.csr_matrix((w.T.ravel(), c.T.ravel(), indptr), shape=(r, self.n_in))
            blocks.append(m)
        out = sp.vstack(blocks, format="csr") if blocks else sp.csr_matrix((0, self.n_in))
        out.sum_duplicates()
        out.eliminate_zeros()
        return out


class StencilArrays(NamedTuple):
    """A stencil's COO triple as device arrays (``rows`` sorted)."""

    rows: jax.Array
    cols: jax.Array
    weights: jax.Array


class FactorArrays(NamedTuple):
    """A :class:`Factor` and its transpose on the device (:func:`factor_arrays`).

    ``cols``/``weights``: per block, the entry-major ELL table ``(K_b, R_b)`` of the map (what
    the value applies). ``t_cols``/``t_weights`` ``(K, n_in)``: the transposed map as one ELL
    table: per input row of the map, the output rows of its first ``K`` entries and their
    weights; ``t_rest``: its entries past ``K`` (the few inputs that many rows use, around
    high-valence vertices) as a COO triple sorted by input row. ``starts``, where not
    ``None``: block ``b`` is written from output row ``starts[b]`` on, over the padding of the
    block before it (else the blocks are stacked); the transposed entries name output rows of
    that layout."""

    cols: tuple
    weights: tuple
    t_cols: jax.Array
    t_weights: jax.Array
    t_rest: StencilArrays
    starts: jax.Array | None = None


# An entry of the transposed map's COO rest costs about this many ELL table cells (a gather,
# a multiply and a scatter-add against a gather and a multiply-add).
_REST_COST = 4


def transposed_sizes(factor: Factor) -> tuple[int, int]:
    """The transposed map's ELL width and rest length for ``factor`` (what
    :func:`factor_arrays` builds by default; pass bucketed sizes at least these): the width
    with the fewest table cells plus :data:`_REST_COST` per entry past it.

    Examples:
        >>> import numpy as np
        >>> f = Factor((np.array([[0, 1], [1, 2]]),), (np.array([[0.5, 0.5], [0.5, 0.5]]),), 3)
        >>> transposed_sizes(f)  # input 1 is used twice: a width of 2 holds every entry
        (2, 0)
    """
    counts = _transposed_counts(factor)
    return _transposed_width(counts), 0 if counts.size == 0 else _rest_length(counts, None)


def _transposed_counts(factor: Factor) -> np.ndarray:
    """How many nonzero entries each input row of ``factor`` has."""
    cols = [c[w != 0] for c, w in zip(factor.cols, factor.weights, strict=True)]
    flat = np.concatenate(cols) if cols else np.zeros(0, np.int64)
    return np.bincount(flat.astype(np.int64), minlength=int(factor.n_in))


def _transposed_width(counts: np.ndarray) -> int:
    widths = np.unique(np.maximum(counts, 1))
    cost = [
        counts.size * int(w) + _REST_COST * int(np.maximum(counts - w, 0).sum()) for w in widths
    ]
    return int(widths[int(np.argmin(cost))]) if widths.size else 1


def _rest_length(counts: np.ndarray, width: int | None) -> int:
    width = _transposed_width(counts) if width is None else width
    return int(np.maximum(counts - width, 0).sum())


@dataclass(frozen=True, eq=False)
class Padding:
    """How :func:`factor_arrays` pads a factor (every field optional; ``None``: no padding).

    Attributes:
        rows: per block, the padded row count (at least the block's own).
        widths: per block, the padded entries per row (at least the block's own).
        col_map: ``(n_in_old,)`` new input row of every old column (injective).
        n_in: padded input rows.
        assemble: write the blocks from their unpadded starts (the last stage of a map).
        t_width: entries per input row of the transposed ELL table.
        t_rest: entries of the transposed rest (past ``t_width``).

    Examples:
        >>> Padding(rows=[4], t_width=2).rows
        [4]
    """

    rows: list[int] | tuple[int, ...] | None = None
    widths: list[int] | tuple[int, ...] | None = None
    col_map: np.ndarray | None = None
    n_in: int | None = None
    assemble: bool = False
    t_width: int | None = None
    t_rest: int | None = None


def factor_arrays(factor: Factor, padding: Padding | None = None, *, dtype=None) -> FactorArrays:
    """``factor`` and its transpose as :class:`FactorArrays`, built on the host.

    ``padding`` (a :class:`Padding`, default none): each block is padded to ``rows[b]`` rows of ``widths[b]`` entries (weight 0) and its
    columns renumbered by ``col_map`` (old column -> new) into ``n_in`` input rows (default
    the factor's own, or one past the largest mapped column); with ``assemble`` the blocks are
    written from their unpadded starts (``FactorArrays.starts``: the rows of the real map come
    first, in order, then padding). The transpose is one ELL table of ``t_width`` entries per
    input row and a rest of ``t_rest`` entries (defaults :func:`transposed_sizes`). Padding
    is harmless both ways: padded entries weigh 0 and name valid rows; padded input rows get
    zero cotangents. Stencils padded to the same sizes share one compiled evaluation.

    Examples:
        >>> import numpy as np
        >>> f = Factor((np.array([[0, 1], [1, 2]]),), (np.array([[0.5, 0.5], [0.5, 0.5]]),), 3)
        >>> a = factor_arrays(f, Padding(rows=[4]))
        >>> a.cols[0].shape, a.t_cols.shape  # 4 output rows (2 of padding), 3 input rows
        ((2, 4), (2, 3))
    """
    pad = Padding() if padding is None else padding
    rows, widths, col_map, n_in = pad.rows, pad.widths, pad.col_map, pad.n_in
    assemble, t_width, t_rest = pad.assemble, pad.t_width, pad.t_rest
    t_width0, _ = transposed_sizes(factor)
    n_in = (
        int(factor.n_in if col_map is None else np.max(col_map, initial=-1) + 1)
        if n_in is None
        else int(n_in)
    )
    cmap = None if col_map is None else np.asarray(col_map, dtype=np.int64)
    cols_b, w_b = [], []
    t_in, t_out, t_w = [], [], []
    first = real = 0
    for b, (c, w) in enumerate(zip(factor.cols, factor.weights, strict=True)):
        k, r = c.shape
        rb = r if rows is None else int(rows[b])
        kb = k if widths is None else int(widths[b])
        if rb < r or kb < k:
            raise DiffffdError(
                f"factor_arrays: block {b} has {r} rows of {k} entries; it cannot be padded to "
                f"{rb} rows of {kb} entries. Pass `rows` and `widths` at least the block's own "
                "sizes (e.g. from shared_buckets of those sizes)."
            )
        mapped = c if cmap is None else cmap[c]
        cc = np.zeros((kb, rb), dtype=np.int32)
        if k and r:
            # Padding entries (weight 0) repeat the block's own columns (padded slots the row's
            # last entry, padded rows the first rows' entries) rather than all naming column 0:
            # gathers of one element by every padded row would serialize where they are
            # transposed into scatters (under vmap of a table, the plain fallback).
            cc[:] = mapped[np.ix_(np.minimum(np.arange(kb), k - 1), np.arange(rb) % r)]
        ww = np.zeros((kb, rb), dtype=dtype or np.float64)
        ww[:k, :r] = w
        cols_b.append(jax.device_put(cc))
        w_b.append(jax.device_put(ww))
        keep = w != 0
        t_in.append(mapped[keep])
        t_out.append(np.broadcast_to((real if assemble else first) + np.arange(r), (k, r))[keep])
        t_w.append(w[keep])
        first += rb
        real += r
    if cmap is not None and cmap.size and (cmap.min() < 0 or cmap.max() >= n_in):
        raise DiffffdError(
            f"factor_arrays: `col_map` names input rows {cmap.min()}..{cmap.max()}, outside the "
            f"{n_in} of `n_in`; pass n_in larger than every mapped column."
        )
    t_cols, t_weights, rest = _transposed_tables(
        np.concatenate(t_in) if t_in else np.zeros(0, np.int64),
        np.concatenate(t_out) if t_out else np.zeros(0, np.int64),
        np.concatenate(t_w) if t_w else np.zeros(0),
        n_in,
        t_width0 if t_width is None else int(t_width),
        t_rest,
        dtype,
    )
    starts = None
    if assemble:
        real_starts = np.cumsum([0] + [c.shape[1] for c in factor.cols[:-1]]).astype(np.int32)
        starts = jax.device_put(real_starts)
    return FactorArrays(tuple(cols_b), tuple(w_b), t_cols, t_weights, rest, starts)


def _transposed_tables(t_in, t_out, t_w, n_in, width, rest, dtype):
    """The transposed ELL table ``(width, n_in)`` and its COO rest of ``rest`` entries
    (default: as many as there are) from the map's nonzero entries ``(t_in, t_out, t_w)``."""
    order = np.lexsort((t_out, t_in))
    t_in, t_out, t_w = t_in[order], t_out[order], t_w[order]
    counts = np.bincount(t_in, minlength=n_in)
    begin = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(t_in.size) - begin[t_in]
    ell = slot < width
    n_rest = int((~ell).sum())
    rest = n_rest if rest is None else int(rest)
    if rest < n_rest or width < 1:
        raise DiffffdError(
            f"factor_arrays: the transposed map needs {n_rest} rest entries past a width of "
            f"{width}; got room for {rest}. Pass `t_width` (at least 1) and `t_rest` at least "
            "transposed_sizes(factor) (e.g. from shared_buckets of those sizes)."
        )
    tc = np.zeros((width, n_in), dtype=np.int32)
    has = counts > 0
    last = np.zeros(n_in, dtype=np.int64)  # padded slots repeat the input's last table entry
    last[has] = t_out[begin[has] + np.minimum(counts[has], width) - 1]
    tc[:] = last[None, :]
    tc[slot[ell], t_in[ell]] = t_out[ell]
    tw = np.zeros((width, n_in), dtype=dtype or np.float64)
    tw[slot[ell], t_in[ell]] = t_w[ell]
    r_rows = np.full(rest, max(n_in - 1, 0), dtype=np.int32)  # padding: weight 0, last row
    r_cols = np.zeros(rest, dtype=np.int32)
    r_w = np.zeros(rest, dtype=dtype or np.float64)
    r_rows[:n_rest], r_cols[:n_rest], r_w[:n_rest] = t_in[~ell], t_out[~ell], t_w[~ell]
    put = jax.device_put
    return put(tc), put(tw), StencilArrays(put(r_rows), put(r_cols), put(r_w))


def _ell_apply(cols, weights, x):
    """``sum_k w[k] * x[c[k]]`` per output row: one row gather per slot (every coordinate of
    a row read with one index), fused with the multiply-adds. Row gathers beat one 1-D gather
    per coordinate and slot by 2-15 % forward at every size measured, and made the VJP
    1.0-1.4x faster together with the row-wise rest (``bench_surface.py`` sizes, float32)."""
    w = weights.astype(x.dtype)
    total = w[0][:, None] * _take(x, cols[0])
    for k in range(1, cols.shape[0]):
        total = total + w[k][:, None] * _take(x, cols[k])
    return total


def _take(x, index):
    """``x[index]`` for indices known to be valid (stencil columns, built on the host): no
    clamping in the gather (XLA's CPU gathers with runtime indices clamp each one, which made
    an evaluation with the map passed as an argument twice as slow as with the map baked in
    as a constant)."""
    return x.at[index].get(mode="promise_in_bounds")


def factor_product(arrays: FactorArrays, x, *, transpose: bool = False):
    """``y = S x`` for a :class:`Factor` given as :class:`FactorArrays` (``x`` ``(n_in, d)``),
    or with ``transpose`` ``S^T x`` (``x`` ``(n_out, d)``).

    One JAX primitive, linear in ``x``: its value is a loop of contiguous gathers fused with
    multiply-adds over the ELL tables; its derivative is itself (``jvp``, ``linearize``) and
    its transpose (``grad``, ``vjp``, ``linear_transpose``) applies the transposed tables the
    same way, so the VJP costs about what the value does (no scatter). Works under ``jit``,
    ``vmap`` (of ``x``; a batch of tables falls back to plain JAX ops) and ``shard_map``. The
    tables are constants: no derivative with respect to them.

    Examples:
        >>> import numpy as np
        >>> f = Factor((np.array([[0, 1], [1, 2]]),), (np.array([[0.5, 0.5], [0.5, 0.5]]),), 3)
        >>> a = factor_arrays(f)
        >>> print(np.asarray(factor_product(a, np.array([[0.0], [2.0], [4.0]]))).ravel())
        [1. 3.]
        >>> print(np.asarray(factor_product(a, np.array([[1.0], [1.0]]), transpose=True)).ravel())
        [0.5 1.  0.5]
    """
    return _product_primitive().bind(
        x,
        *_operands(arrays),
        transpose=bool(transpose),
        n_blocks=len(arrays.cols),
        assembled=arrays.starts is not None,
    )


def _operands(arrays: FactorArrays) -> tuple:
    tail = () if arrays.starts is None else (arrays.starts,)
    return (*arrays.cols, *arrays.weights, arrays.t_cols, arrays.t_weights, *arrays.t_rest, *tail)


def _tables(tables, n_blocks: int):
    """The primitive's operands back as ``(cols, weights, t_cols, t_weights, rest, starts)``."""
    cols, weights = tables[:n_blocks], tables[n_blocks : 2 * n_blocks]
    t_cols, t_weights, r_rows, r_cols, r_w = tables[2 * n_blocks : 2 * n_blocks + 5]
    starts = tables[2 * n_blocks + 5] if len(tables) > 2 * n_blocks + 5 else None
    return cols, weights, t_cols, t_weights, StencilArrays(r_rows, r_cols, r_w), starts


def _product_value(x, *tables, transpose, n_blocks, assembled):
    """What the primitive computes, in plain JAX ops (its lowering and its fallback)."""
    cols, weights, t_cols, t_weights, rest, starts = _tables(tables, n_blocks)
    if transpose:
        y = _ell_apply(t_cols, t_weights, x)
        return _coo_add(y, rest, x) if rest.rows.shape[0] else y
    parts = [_ell_apply(c, w, x) for c, w in zip(cols, weights, strict=True)]
    if not assembled:
        return jnp.concatenate(parts, axis=0) if len(parts) > 1 else parts[0]
    out = jnp.zeros((sum(p.shape[0] for p in parts), x.shape[1]), dtype=x.dtype)
    for b, part in enumerate(parts):
        out = jax.lax.dynamic_update_slice(out, part, (starts[b], jnp.zeros((), starts.dtype)))
    return out


def _output_rows(x, tables, transpose: bool, n_blocks: int) -> int:
    """The rows of the product, after checking that ``x`` fits the map."""
    cols, _, t_cols, *_ = _tables(tables, n_blocks)
    n_out, n_in = sum(int(c.shape[1]) for c in cols), int(t_cols.shape[1])
    need = n_out if transpose else n_in
    if len(x.shape) != 2 or x.shape[0] != need:
        raise DiffffdError(
            f"factor_product: `x` must have shape ({need}, d) for this map"
            f"{' (transposed)' if transpose else ''}; got {tuple(x.shape)}."
        )
    return n_in if transpose else n_out


def _product_shape(x, *tables, transpose, n_blocks, assembled):
    return x.update(shape=(_output_rows(x, tables, transpose, n_blocks), x.shape[1]))


def _product_impl(x, *tables, **params):
    """The primitive outside any transformation (checked, then compiled)."""
    _output_rows(x, tables, params["transpose"], params["n_blocks"])
    return _product_jit()(x, *tables, **params)


@functools.cache
def _product_jit():
    return jax.jit(_product_value, static_argnames=("transpose", "n_blocks", "assembled"))


def _product_jvp(primals, tangents, **params):
    p = _product_primitive()
    x, *tables = primals
    y = p.bind(x, *tables, **params)
    t = tangents[0]
    if type(t) is _ad().Zero:
        return y, _ad().Zero(jax.typeof(y).to_tangent_aval())
    return y, p.bind(t, *tables, **params)  # linear: the tangent map is the map itself


def _product_transpose(ct, x, *tables, transpose, **params):
    ad = _ad()
    if any(ad.is_undefined_primal(t) for t in tables):
        raise DiffffdError("factor_product: the stencil tables are constants (no derivative).")
    if type(ct) is ad.Zero:
        return [ad.Zero(x.aval.to_ct_aval()), *(None for _ in tables)]
    out = _product_primitive().bind(ct, *tables, transpose=not transpose, **params)
    return [out, *(None for _ in tables)]


def _product_batch(args, dims, **params):
    x, *tables = args
    bx, *bt = dims
    if all(d is None for d in bt):  # one map, a batch of inputs: the batch as more columns
        x = jnp.moveaxis(x, bx, -1)
        n, d, b = x.shape
        y = _product_primitive().bind(x.reshape(n, d * b), *tables, **params)
        return y.reshape(y.shape[0], d, b), 2
    value = functools.partial(_product_value, **params)
    return jax.vmap(value, in_axes=(bx, *bt))(*args), 0


def _ad():
    from jax.interpreters import ad

    return ad


@functools.cache
def _product_primitive():
    """The primitive of :func:`factor_product` (made on first use: importing this module does
    not import JAX)."""
    from jax.extend.core import Primitive
    from jax.interpreters import batching, mlir

    p = Primitive("diffffd_factor_product")
    p.def_impl(_product_impl)
    p.def_abstract_eval(_product_shape)
    mlir.register_lowering(p, mlir.lower_fun(_product_value, multiple_results=False))
    _ad().primitive_jvps[p] = _product_jvp
    _ad().primitive_transposes[p] = _product_transpose
    batching.primitive_batchers[p] = _product_batch
    return p


def compose(matrices: list[sp.spmatrix]) -> sp.csr_matrix:
    """The product ``M_k ... M_2 M_1`` of ``matrices = [M_1, ..., M_k]`` (applied first to last)."""
    out = sp.csr_matrix(matrices[0])
    for m in matrices[1:]:
        out = sp.csr_matrix(m) @ out
    return out


def _coo_add(y, coo: StencilArrays, x):
    """``y`` plus ``sum w * x[cols]`` per row of a row-sorted COO list: one row gather and
    one sorted scatter-add of whole rows into ``y`` itself (in place: no zeroed output and no
    extra add, one scatter for all coordinates, not one per coordinate)."""
    w = coo.weights.astype(x.dtype)
    return y.at[coo.rows].add(
        w[:, None] * _take(x, coo.cols), indices_are_sorted=True, mode="promise_in_bounds"
    )


# --- size buckets: one compiled evaluation for many topologies ---------------------------------


def size_bucket(n: int, minimum: int = 8, *, steps: int = 2) -> int:
    """The smallest size of the form ``2**e`` or ``3 * 2**(e - 1)`` that is at least ``n``.

    Arrays padded to these sizes (ratio at most 1.5 between neighbours) give a new topology of
    similar size the shapes of the last one, so jitted evaluation and rendering are reused
    instead of recompiled. With ``steps`` (a power of two) the sizes are ``j * 2**e`` for
    ``steps <= j < 2 steps``: a finer grid (ratio at most ``1 + 1 / steps``) for arrays whose
    cost grows faster than their size.
    """
    n = max(int(n), int(minimum))
    p = 1 << (n - 1).bit_length()  # power of two >= n
    if steps != 2:
        unit = max(p // (2 * steps), 1)
        return -(-n // unit) * unit
    q = 3 * p // 4
    return q if q >= n else p


_HEADROOM = 1.15
_TIGHT_SLACK = 1.25  # a width padded by more costs more than a compile saves
_SEEN_BUCKETS: dict = {}  # kind -> padded size tuples already used (compiled) in this process


def shared_buckets(
    kind,
    sizes,
    *,
    minimum: int = 8,
    slack: float = 2.0,
    steps: int = 2,
    headroom: float = _HEADROOM,
    tight: int = 0,
) -> tuple[int, ...]:
    """Padded sizes for arrays of ``sizes``: a tuple already used for ``kind`` if one fits
    (every entry at least the size and at most ``slack`` times it), else the
    :func:`size_bucket` of each size, remembered for the next call.

    The module-level registry is what keeps an editing session compiled: a mesh that grows
    past a bucket boundary and shrinks back, or a tag that adds a few hundred finest vertices,
    lands on shapes that were compiled before instead of on a fresh neighbouring bucket.
    ``kind`` names the jitted program (and its static settings) the shapes are for;
    ``steps`` and ``headroom`` choose the grid of new sizes (:func:`size_bucket`) and the room
    kept above the sizes. The last ``tight`` sizes are widths (the work grows with them, and
    they do not grow with the mesh): they get a fine grid (ratio at most 1 + 1/8, minimum 1),
    no headroom, and fit a bucket of at most :data:`_TIGHT_SLACK` times their size.

    Examples:
        >>> shared_buckets("doc example", (100, 19), tight=1)  # 100 (+15 %) -> 128; 19 -> 20
        (128, 20)
        >>> shared_buckets("doc example", (90, 17), tight=1)  # fits the shapes already used
        (128, 20)
    """
    loose = len(sizes) - int(tight)
    need = tuple(max(int(n), int(minimum) if i < loose else 1) for i, n in enumerate(sizes))
    seen = _SEEN_BUCKETS.setdefault(kind, [])

    def fits(c) -> bool:
        return all(
            n <= b <= (slack if i < loose else _TIGHT_SLACK) * n
            for i, (n, b) in enumerate(zip(need, c, strict=True))
        )

    fitting = [c for c in seen if fits(c)]
    if fitting:
        return min(fitting, key=lambda c: sum(c))
    # New shapes keep some room above the sizes, so the next small growth (a tag adds a few
    # hundred finest vertices) still fits them.
    out = tuple(
        size_bucket(math.ceil(n * headroom), minimum, steps=steps)
        if i < loose
        else size_bucket(n, 1, steps=8)
        for i, n in enumerate(need)
    )
    seen.append(out)
    return out
