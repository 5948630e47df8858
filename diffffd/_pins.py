"""As-rigid-as-possible pins on the control mesh (Sorkine & Alexa 2007, local-global).

Drag some control points (the *pins*) to targets; the others follow as rigidly as the mesh
allows. The energy of control points ``p`` against the rest points ``x`` of the mesh is

    E(p) = sum_f  s_f * a_f * min_{R in SO(2)} ||J_f(p) - R||_F^2,

with ``J_f`` the linear map taking the rest edge vectors of triangle ``f`` onto the posed
ones, ``a_f`` its rest area and ``s_f > 0`` an optional per-triangle *stiffness* ("starch":
large values keep a region rigid, small ones let it give). For one triangle,
``a_f ||J_f - R||_F^2 = 1/2 sum_k cot(theta_k) ||e'_k - R e_k||^2`` over its edges, so this is
libigl's 2D "elements" ARAP energy with cotangent weights.

Each iteration of the local-global solve:

- *local step*: per triangle, the rotation closest to ``J_f`` (the polar factor; in 2D the
  angle ``atan2(J_10 - J_01, J_00 + J_11)``, identity where ``J_f`` is a pure reflection);
- *global step*: the control points minimising ``E`` for those rotations with the pins at their
  targets, a linear solve with the stiffness-weighted cotangent Laplacian ``L`` restricted to the
  free vertices (the pins eliminated). x and y share the matrix; it is prefactored on the host
  once per :class:`Pins` in float64 as one level of nested dissection (dense inverses of
  interior blocks and of the separator's Schur complement, :class:`_FreeSolve`), so an
  iteration is a gather, a scatter and three batched dense products that stay in cache
  (for 1 000 points: 4 blocks of 250 and a separator of about 80, a third of the entries of
  the plain inverse of ``L_ff``). Above 2 000 free vertices (or with ``solver="sparse"``) the
  dense blocks would outgrow the cache, and the solve is a sparse LU of ``L_ff`` on the host
  (SuperLU), called back once per iteration through ``jax.pure_callback`` inside
  ``lax.custom_linear_solve`` (so it still differentiates and batches).

The iterations run in one jitted ``lax.fori_loop``, reused for every new target. Its arrays
(points, triangles, pins, the dense blocks or the sparse triple) are padded to size buckets
shared by the process (:func:`diffffd._stencil.shared_buckets`; a fine grid for the blocks,
whose cost is quadratic; pin counts in steps of 1.5x from 16), so a new pin set of a similar
mesh, with another pin count, reuses the compiled solve: the host LU is found by an integer
key, and what is host-only lives in a field equal for every :class:`Pins` (``_Host``). The
compiled program depends on the bucketed sizes, the dtype, the iteration count and the
number of dense blocks. Prefactoring runs OpenBLAS on one thread (on a loaded 2-core machine
its threads made a 1 000-point setup 15x slower). The result is differentiable in the
targets (and the initial guess) by unrolling the fixed iterations. Pins are control points: for an interpolating vertex
the surface passes through its pin; for a plain Loop vertex the surface only follows it.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import functools
import itertools
import weakref

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg
from jaxtyping import Array, ArrayLike, Float, Int, Real
from scipy.sparse.csgraph import connected_components

from diffffd._errors import PinError
from diffffd._mesh import ControlMesh
from diffffd._stencil import shared_buckets, size_bucket
from diffffd._surface import _pad_rows, _take_rows
from diffffd._typing import ArrayInput

__all__ = ["Pins", "arap_energy"]

# Most matrix entries the prefactored dense global step may hold (8 bytes each in float64).
_MAX_ENTRIES = 40_000_000
# Above this many free vertices, solver="auto" solves the global step with a sparse LU on the
# host (a callback per iteration) instead of dense blocks in JAX (measured crossover ~2 000).
_DENSE_POINTS = 2000

# Number of times the jitted solve has been traced (tests check that new targets never retrace).
_TRACES = {"solve": 0}
# Iterations per step of the compiled loop: two let XLA fuse across an iteration boundary
# (about 20 % faster per update on a 2-core CPU than one) and cost little extra compile time.
_UNROLL = 2


def _triangle_gradients(points: np.ndarray, triangles: np.ndarray):
    """``(H (m, 3, 2), area (m,))`` with ``J_f = P_f @ H_f`` (``P_f``: the ``(2, 3)`` corners)."""
    x = points[triangles]
    E = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]], axis=-1)  # columns are rest edges
    area = 0.5 * np.abs(np.linalg.det(E))
    G = np.linalg.inv(E)  # (m, 2, 2): J = D @ G, D = P @ Q, Q = [[-1, -1], [1, 0], [0, 1]]
    H = np.stack([-G[:, 0] - G[:, 1], G[:, 0], G[:, 1]], axis=1)
    return H, area


def _closest_rotation(J):
    """``(cos, sin)`` of the rotation closest to each ``J (..., 2, 2)`` (identity if none is)."""
    u = J[..., 0, 0] + J[..., 1, 1]
    v = J[..., 1, 0] - J[..., 0, 1]
    norm2 = u * u + v * v
    ok = norm2 > jnp.finfo(J.dtype).tiny
    inv = jax.lax.rsqrt(jnp.where(ok, norm2, 1.0))
    return jnp.where(ok, u * inv, 1.0), jnp.where(ok, v * inv, 0.0)


def _jacobians(points, triangles, H):
    P = points[triangles]  # (m, 3, 2): corner k, coordinate r
    return jnp.einsum("mkr,mkc->mrc", P, H)


@jax.jit
def _energy(points, triangles, H, weight):
    J = _jacobians(points, triangles, H)
    cos, sin = _closest_rotation(J)
    R = jnp.stack([jnp.stack([cos, -sin], -1), jnp.stack([sin, cos], -1)], -2)
    return jnp.sum(weight * jnp.sum((J - R) ** 2, axis=(-2, -1)))


def arap_energy(
    mesh: ControlMesh,
    points: Real[ArrayLike, "n 2"] | ArrayInput,
    *,
    stiffness: Real[ArrayLike, " m"] | ArrayInput | None = None,
) -> Float[Array, ""]:
    """The as-rigid-as-possible energy of ``points`` against the rest points of ``mesh``.

    ``sum_f stiffness_f * rest_area_f * min_R ||J_f - R||_F^2`` (px^2; zero exactly for rigid
    motions of the rest mesh). Differentiable in ``points``.

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> mesh = diffffd.ControlMesh([[0, 0], [10, 0], [10, 10], [0, 10]], [[0, 1, 2], [0, 2, 3]])
        >>> turn = np.array([[0.0, -1.0], [1.0, 0.0]])  # a quarter turn: rigid
        >>> print(round(float(diffffd.arap_energy(mesh, mesh.points @ turn.T + 5)), 4))
        0.0
        >>> print(round(float(diffffd.arap_energy(mesh, mesh.points * [2.0, 1.0])), 2))  # stretched
        100.0
    """
    H, area = _triangle_gradients(mesh.points, mesh.triangles)
    weight = area * _as_stiffness(stiffness, mesh.n_triangles)
    pts = jnp.asarray(points)
    if pts.shape != (mesh.n_points, 2):
        raise PinError(
            f"`points` must have shape ({mesh.n_points}, 2), one row per control point; "
            f"got {pts.shape}."
        )
    dt = pts.dtype if jnp.issubdtype(pts.dtype, jnp.floating) else jnp.result_type(float)
    return _energy(
        pts.astype(dt), jnp.asarray(mesh.triangles), jnp.asarray(H, dt), jnp.asarray(weight, dt)
    )


def _as_pins(pins, mesh: ControlMesh) -> np.ndarray:
    n = mesh.n_points
    if isinstance(pins, str):
        if pins != "interpolating":
            raise PinError(
                f'`pins` must be vertex indices or "interpolating"; got the string {pins!r}.'
            )
        if not mesh.interpolating:
            raise PinError(
                '`pins="interpolating"` but the mesh has no interpolating vertex; tag some with '
                "`set_interpolating` or pass vertex indices."
            )
        return np.asarray(mesh.interpolating, dtype=np.int64)
    arr = np.asarray(pins)
    if arr.ndim != 1 or not (arr.size == 0 or np.issubdtype(arr.dtype, np.integer)):
        raise PinError(
            f"`pins` must be a 1-D sequence of integer vertex indices; got {np.asarray(pins)!r}."
        )
    if arr.size == 0:
        raise PinError("`pins` is empty; pin at least one vertex (one per mesh component).")
    arr = arr.astype(np.int64)
    bad = (arr < 0) | (arr >= n)
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        raise PinError(
            f"`pins` entry {j} is vertex {int(arr[j])}, which does not exist; valid vertices are "
            f"0..{n - 1}.",
            vertex=int(arr[j]),
        )
    seen: dict[int, int] = {}
    for j, v in enumerate(arr.tolist()):
        if v in seen:
            raise PinError(
                f"`pins` lists vertex {v} twice (entries {seen[v]} and {j}); pin each vertex once.",
                vertex=v,
            )
        seen[v] = j
    return arr


def _as_stiffness(stiffness, m: int) -> np.ndarray:
    if stiffness is None:
        return np.ones(m)
    try:
        s = np.asarray(stiffness, dtype=np.float64)
    except (TypeError, ValueError):
        raise PinError("`stiffness` must be numeric, one positive weight per triangle.") from None
    if s.ndim == 0:
        s = np.full(m, float(s))
    if s.shape != (m,):
        raise PinError(
            f"`stiffness` must have shape ({m},), one weight per control triangle; got {s.shape}."
        )
    bad = ~(np.isfinite(s) & (s > 0))
    if bad.any():
        f = int(np.flatnonzero(bad)[0])
        raise PinError(
            f"`stiffness` of triangle {f} is {s[f]}; stiffness must be finite and positive "
            "(1 is the default; use a small value such as 1e-3 for a soft region)."
        )
    return s


def _bisect(points: np.ndarray, parts: int) -> np.ndarray:
    """Labels ``0..parts-1`` (``parts`` a power of 2): recursive median cuts, longer side first."""
    label = np.zeros(points.shape[0], dtype=np.int64)

    def split(idx: np.ndarray, first: int, count: int) -> None:
        if count == 1 or idx.size == 0:
            label[idx] = first
            return
        p = points[idx]
        axis = int(np.argmax(np.ptp(p, axis=0)))
        order = idx[np.argsort(p[:, axis], kind="stable")]
        half = order.size // 2
        split(order[:half], first, count // 2)
        split(order[half:], first + count // 2, count // 2)

    split(np.arange(points.shape[0]), 0, parts)
    return label


@functools.cache
def _openblas_thread_setters() -> tuple:
    """``openblas_set_num_threads_local`` of every OpenBLAS loaded in this process (Linux;
    NumPy and SciPy each bring one), or nothing where there is none or it is older."""
    try:
        with open("/proc/self/maps") as maps:
            paths = sorted({ln.split()[-1] for ln in maps if "openblas" in ln.lower()})
    except OSError:
        return ()
    setters = []
    for path in paths:
        try:
            fn = ctypes.CDLL(path).openblas_set_num_threads_local
        except (OSError, AttributeError):
            continue
        fn.argtypes, fn.restype = [ctypes.c_int], ctypes.c_int
        setters.append(fn)
    return tuple(setters)


@contextlib.contextmanager
def _one_blas_thread():
    """OpenBLAS on one thread (in this thread) while the solve is prefactored: its small dense
    products and SuperLU's triangular solves gain nothing from threads, and on a loaded
    2-core machine the threads waiting for each other made a 1 000-point setup 15x slower
    (0.8 s against 45 ms)."""
    setters = _openblas_thread_setters()
    previous = [fn(1) for fn in setters]
    try:
        yield
    finally:
        for fn, n in zip(setters, previous, strict=True):
            fn(n)


_HOST_LUS: weakref.WeakValueDictionary = weakref.WeakValueDictionary()  # key -> live host LU
_HOST_KEYS = itertools.count(1)


class _HostLU:
    """``L_ff^-1`` by a sparse LU on the host (scipy SuperLU), callable on ``(..., n, r)``.

    Also factors the dense blocks of :class:`_FreeSolve`: on a busy 2-core machine SuperLU is
    5-20x faster there than a threaded LAPACK Cholesky.

    Registered under an integer ``key`` (while alive) that a compiled solve receives as an
    array: the callback finds the LU by it, so one compiled program serves every :class:`Pins`.
    """

    def __init__(self, L_ff: sp.csr_matrix):
        self.n = L_ff.shape[0]
        self.lu = scipy.sparse.linalg.splu(
            sp.csc_matrix(L_ff),
            permc_spec="MMD_AT_PLUS_A",
            diag_pivot_thresh=0.0,
            options={"SymmetricMode": True},
        )
        self.key = next(_HOST_KEYS)
        _HOST_LUS[self.key] = self

    def __call__(self, b):
        b = np.asarray(b)
        if b.size == 0:
            return np.zeros_like(b)
        batch, r = int(np.prod(b.shape[:-2])), b.shape[-1]
        cols = np.moveaxis(b.reshape(batch, self.n, r), 0, 1).reshape(self.n, batch * r)
        with _one_blas_thread():
            x = self.lu.solve(np.ascontiguousarray(cols, np.float64))
        x = np.moveaxis(x.reshape(self.n, batch, r), 1, 0).reshape(b.shape)
        return x.astype(b.dtype)


def _host_callback(key, rhs):
    """``L_ff^-1`` of the first ``n`` rows of ``rhs (..., size, r)`` (zeros below) by the host
    LU registered under ``key`` (one integer, broadcast under ``vmap``)."""
    lu = _HOST_LUS[int(np.asarray(key).ravel()[0])]
    rhs = np.asarray(rhs)
    out = np.zeros_like(rhs)
    out[..., : lu.n, :] = lu(rhs[..., : lu.n, :])
    return out


def _separator(label: np.ndarray, row: np.ndarray, col: np.ndarray, nf: int) -> np.ndarray:
    """A vertex cover of the edges ``(row, col)`` that join different parts (vectorized).

    Of each cut edge the endpoint in the lower-numbered part (``low``); then a vertex is
    dropped again if it is redundant (its every cut edge's other endpoint is in the cover) and
    none of those other endpoints is redundant itself (so it stays): no edge is left uncovered.
    """
    cut = label[row] != label[col]
    u, v = row[cut], col[cut]
    first = label[u] < label[v]
    low, high = np.where(first, u, v), np.where(first, v, u)
    sep = np.zeros(nf, dtype=bool)
    sep[low] = True
    needed = np.zeros(nf, dtype=bool)
    needed[low[~sep[high]]] = True
    redundant = sep & ~needed
    blocked = np.zeros(nf, dtype=bool)
    blocked[low[redundant[high]]] = True
    return sep & ~(redundant & ~blocked)


@dataclasses.dataclass(frozen=True)
class _FreeSolve:
    """The global step's solve ``L_ff x = b`` as one level of nested dissection, prefactored.

    The free vertices are cut into ``parts`` blocks of at most ``s`` interior vertices that share
    no edge, plus a separator of ``c`` vertices (one endpoint of every cut edge). With
    ``W_k = L_kk^-1 L_kc`` and the Schur complement ``S = L_cc - sum_k L_ck W_k``:
    ``x_c = S^-1 (b_c - sum_k W_k^T b_k)``, ``x_k = L_kk^-1 b_k - W_k x_c``. All blocks are dense
    float64 inverses, so a solve is three batched products; the entries held,
    ``parts s^2 + 2 parts s c + c^2`` (``W`` is kept transposed too: XLA's CPU products are slow
    when they contract the leading axis), are a fraction of the ``n_free^2`` of a plain inverse
    (so the products stay in cache). ``parts = 1`` is the plain dense inverse.

    Layout: values live in ``size = parts * s + c`` slots (block ``k`` at ``k s``, padded; the
    separator last); ``position[j]`` is the slot of free vertex ``free[j]``.
    """

    position: np.ndarray
    size: int
    block_inverse: np.ndarray  # (parts, s, s)
    separator_coupling: np.ndarray  # (parts, s, c): W_k
    schur_inverse: np.ndarray  # (c, c)
    pin_coupling: np.ndarray  # (size, k): L_ff^-1 L_fp in the layout
    host: _HostLU | None = None  # sparse mode: the host LU (then the blocks are empty)
    sparse: tuple = ()  # sparse mode: (rows, cols, values) of L_ff

    @staticmethod
    def build(L, free: np.ndarray, pinned: np.ndarray, points: np.ndarray, solver: str = "auto"):
        nf = free.size
        L_ff = L[free][:, free].tocsr()
        L_fp = L[free][:, pinned].toarray()
        if solver == "sparse" or (solver == "auto" and nf > _DENSE_POINTS):
            host = _HostLU(L_ff)
            coo = L_ff.tocoo()
            empty = np.zeros((0, 0, 0))
            return _FreeSolve(
                np.arange(nf),
                nf,
                empty,
                empty,
                np.zeros((0, 0)),
                host(L_fp),
                host,
                (coo.row, coo.col, coo.data),
            )
        coo = sp.triu(L_ff, k=1).tocoo()
        best = None
        for parts in (1, 2, 4, 8, 16, 32, 64):
            if parts > 1 and nf < 128 * parts:
                break
            label = _bisect(points[free], parts)
            sep = _separator(label, coo.row, coo.col, nf)
            counts = np.bincount(label[~sep], minlength=parts)
            s_, c_ = int(counts.max(initial=0)), int(sep.sum())
            cost = parts * s_ * s_ + 2 * parts * s_ * c_ + c_ * c_
            if best is None or cost < best[0]:
                best = (cost, parts, label, sep, s_, c_)
        cost, parts, label, sep, s_, c_ = best
        if cost > _MAX_ENTRIES:
            raise PinError(
                f"the prefactored dense ARAP solve of this mesh would hold {cost:,} matrix "
                f'entries (more than {_MAX_ENTRIES:,}); use solver="sparse" (or "auto").'
            )
        position = np.empty(nf, dtype=np.int64)
        members = []
        for k in range(parts):
            idx = np.flatnonzero((label == k) & ~sep)
            members.append(idx)
            position[idx] = k * s_ + np.arange(idx.size)
        sep_idx = np.flatnonzero(sep)
        position[sep_idx] = parts * s_ + np.arange(c_)
        size = parts * s_ + c_

        L_fc = L_ff[:, sep_idx].tocsr()
        schur = L_fc[sep_idx].toarray()
        blocks = np.zeros((parts, s_, s_))
        W = np.zeros((parts, s_, c_))
        for k, idx in enumerate(members):
            if idx.size:
                L_kc = L_fc[idx].toarray()
                # One solve per block: its inverse and W_k together.
                both = _HostLU(L_ff[idx][:, idx])(np.hstack([np.eye(idx.size), L_kc]))
                inv = both[:, : idx.size]
                blocks[k, : idx.size, : idx.size] = 0.5 * (inv + inv.T)
                W[k, : idx.size] = both[:, idx.size :]
                schur -= L_kc.T @ W[k, : idx.size]
        if c_:
            schur_inverse = _HostLU(sp.csr_matrix(schur))(np.eye(c_))
            schur_inverse = 0.5 * (schur_inverse + schur_inverse.T)
        else:
            schur_inverse = np.zeros((0, 0))
        solve = _FreeSolve(position, size, blocks, W, schur_inverse, np.zeros((size, 0)))
        rhs = np.zeros((size, pinned.size))
        rhs[position] = L_fp
        return dataclasses.replace(solve, pin_coupling=solve.apply_numpy(rhs))

    def apply_numpy(self, b: np.ndarray) -> np.ndarray:
        """``L_ff^-1 b`` for ``b (size, r)`` in the layout (host, float64)."""
        parts, s_, _ = self.block_inverse.shape
        bi = b[: parts * s_].reshape(parts, s_, -1)
        W = self.separator_coupling
        xc = self.schur_inverse @ (b[parts * s_ :] - np.einsum("ksc,ksr->cr", W, bi))
        xi = np.einsum("kij,kjr->kir", self.block_inverse, bi) - W @ xc
        return np.concatenate([xi.reshape(parts * s_, -1), xc])

    def padded(self, kind: tuple, sizes: tuple[int, ...]) -> tuple[_FreeSolve, tuple]:
        """This solve with its blocks padded to the sizes :func:`shared_buckets` gives for
        ``kind`` and ``sizes + (s, c)`` (dense) or ``sizes + (size, nnz)`` (sparse), and the
        padded sizes. Padding holds zeros: padded slots receive nothing and give nothing."""
        k = self.pin_coupling.shape[1]
        if self.host is not None:
            rows, cols, values = self.sparse
            out = _buckets(kind, sizes + (self.size, values.size))
            size_b, z_b = out[-2:]
            pin = np.zeros((size_b, out[2]))
            pin[: self.size, :k] = self.pin_coupling
            triple = tuple(np.pad(a, (0, z_b - a.size)) for a in (rows, cols, values))
            return dataclasses.replace(self, size=size_b, pin_coupling=pin, sparse=triple), out
        parts, s_, c_ = self.separator_coupling.shape
        out = _buckets(kind, sizes + (s_, c_))
        s_b, c_b = out[-2:]
        slots = np.arange(self.size)
        in_block = slots < parts * s_
        remap = np.where(
            in_block,
            (slots // max(s_, 1)) * s_b + slots % max(s_, 1),
            parts * s_b + slots - parts * s_,
        )
        size_b = parts * s_b + c_b
        blocks = np.zeros((parts, s_b, s_b))
        blocks[:, :s_, :s_] = self.block_inverse
        W = np.zeros((parts, s_b, c_b))
        W[:, :s_, :c_] = self.separator_coupling
        schur = np.zeros((c_b, c_b))
        schur[:c_, :c_] = self.schur_inverse
        pin = np.zeros((size_b, out[2]))
        pin[remap, :k] = self.pin_coupling
        solve = _FreeSolve(remap[self.position], size_b, blocks, W, schur, pin)
        return solve, out


def _buckets(kind, sizes):
    """Padded sizes for the solve: a fine grid without headroom (the dense blocks cost the
    square of their size), reusing an earlier tuple at most 1.5 times as large."""
    return shared_buckets(kind, sizes, slack=1.5, steps=8, headroom=1.0)


def _apply_free_solve(pins: Pins, b):
    """``L_ff^-1 b`` for ``b (size, 2)`` in the layout of :class:`_FreeSolve` (JAX)."""
    parts, s_, c_ = pins.separator_coupling.shape
    W = pins.separator_coupling.reshape(parts * s_, c_)
    bi = b[: parts * s_]
    xc = pins.schur_inverse @ (b[parts * s_ :] - pins.separator_coupling_t @ bi)
    yi = jnp.einsum("kij,kjr->kir", pins.block_inverse, bi.reshape(parts, s_, 2))
    return jnp.concatenate([yi.reshape(parts * s_, 2) - W @ xc, xc])


def _sparse_free_solve(pins: Pins, b):
    """``L_ff^-1 b`` by the host LU, as a linear solve JAX can differentiate and batch."""
    rows, cols, values = pins.sparse_rows, pins.sparse_cols, pins.sparse_values

    def matvec(x):
        return jax.ops.segment_sum(values[:, None] * x[cols], rows, num_segments=x.shape[0])

    def solve(_, rhs):
        shape = jax.ShapeDtypeStruct(rhs.shape, rhs.dtype)
        return jax.pure_callback(
            _host_callback, shape, pins.host_key, rhs, vmap_method="broadcast_all"
        )

    return jax.lax.custom_linear_solve(matvec, b, solve, symmetric=True)


class _Host:
    """What a :class:`Pins` knows on the host and its compiled solve does not depend on: the
    pins, the point count and the sparse LU (kept alive here; the solve finds it by its key).

    Every ``_Host`` equals every other, so that Pins of the same padded sizes share one
    compiled solve (a static field is part of the compilation key).
    """

    def __init__(self, pins: tuple[int, ...], n_points: int, lu: _HostLU | None):
        self.pins, self.n_points, self.lu = pins, n_points, lu

    def __eq__(self, other) -> bool:
        return isinstance(other, _Host)

    def __hash__(self) -> int:
        return hash(_Host)


def _components_check(mesh: ControlMesh, pinned: np.ndarray) -> None:
    n, tri = mesh.n_points, mesh.triangles
    graph = sp.coo_matrix(
        (np.ones(tri.size), (tri.ravel(), tri[:, [1, 2, 0]].ravel())), shape=(n, n)
    )
    n_comp, label = connected_components(graph, directed=False)
    if n_comp > 1:
        pinned_comp = np.zeros(n_comp, dtype=bool)
        pinned_comp[label[pinned]] = True
        if not pinned_comp.all():
            c = int(np.flatnonzero(~pinned_comp)[0])
            v = int(np.flatnonzero(label == c)[0])
            raise PinError(
                f"the mesh component containing vertex {v} has no pin, so it could drift "
                "anywhere; pin one of its vertices.",
                vertex=v,
            )


def _check_options(mesh, iterations, solver, dtype):
    if not isinstance(mesh, ControlMesh):
        raise PinError(f"`mesh` must be a ControlMesh; got {type(mesh).__name__}.")
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)):
        raise PinError(f"`iterations` must be a non-negative int; got {iterations!r}.")
    if iterations < 0:
        raise PinError(f"`iterations` must be a non-negative int; got {iterations}.")
    if solver not in ("auto", "dense", "sparse"):
        raise PinError(f'`solver` must be "auto", "dense" or "sparse"; got {solver!r}.')
    dt = jnp.dtype(jnp.result_type(float) if dtype is None else dtype)
    if not jnp.issubdtype(dt, jnp.floating):
        raise PinError(f"`dtype` must be a floating dtype; got {dt}.")
    return jnp.dtype(jax.dtypes.canonicalize_dtype(dt))


class Pins(eqx.Module):
    """A prefactored as-rigid-as-possible solve with some control points pinned.

    Args:
        mesh: the control mesh; its points are the rest shape.
        pins: vertex indices to pin, or ``"interpolating"`` for the mesh's interpolating
            vertices (in the order of ``mesh.interpolating``). Every connected component of the
            mesh needs at least one pin.
        stiffness: ``(m,)`` positive weight per control triangle (or one scalar); default 1.
        iterations: local-global iterations per call (fixed, so calls cost the same).
        solver: the global step's prefactored solve: ``"dense"`` (dense blocks in JAX, see
            :class:`_FreeSolve`; fastest up to about 2 000 free vertices), ``"sparse"`` (a
            sparse LU on the host, called back once per iteration; larger meshes) or
            ``"auto"`` (default: dense up to 2 000 free vertices).
        dtype: floating dtype of the solve (default: JAX's default float).

    Calling ``pins(targets)`` with ``targets (k, 2)`` (pixels, one row per pin, in the order of
    ``pins.pins``) returns the control points ``(n, 2)``, every pin exactly at its target. The
    first local step runs on ``initial`` (default: the rest shape, whose rotations are all the
    identity, so the first global step is the Laplacian-editing solution and translations of
    all pins come out exact); pins enter in the global steps. Pass ``initial=`` (e.g. the
    previous result while dragging) to warm-start. ``iterations=0`` returns ``initial`` with
    the pins moved. Differentiable in ``targets`` and ``initial``.

    Raises:
        PinError: for bad pins, stiffness or targets; the message names the entry and the fix.

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> mesh = diffffd.ControlMesh(
        ...     [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [0.0, 1.0], [1.0, 1.0], [2.0, 1.0]],
        ...     [[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4]],
        ... )
        >>> pins = diffffd.Pins(mesh, [0, 3])
        >>> shifted = pins(np.array([[5.0, 0.0], [5.0, 1.0]]))  # move the left side by 5 px
        >>> np.round(np.asarray(shifted), 6)[:, 0].tolist()
        [5.0, 6.0, 7.0, 5.0, 6.0, 7.0]
        >>> float(pins.energy(shifted)) < 1e-12
        True
    """

    iterations: int = eqx.field(static=True)
    sparse: bool = eqx.field(static=True)
    host: _Host = eqx.field(static=True)
    pinned: Int[Array, " kb"]
    rest: Float[Array, "nb 2"]
    triangles: Int[Array, "mb 3"]
    gradients: Float[Array, "mb 3 2"]
    weight: Float[Array, " mb"]
    corner_slot: Int[Array, "mb 3"]
    block_inverse: Float[Array, "b s s"]
    separator_coupling: Float[Array, "b s c"]
    separator_coupling_t: Float[Array, "c bs"]
    schur_inverse: Float[Array, "c c"]
    pin_coupling: Float[Array, "l kb"]
    assemble: Int[Array, " nb"]
    sparse_rows: Int[Array, " z"]
    sparse_cols: Int[Array, " z"]
    sparse_values: Float[Array, " z"]
    host_key: Int[Array, ""]

    def __init__(
        self,
        mesh: ControlMesh,
        pins: Int[ArrayLike, " k"] | ArrayInput | str,
        *,
        stiffness: Real[ArrayLike, " m"] | ArrayInput | None = None,
        iterations: int = 10,
        solver: str = "auto",
        dtype=None,
    ):
        dt = _check_options(mesh, iterations, solver, dtype)
        n, m = mesh.n_points, mesh.n_triangles
        pinned = _as_pins(pins, mesh)
        weight = _as_stiffness(stiffness, m)
        tri = mesh.triangles
        H, area = _triangle_gradients(mesh.points, tri)
        weight = weight * area
        _components_check(mesh, pinned)
        is_pin = np.zeros(n, dtype=bool)
        is_pin[pinned] = True
        free = np.flatnonzero(~is_pin)

        # Stiffness-weighted cotangent Laplacian L = sum_f w_f H_f H_f^T (x and y share it).
        block = weight[:, None, None] * np.einsum("mkc,mlc->mkl", H, H)
        rows = np.repeat(tri, 3, axis=1).ravel()
        cols = np.tile(tri, (1, 3)).ravel()
        L = sp.csr_matrix((block.ravel(), (rows, cols)), shape=(n, n))
        with _one_blas_thread():  # the dense products of the build too
            unpadded = _FreeSolve.build(L, free, pinned, mesh.points, solver)
        # Every array padded to size buckets shared by the process (as the surface's): a new
        # pin set of a similar mesh, with another pin count, reuses the compiled solve. One
        # padded vertex at least: padded pins write there. Padded triangles have weight 0.
        mode = "sparse" if unpadded.host is not None else "dense"
        kind = ("pins", mode, unpadded.block_inverse.shape[0], int(iterations), dt.name)
        sizes = (n + 1, m, size_bucket(pinned.size, 16))  # pin counts in coarse steps
        solve, (n_b, m_b, k_b, *_) = unpadded.padded(kind, sizes)
        size = solve.size

        slot = np.full(n_b, size, dtype=np.int64)  # pinned corners go to a dropped slot
        slot[free] = solve.position
        corner_slot = np.full((m_b, 3), size, dtype=np.int64)
        corner_slot[:m] = slot[tri]
        assemble = np.zeros(n_b, dtype=np.int64)  # full = concat(layout, targets)[assemble]
        assemble[free] = solve.position
        assemble[pinned] = size + np.arange(pinned.size)
        W = solve.separator_coupling

        def dev(a, rows=None, dtype=dt, fill=0):
            a = np.asarray(a)
            if rows is not None and rows > a.shape[0]:
                extra = np.full((rows - a.shape[0],) + a.shape[1:], fill, dtype=a.dtype)
                a = np.concatenate([a, extra])
            return jax.device_put(np.ascontiguousarray(a, dtype=dtype))

        i32 = np.int32
        self.iterations = int(iterations)
        self.sparse = mode == "sparse"
        self.host = _Host(tuple(int(v) for v in pinned), n, solve.host)
        self.pinned = dev(pinned, k_b, i32, fill=n)  # padded pins write to padded vertex n
        self.rest = dev(mesh.points, n_b)
        self.triangles = dev(tri, m_b, i32)
        self.gradients = dev(H, m_b)
        self.weight = dev(weight, m_b)
        self.corner_slot = dev(corner_slot, None, i32)
        self.block_inverse = dev(solve.block_inverse)
        self.separator_coupling = dev(W)
        self.separator_coupling_t = dev(W.reshape(W.shape[0] * W.shape[1], W.shape[2]).T)
        self.schur_inverse = dev(solve.schur_inverse)
        self.pin_coupling = dev(solve.pin_coupling)
        self.assemble = dev(assemble, None, i32)
        r, c, v = solve.sparse or (np.zeros(0), np.zeros(0), np.zeros(0))
        self.sparse_rows, self.sparse_cols = dev(r, None, i32), dev(c, None, i32)
        self.sparse_values = dev(v)
        self.host_key = dev(0 if solve.host is None else solve.host.key, None, i32)

    @property
    def pins(self) -> tuple[int, ...]:
        """The pinned vertices, in the order of the rows of ``targets``."""
        return self.host.pins

    @property
    def n_points(self) -> int:
        return self.host.n_points

    @property
    def host_solve(self) -> _HostLU | None:
        """The host sparse LU of the global step (``solver="sparse"``), else ``None``."""
        return self.host.lu

    def __call__(
        self,
        targets: Real[ArrayLike, "k 2"] | ArrayInput,
        *,
        initial: Real[ArrayLike, "n 2"] | ArrayInput | None = None,
    ) -> Float[Array, "n 2"]:
        targets = self._checked("targets", targets, (len(self.pins), 2))
        if initial is None:
            initial = self.rest
        else:
            initial = _pad_rows(self._checked("initial", initial, None), self.rest.shape[0], 0.0)
        targets = _pad_rows(targets, self.pinned.shape[0], 0.0)
        return _take_rows(_solve(self, targets, initial), self.n_points)

    def energy(self, points: Real[ArrayLike, "n 2"] | ArrayInput) -> Float[Array, ""]:
        """The (stiffness-weighted) ARAP energy of control points ``points (n, 2)``, px^2."""
        pts = _pad_rows(self._checked("points", points, None), self.rest.shape[0], 0.0)
        return _energy(pts, self.triangles, self.gradients, self.weight)

    def _checked(self, name: str, value, shape) -> Float[ArrayLike, "*dims"]:
        shape = (self.n_points, 2) if shape is None else shape
        what = "one row per pin" if name == "targets" else "one row per control point"
        if isinstance(value, jax.core.Tracer):
            arr = value
        else:
            try:
                arr = value if isinstance(value, jax.Array) else np.asarray(value, np.float64)
            except (TypeError, ValueError):
                raise PinError(f"`{name}` must be a numeric array of shape {shape}.") from None
        if tuple(arr.shape) != shape:
            raise PinError(f"`{name}` must have shape {shape}, {what}; got {tuple(arr.shape)}.")
        if not isinstance(arr, jax.core.Tracer):
            finite = np.isfinite(np.asarray(arr))
            if not finite.all():
                j = int(np.flatnonzero(~finite.all(axis=1))[0])
                who = f"pin of vertex {self.pins[j]}" if name == "targets" else f"vertex {j}"
                raise PinError(
                    f"`{name}` row {j} ({who}) is not finite: {np.asarray(arr)[j].tolist()}; "
                    "give finite pixel coordinates."
                )
        if isinstance(arr, np.ndarray):  # jit takes NumPy input directly (cheaper than a copy)
            return arr.astype(self.rest.dtype, copy=False)
        return arr.astype(self.rest.dtype)


@jax.jit
def _solve(pins: Pins, targets, initial):
    _TRACES["solve"] += 1
    tri, H, w = pins.triangles, pins.gradients, pins.weight
    size = pins.pin_coupling.shape[0]
    offset = -pins.pin_coupling @ targets  # the pins' pull on the free vertices, fixed

    def step(_, points):
        J = _jacobians(points, tri, H)
        cos, sin = _closest_rotation(J)
        hx, hy = H[..., 0], H[..., 1]  # right-hand side w_f R_f h_fk per corner (m, 3, 2)
        rhs = jnp.stack(
            [cos[:, None] * hx - sin[:, None] * hy, sin[:, None] * hx + cos[:, None] * hy], -1
        )
        rhs = rhs * w[:, None, None]
        b = jax.ops.segment_sum(
            rhs.reshape(-1, 2), pins.corner_slot.reshape(-1), num_segments=size + 1
        )[:size]
        if pins.sparse:
            free_points = _sparse_free_solve(pins, b) + offset
        else:
            free_points = _apply_free_solve(pins, b) + offset
        return jnp.concatenate([free_points, targets])[pins.assemble]

    if pins.iterations == 0:
        return initial.at[pins.pinned].set(targets)
    return jax.lax.fori_loop(0, pins.iterations, step, initial, unroll=_UNROLL)
