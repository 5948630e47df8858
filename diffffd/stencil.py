"""Stencils: static sparse linear maps stored as flat COO triples and applied in JAX.

A stencil is data (OpenSubdiv's ``StencilTable``): ``rows``, ``cols``, ``weights`` with rows
sorted, built once in float64 on the host and applied with :func:`jax.ops.segment_sum`, which
differentiates in both operands and works under ``jit``, ``grad``, ``jacfwd`` and ``vmap``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

__all__ = ["Stencil", "compose", "apply_stencil"]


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
