"""Stencils: static sparse linear maps stored as flat COO triples and applied in JAX.

A stencil is data (OpenSubdiv's ``StencilTable``): ``rows``, ``cols``, ``weights`` with rows
sorted, built once in float64 on the host and applied with :func:`jax.ops.segment_sum`, which
differentiates in both operands and works under ``jit``, ``grad``, ``jacfwd`` and ``vmap``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

__all__ = ["Stencil", "RowBuckets", "compose", "apply_stencil", "row_buckets", "apply_row_buckets"]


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


@partial(jax.jit, static_argnames=("n_out",))
def apply_stencil(rows, cols, weights, x, *, n_out: int):
    """``y = S x`` for ``x (n_in, d)``; ``y (n_out, d)`` in the dtype of ``x``."""
    w = weights.astype(x.dtype)
    return jax.ops.segment_sum(
        w[:, None] * x[cols], rows, num_segments=n_out, indices_are_sorted=True
    )


def device_arrays(stencil: Stencil):
    """``(rows, cols, weights)`` as JAX arrays (weights in the widest float JAX allows)."""
    return (jnp.asarray(stencil.rows), jnp.asarray(stencil.cols), jnp.asarray(stencil.weights))


class RowBuckets(NamedTuple):
    """A stencil regrouped for evaluation: rows bucketed by their number of entries.

    Bucket ``b`` holds ``R_b`` rows padded to ``K_b`` entries (padding has weight 0 and column
    0): ``cols[b]``, ``weights[b]`` of shape ``(R_b, K_b)``. The buckets' rows, concatenated,
    are the output rows permuted; ``inverse[i]`` is where output row ``i`` sits. Applying it is
    gathers and a dense reduction (no scatter), which is the fast path on CPU and GPU alike;
    its derivatives are those of gathers, so it differentiates in ``x`` (and in the weights).
    """

    cols: tuple
    weights: tuple
    inverse: jax.Array


def row_buckets(stencil: Stencil, *, multiple: int = 4, dtype=None) -> RowBuckets:
    """Regroup ``stencil``'s rows into :class:`RowBuckets` (host work, once per stencil)."""
    n_out = stencil.shape[0]
    counts = np.bincount(stencil.rows, minlength=n_out)
    width = np.maximum(multiple, -(-counts // multiple) * multiple)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    order = np.argsort(width, kind="stable")
    cols_b, w_b = [], []
    for k in np.unique(width):
        rows_k = order[width[order] == k]
        r = rows_k.size
        offs = np.arange(k)[None, :]
        valid = offs < counts[rows_k][:, None]
        idx = np.where(valid, start[rows_k][:, None] + offs, 0)
        c = np.where(valid, stencil.cols[idx], 0).astype(np.int32)
        w = np.where(valid, stencil.weights[idx], 0.0)
        cols_b.append(jnp.asarray(c.reshape(r, int(k))))
        w_b.append(jnp.asarray(w.reshape(r, int(k)), dtype=dtype))
    inverse = np.empty(n_out, dtype=np.int32)
    inverse[order] = np.arange(n_out, dtype=np.int32)
    return RowBuckets(tuple(cols_b), tuple(w_b), jnp.asarray(inverse))


def apply_row_buckets(buckets: RowBuckets, x):
    """``y = S x`` for ``x (n_in, d)`` with ``S`` given as :class:`RowBuckets`; dtype of ``x``.

    Each coordinate column is gathered on its own (1-D gathers are XLA's fast path on CPU).
    """
    cols = [x[:, j] for j in range(x.shape[1])]
    parts = []
    for c, w in zip(buckets.cols, buckets.weights, strict=True):
        w = w.astype(x.dtype)
        parts.append(jnp.stack([(w * xj[c]).sum(axis=1) for xj in cols], axis=1))
    return jnp.concatenate(parts, axis=0)[buckets.inverse]
