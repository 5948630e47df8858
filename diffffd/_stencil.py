"""Stencils: static sparse linear maps, built on the host and applied in JAX.

A stencil is data (OpenSubdiv's ``StencilTable``), built once in float64 on the host. A
:class:`Factor` is one level's map as blocks of fixed-width rows (what evaluation applies, one
factor after the other, with :func:`factor_product`); a :class:`Stencil` is a composed map as a
COO triple ``rows``, ``cols``, ``weights`` with rows sorted (what host-side sparse work and the
compiled fits use, applied with :func:`jax.ops.segment_sum`). Both differentiate under
``jit``, ``grad``, ``jacfwd`` and ``vmap``. Size buckets (:func:`shared_buckets`) let surfaces
of similar size share one compiled evaluation.
"""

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


class FactorArrays(NamedTuple):
    """A :class:`Factor` on the device: per block, entry-major ``cols``/``weights``
    ``(K_b, R_b)`` for the value and the same entries as a row-major COO triple (block-local
    rows) for the tangent map."""

    cols: tuple
    weights: tuple
    coo: tuple


def factor_arrays(
    factor: Factor, *, rows=None, widths=None, col_map=None, dtype=None
) -> FactorArrays:
    """``factor`` as :class:`FactorArrays`, each block padded to ``rows[b]`` rows of
    ``widths[b]`` entries (weight 0, column 0) and its columns renumbered by ``col_map``
    (old column -> new). Stencils padded to the same sizes share one compiled evaluation."""
    cols_b, w_b, coo_b = [], [], []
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
        mapped = c if col_map is None else np.asarray(col_map, dtype=np.int32)[c]
        cc = np.zeros((kb, rb), dtype=np.int32)
        if k and r:
            # Padding entries (weight 0) repeat the block's own columns (padded slots the row's
            # last entry, padded rows the first rows' entries) rather than all naming column 0:
            # the transpose (a VJP) scatters every entry, and tens of thousands of them onto one
            # element serialize (a padded 1 000-point level-3 VJP took 4x the unpadded one).
            cc[:] = mapped[np.ix_(np.minimum(np.arange(kb), k - 1), np.arange(rb) % r)]
        ww = np.zeros((kb, rb), dtype=dtype or np.float64)
        ww[:k, :r] = w
        cols_b.append(jax.device_put(cc))
        w_b.append(jax.device_put(ww))
        coo_b.append(
            StencilArrays(
                _repeated_rows(rb, kb),
                jax.device_put(np.ascontiguousarray(cc.T).ravel()),
                jax.device_put(np.ascontiguousarray(ww.T).ravel()),
            )
        )
    return FactorArrays(tuple(cols_b), tuple(w_b), tuple(coo_b))


def _ell_apply(cols, weights, x):
    """``sum_k w[k] * x[c[k]]`` per output row, one 1-D gather per coordinate and slot."""
    w = weights.astype(x.dtype)
    acc = []
    for j in range(x.shape[1]):
        xj = x[:, j]
        total = w[0] * _take(xj, cols[0])
        for k in range(1, cols.shape[0]):
            total = total + w[k] * _take(xj, cols[k])
        acc.append(total)
    return jnp.stack(acc, axis=1)


def _take(x, index):
    """``x[index]`` for indices known to be valid (stencil columns, built on the host): no
    clamping in the gather (XLA's CPU gathers with runtime indices clamp each one, which made
    an evaluation with the map passed as an argument twice as slow as with the map baked in
    as a constant)."""
    return x.at[index].get(mode="promise_in_bounds")


def factor_product(arrays: FactorArrays, x):
    """``y = S x`` for a :class:`Factor` given as :class:`FactorArrays`.

    The value is computed with contiguous gathers fused with multiply-adds; the tangent map
    with one gather and one sorted segment sum per block over the same entries, so that its
    transpose (what ``grad``/``vjp`` run) is one gather and one scatter per block instead of
    one scatter per entry slot. Differentiable in ``x`` under every transformation; the
    weights are constants."""
    return _factor_product_jvp_rule()(arrays, x)


def _factor_product_value(arrays: FactorArrays, x):
    parts = [_ell_apply(c, w, x) for c, w in zip(arrays.cols, arrays.weights, strict=True)]
    return jnp.concatenate(parts, axis=0) if len(parts) > 1 else parts[0]


@functools.cache
def _factor_product_jvp_rule():
    """:func:`factor_product` as a ``jax.custom_jvp`` (built on first use: importing this
    module does not import JAX)."""
    f = jax.custom_jvp(_factor_product_value)
    f.defjvp(_factor_product_jvp)
    return f


def _factor_product_jvp(primals, tangents):
    arrays, x = primals
    y = factor_product(arrays, x)
    t = tangents[1]
    parts = [
        _coo_product(coo, t, c.shape[1]) for coo, c in zip(arrays.coo, arrays.cols, strict=True)
    ]
    return y, jnp.concatenate(parts, axis=0) if len(parts) > 1 else parts[0]


def compose(matrices: list[sp.spmatrix]) -> sp.csr_matrix:
    """The product ``M_k ... M_2 M_1`` of ``matrices = [M_1, ..., M_k]`` (applied first to last)."""
    out = sp.csr_matrix(matrices[0])
    for m in matrices[1:]:
        out = sp.csr_matrix(m) @ out
    return out


class StencilArrays(NamedTuple):
    """A stencil's COO triple as device arrays (``rows`` sorted), plus its output size."""

    rows: jax.Array
    cols: jax.Array
    weights: jax.Array


def _coo_product(coo: StencilArrays, x, n_out: int):
    w = coo.weights.astype(x.dtype)
    return jnp.stack(
        [
            jax.ops.segment_sum(
                w * _take(x[:, j], coo.cols), coo.rows, num_segments=n_out, indices_are_sorted=True
            )
            for j in range(x.shape[1])
        ],
        axis=1,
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
_SEEN_BUCKETS: dict = {}  # kind -> padded size tuples already used (compiled) in this process


def shared_buckets(
    kind,
    sizes,
    *,
    minimum: int = 8,
    slack: float = 2.0,
    steps: int = 2,
    headroom: float = _HEADROOM,
) -> tuple[int, ...]:
    """Padded sizes for arrays of ``sizes``: a tuple already used for ``kind`` if one fits
    (every entry at least the size and at most ``slack`` times it), else the
    :func:`size_bucket` of each size, remembered for the next call.

    The module-level registry is what keeps an editing session compiled: a mesh that grows
    past a bucket boundary and shrinks back, or a tag that adds a few hundred finest vertices,
    lands on shapes that were compiled before instead of on a fresh neighbouring bucket.
    ``kind`` names the jitted program (and its static settings) the shapes are for;
    ``steps`` and ``headroom`` choose the grid of new sizes (:func:`size_bucket`) and the room
    kept above the sizes.
    """
    need = tuple(max(int(n), int(minimum)) for n in sizes)
    seen = _SEEN_BUCKETS.setdefault(kind, [])
    fits = [c for c in seen if all(n <= b <= slack * n for n, b in zip(need, c, strict=True))]
    if fits:
        return min(fits, key=lambda c: sum(c))
    # New shapes keep some room above the sizes, so the next small growth (a tag adds a few
    # hundred finest vertices) still fits them.
    out = tuple(size_bucket(math.ceil(n * headroom), minimum, steps=steps) for n in need)
    seen.append(out)
    return out


@functools.lru_cache(maxsize=16)
def _repeated_rows(n_out: int, width: int) -> jax.Array:
    """``repeat(arange(n_out), width)`` on the device, shared by every stencil of that shape."""
    return jax.device_put(np.repeat(np.arange(n_out, dtype=np.int32), width))
