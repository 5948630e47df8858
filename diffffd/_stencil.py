"""Stencils: static sparse linear maps stored as flat COO triples and applied in JAX.

A stencil is data (OpenSubdiv's ``StencilTable``): ``rows``, ``cols``, ``weights`` with rows
sorted, built once in float64 on the host and applied with :func:`jax.ops.segment_sum`, which
differentiates in both operands and works under ``jit``, ``grad``, ``jacfwd`` and ``vmap``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

__all__ = [
    "Stencil",
    "RowBuckets",
    "compose",
    "row_buckets",
    "apply_row_buckets",
    "StencilArrays",
    "coo_arrays",
    "stencil_product",
    "size_bucket",
    "shared_buckets",
    "padded_arrays",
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


def compose(matrices: list[sp.spmatrix]) -> sp.csr_matrix:
    """The product ``M_k ... M_2 M_1`` of ``matrices = [M_1, ..., M_k]`` (applied first to last)."""
    out = sp.csr_matrix(matrices[0])
    for m in matrices[1:]:
        out = sp.csr_matrix(m) @ out
    return out


class RowBuckets(NamedTuple):
    """A stencil regrouped for evaluation: rows bucketed by their number of entries.

    Bucket ``b`` holds ``R_b`` rows padded to ``K_b`` entries (padding has weight 0 and column
    0), stored entry-major: ``cols[b]``, ``weights[b]`` of shape ``(K_b, R_b)``. The buckets'
    rows, concatenated, are the output rows permuted; ``inverse[i]`` is where output row ``i``
    sits, and ``rows[b]`` ``(R_b,)`` are bucket ``b``'s row indices. Applying it is ``K_b`` contiguous gathers and fused multiply-adds per bucket (no
    scatter, no large temporaries), XLA's fast path on CPU and GPU alike; its derivatives are
    those of gathers, so it differentiates in ``x`` (and in the weights).
    """

    cols: tuple
    weights: tuple
    rows: tuple
    inverse: jax.Array


def row_buckets(stencil: Stencil, *, multiple: int = 4, dtype=None) -> RowBuckets:
    """Regroup ``stencil``'s rows into :class:`RowBuckets` (host work, once per stencil)."""
    n_out = stencil.shape[0]
    counts = np.bincount(stencil.rows, minlength=n_out)
    width = np.maximum(multiple, -(-counts // multiple) * multiple)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    order = np.argsort(width, kind="stable")
    cols_b, w_b, rows_b = [], [], []
    for k in np.unique(width):
        rows_k = order[width[order] == k]
        rows_b.append(jnp.asarray(rows_k.astype(np.int32)))
        offs = np.arange(k)[:, None]
        valid = offs < counts[rows_k][None, :]
        idx = np.where(valid, start[rows_k][None, :] + offs, 0)
        cols_b.append(jnp.asarray(np.where(valid, stencil.cols[idx], 0).astype(np.int32)))
        w_b.append(jnp.asarray(np.where(valid, stencil.weights[idx], 0.0), dtype=dtype))
    inverse = np.empty(n_out, dtype=np.int32)
    inverse[order] = np.arange(n_out, dtype=np.int32)
    return RowBuckets(tuple(cols_b), tuple(w_b), tuple(rows_b), jnp.asarray(inverse))


def apply_row_buckets(buckets: RowBuckets, x):
    """``y = S x`` for ``x (n_in, d)`` with ``S`` given as :class:`RowBuckets`; dtype of ``x``.

    Each coordinate column and each entry slot is gathered on its own: 1-D gathers fused with
    the multiply-adds, which XLA keeps in registers (measured 3.5x faster on CPU than one
    ``(R, K)`` gather followed by a reduction, whose temporaries spill out of cache).
    """
    columns = [x[:, j] for j in range(x.shape[1])]
    parts = []
    for c, w in zip(buckets.cols, buckets.weights, strict=True):
        w = w.astype(x.dtype)
        acc = []
        for xj in columns:
            total = w[0] * xj[c[0]]
            for k in range(1, c.shape[0]):
                total = total + w[k] * xj[c[k]]
            acc.append(total)
        parts.append(jnp.stack(acc, axis=1))
    return jnp.concatenate(parts, axis=0)[buckets.inverse]


class StencilArrays(NamedTuple):
    """A stencil's COO triple as device arrays (``rows`` sorted), plus its output size."""

    rows: jax.Array
    cols: jax.Array
    weights: jax.Array


def coo_arrays(stencil: Stencil, *, dtype=None) -> StencilArrays:
    return StencilArrays(
        jnp.asarray(stencil.rows), jnp.asarray(stencil.cols), jnp.asarray(stencil.weights, dtype)
    )


def _coo_product(coo: StencilArrays, x, n_out: int):
    w = coo.weights.astype(x.dtype)
    return jnp.stack(
        [
            jax.ops.segment_sum(
                w * x[coo.cols, j], coo.rows, num_segments=n_out, indices_are_sorted=True
            )
            for j in range(x.shape[1])
        ],
        axis=1,
    )


@jax.custom_jvp
def stencil_product(buckets: RowBuckets, coo: StencilArrays, x):
    """``y = S x``, with ``S`` given both as :class:`RowBuckets` and as its COO triple.

    The value is computed with the fast gather form (:func:`apply_row_buckets`); the tangent
    map with one gather and one sorted segment sum over the COO entries, so that its transpose
    (what ``grad``/``vjp`` run) is one gather and one scatter instead of one scatter per entry
    slot. Differentiable in ``x`` under every transformation; the weights are constants.
    """
    return apply_row_buckets(buckets, x)


@stencil_product.defjvp
def _stencil_product_jvp(primals, tangents):
    buckets, coo, x = primals
    y = apply_row_buckets(buckets, x)
    return y, _coo_product(coo, tangents[2], y.shape[0])


# --- size buckets: one compiled evaluation for many topologies ---------------------------------


def size_bucket(n: int, minimum: int = 8) -> int:
    """The smallest size of the form ``2**e`` or ``3 * 2**(e - 1)`` that is at least ``n``.

    Arrays padded to these sizes (ratio at most 1.5 between neighbours) give a new topology of
    similar size the shapes of the last one, so jitted evaluation and rendering are reused
    instead of recompiled.
    """
    n = max(int(n), int(minimum))
    p = 1 << (n - 1).bit_length()  # power of two >= n
    q = 3 * p // 4
    return q if q >= n else p


_HEADROOM = 1.15
_SEEN_BUCKETS: dict = {}  # kind -> padded size tuples already used (compiled) in this process


def shared_buckets(kind, sizes, *, minimum: int = 8, slack: float = 2.0) -> tuple[int, ...]:
    """Padded sizes for arrays of ``sizes``: a tuple already used for ``kind`` if one fits
    (every entry at least the size and at most ``slack`` times it), else the
    :func:`size_bucket` of each size, remembered for the next call.

    The module-level registry is what keeps an editing session compiled: a mesh that grows
    past a bucket boundary and shrinks back, or a tag that adds a few hundred finest vertices,
    lands on shapes that were compiled before instead of on a fresh neighbouring bucket.
    ``kind`` names the jitted program (and its static settings) the shapes are for.
    """
    need = tuple(max(int(n), int(minimum)) for n in sizes)
    seen = _SEEN_BUCKETS.setdefault(kind, [])
    fits = [c for c in seen if all(n <= b <= slack * n for n, b in zip(need, c, strict=True))]
    if fits:
        return min(fits, key=lambda c: sum(c))
    # New shapes keep some room above the sizes, so the next small growth (a tag adds a few
    # hundred finest vertices) still fits them.
    out = tuple(size_bucket(math.ceil(n * _HEADROOM), minimum) for n in need)
    seen.append(out)
    return out


@functools.lru_cache(maxsize=16)
def _repeated_rows(n_out: int, width: int) -> jax.Array:
    """``repeat(arange(n_out), width)`` on the device, shared by every stencil of that shape."""
    return jax.device_put(np.repeat(np.arange(n_out, dtype=np.int32), width))


def padded_arrays(
    stencil: Stencil, *, n_out: int, cols, width: int, dtype=None
) -> tuple[RowBuckets, StencilArrays]:
    """``stencil`` as one bucket of ``n_out`` rows of ``width`` entries, and the same entries
    as a row-major COO triple (for the tangent map), columns renumbered by ``cols`` (old
    column -> new), padding with weight 0 and column 0.

    The shapes depend only on ``(n_out, width)``, so stencils of different topologies padded
    to the same buckets share one compiled evaluation.
    """
    rows, w = stencil.rows, stencil.weights
    c = np.asarray(cols, dtype=np.int32)[stencil.cols]
    counts = np.bincount(rows, minlength=stencil.shape[0])
    if counts.size and counts.max() > width:
        raise ValueError(f"a stencil row has {counts.max()} entries; `width` is {width}")
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(rows.size) - start[rows]
    ell_c = np.zeros((width, n_out), dtype=np.int32)
    ell_w = np.zeros((width, n_out), dtype=np.float64)
    ell_c[slot, rows] = c
    ell_w[slot, rows] = w
    buckets = RowBuckets(
        (jax.device_put(ell_c),),
        (jax.device_put(ell_w if dtype is None else ell_w.astype(dtype)),),
        (jax.device_put(np.arange(n_out, dtype=np.int32)),),
        jax.device_put(np.arange(n_out, dtype=np.int32)),
    )
    # The same entries, row-major, as the COO triple of the tangent map (rows sorted).
    coo = StencilArrays(
        _repeated_rows(n_out, width),
        jax.device_put(np.ascontiguousarray(ell_c.T).ravel()),
        jax.device_put(np.ascontiguousarray(ell_w.T).ravel().astype(dtype or np.float64)),
    )
    return buckets, coo
