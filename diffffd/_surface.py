"""The limit surface of a control mesh: built once per topology, evaluated in JAX for any pose.

``Surface(mesh, levels=L)`` inserts the ghost points (:mod:`diffffd._ghosts`), refines the
extended mesh ``L`` times (:mod:`diffffd._topology`), and composes the Loop level matrices and the
limit masks (:mod:`diffffd._loop`) into two static stencils (:mod:`diffffd._stencil`):

    positions = S @ [points; ghosts(points, tension, normal)]

``evaluate`` is one jitted function shared by every surface; new points, tensions or normals
never retrace it. Its arrays (control points, tags, ghosts, the stencil as one fixed-width
bucket of rows) are padded to size buckets shared by the whole process
(:func:`diffffd._stencil.shared_buckets`), so a new topology of similar size -- the next edit
in an editor -- reuses the compiled evaluation instead of recompiling. A concrete pose
on the CPU (not traced: no ``jit``, ``grad`` or ``vmap`` around the call) is evaluated on the
host instead, by one ``scipy.sparse`` product of the composed stencil, where the surface has
it (up to 16 384 finest vertices composed at once, up to 300 000 in a background thread from
the third call): no XLA dispatch, and faster than XLA's gathers on this CPU. It works under
``jax.grad``, ``jax.jacfwd`` and ``jax.vmap`` and is differentiable in ``points``,
``tension`` and ``normal``.

Every valid mesh subdivides: where the rest surface folds (a raw Delaunay net's border
slivers), the surface still builds and lists the folded control triangles in ``rest_folds``;
what textures from the rest pose refuses it (:meth:`Surface.check_rest`). Tagged vertices whose
default ghosts would fold the rest surface get a smaller rest spread (docs/method.md §Ghosts,
invariant rest-pose). ``Surface.folds(positions)`` lists the inverted finest triangles of a pose.

Finest vertex ``i`` is control vertex ``i`` for ``i < n`` (then the ghosts, then the edge points
of each level, see :mod:`diffffd._topology`); finest triangle ``F`` descends from control triangle
``surface.face_parent[F]``.
"""

from __future__ import annotations

import contextlib
import functools
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from jaxtyping import Float, Int, Real

from diffffd._checks import checked_finite, checked_tension
from diffffd._errors import GhostError, MeshError
from diffffd._ghosts import (
    GhostLayout,
    build_ghost_layout,
    ghost_positions,
    interior_frames,
)
from diffffd._lazy import jax_loaded, lazy
from diffffd._loop import limit_factor, subdivision_factor
from diffffd._mesh import ControlMesh, corner_angles, signed_areas
from diffffd._stencil import (
    Factor,
    FactorArrays,
    Padding,
    Stencil,
    compose,
    factor_arrays,
    factor_product,
    shared_buckets,
    transposed_sizes,
)
from diffffd._topology import Topology, boundary_loops
from diffffd._typing import AnyArray, ArrayInput

# Imported on first use: building a surface and evaluating it on the host need no JAX.
jax, jnp = lazy("jax"), lazy("jax.numpy")

__all__ = ["Surface", "SurfaceMap", "evaluate_map"]

_MAX_LEVELS = 8
_MAX_SHRINK = 5  # the rest ghost spread is halved at most this many times (down to 1/32)


class _GhostArrays(NamedTuple):
    border_slot: jax.Array
    border_p: jax.Array
    border_a: jax.Array
    border_b: jax.Array
    interior_slot: jax.Array
    interior_p: jax.Array
    spoke_islot: jax.Array
    spoke_p: jax.Array
    spoke_q: jax.Array
    spoke_w: jax.Array
    spoke_se: jax.Array
    border_spread: jax.Array


@contextlib.contextmanager
def _no_hugepages():
    """NumPy's transparent-huge-page advice off while a surface is built.

    NumPy asks the kernel for huge pages for every array of 4 MiB or more; where the kernel
    compacts memory to serve that advice (``transparent_hugepage/defrag = madvise``, a common
    default), the first build of a large surface in a process spent more time in the kernel
    than computing (10 000 points at level 4 on this machine: 4.0 s wall, 3.6 s of it system
    time, against 2.0 s without the advice). The build's arrays are short-lived temporaries,
    which gain nothing from huge pages.
    """
    core = getattr(np, "_core", None) or np.core
    setter = getattr(core.multiarray, "_set_madvise_hugepage", None)
    if setter is None:
        yield
        return
    with _HUGEPAGE_LOCK:  # builds in several threads: the first in turns it off, the last on
        if _HUGEPAGE_DEPTH[0] == 0:
            _HUGEPAGE_DEPTH[1] = setter(False)
        _HUGEPAGE_DEPTH[0] += 1
    try:
        yield
    finally:
        with _HUGEPAGE_LOCK:
            _HUGEPAGE_DEPTH[0] -= 1
            if _HUGEPAGE_DEPTH[0] == 0:
                setter(_HUGEPAGE_DEPTH[1])


_HUGEPAGE_LOCK = threading.Lock()
_HUGEPAGE_DEPTH = [0, True]  # builds running, NumPy's setting before the first of them


def _fold_mask(points: np.ndarray, positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Triangles inverted or flat at ``positions``: signed area at most ``1e-14 scale^2``,
    ``scale`` the larger side of the control ``points``' bounding box (docs/method.md §Rest
    spread and folds)."""
    scale = float(np.ptp(points, axis=0).max())
    return signed_areas(positions, triangles) <= 1e-14 * scale * scale


def _untagged(mesh: ControlMesh) -> ControlMesh:
    return mesh.replace(interpolating=(), tension=None, normal=None)


def _tags_near_triangles(mesh: ControlMesh) -> list[list[int]]:
    """Per control triangle, the tagged vertices among its corners and their neighbours
    (corners first): the ghosts that can move its rest surface."""
    tags = set(mesh.interpolating)
    tri = mesh.triangles
    nbrs: dict[int, set[int]] = {}
    for a, b, c in tri.tolist():
        for u, w in ((a, b), (b, c), (c, a)):
            nbrs.setdefault(u, set()).add(w)
            nbrs.setdefault(w, set()).add(u)
    out = []
    for corners in tri.tolist():
        first = [v for v in corners if v in tags]
        ring = sorted({w for v in corners for w in nbrs[v] if w in tags} - set(first))
        out.append(first + ring)
    return out


def _widest_hint(mesh: ControlMesh, v: int) -> str:
    """A refused tag's likely fix: the widest angle of ``v``'s triangles faces either a border
    edge (remove that cap: ``v`` then lies on the border, where its tag fits; every such case
    on random nets, 36 of 36) or an interior edge (flipping it let 8 of 14 such tags fit;
    ``experiments/tag_refusals.py`` nets)."""
    tri = mesh.triangles
    faces = np.flatnonzero((tri == v).any(axis=1))
    if faces.size == 0:
        return ""
    t = tri[faces]
    k = np.argmax(t == v, axis=1)
    rows = np.arange(t.shape[0])
    a, c = t[rows, (k + 1) % 3], t[rows, (k + 2) % 3]
    angle = corner_angles(mesh.points, t)[rows, k]

    def faces_on(edge) -> int:
        return int(np.sum(np.isin(tri, edge).sum(axis=1) == 2))

    if any(faces_on((v, int(w))) == 1 for w in np.concatenate([a, c])):
        return ""  # a border vertex: its ghosts follow other rules
    j = int(np.argmax(angle))
    f, edge = int(faces[j]), (int(a[j]), int(c[j]))
    if faces_on(edge) == 1:
        return (
            f" Its widest angle, {angle[j]:.0f} degrees in control triangle {f}, faces the "
            f"border edge {edge}: removing that triangle (diffffd.remove_triangles(mesh, [{f}])) "
            "puts the vertex on the border, where it can be tagged."
            f" diffffd.fix_tag(mesh, {v}) applies it (or the next local edit that works)."
        )
    return (
        f" Its widest angle, {angle[j]:.0f} degrees in control triangle {f}, faces the edge "
        f"{edge}: flipping that edge (diffffd.flip_edge(mesh, {edge}), or Flip in the editor) "
        "may let it be tagged."
        f" diffffd.fix_tag(mesh, {v}) applies it (or the next local edit that works)."
    )


def untagged_rest_folds(mesh: ControlMesh, levels: int = 3) -> list[int]:
    """Control triangles where the rest surface of ``mesh`` without tags folds at some level.

    The union over levels ``1..levels`` of the folds of the level mesh and of its limit
    positions (what :attr:`Surface.rest_folds` reports for each of those levels), computed in
    one pass of sparse products (no stencil composition): the builders' real test.
    """
    with _no_hugepages():
        return _untagged_rest_folds(mesh, levels)


def _untagged_rest_folds(mesh: ControlMesh, levels: int) -> list[int]:
    topo = Topology.from_triangles(mesh.triangles, mesh.n_points)
    rings = topo.edge_rings()
    pos = mesh.points
    bad = np.zeros(mesh.n_triangles, dtype=bool)
    vr = topo.vertex_rings(rings)
    for level in range(1, levels + 1):
        pos = subdivision_factor(topo, vr).apply(pos)
        vr = topo.refined_vertex_rings(rings)  # the refined level's, carried (no rebuild)
        if level < levels:
            rings, topo = topo.refined_edge_rings(rings), topo.refined()
            tri = topo.triangles
        else:
            tri = topo.refined_triangles()
        for p in (pos, limit_factor(vr).apply(pos)):  # child-face order: parent = F // 4^l
            bad[np.flatnonzero(_fold_mask(mesh.points, p, tri)) // 4**level] = True
    return np.flatnonzero(bad).tolist()


def _layout_with_spread(mesh: ControlMesh, topo: Topology) -> GhostLayout:
    """The ghost layout, halving the rest spread of a tag whose ghosts cannot be connected."""
    spread = np.ones(len(mesh.interpolating))
    slot = {v: j for j, v in enumerate(mesh.interpolating)}
    for attempt in range(_MAX_SHRINK + 1):
        try:
            return build_ghost_layout(mesh, topo, spread=spread)
        except GhostError as exc:
            involved = [exc.vertex]
            if exc.triangle is not None:
                involved += [int(v) for v in mesh.triangles[exc.triangle]]
            js = sorted({slot[v] for v in involved if v in slot})
            if not js or attempt == _MAX_SHRINK:
                raise
            spread[js] *= 0.5
    raise AssertionError("unreachable")


def _extended(ghost_arrays, points, tension, normal):
    g = ghost_positions(ghost_arrays, points, tension, normal, xp=jnp)
    return jnp.concatenate([points, g], axis=0)


class SurfaceMap(NamedTuple):
    """The device arrays of a surface's map from control points to finest positions.

    A pytree of arrays (no Python objects), so it can be passed into ``jit``, ``vmap``,
    ``shard_map`` or an ``eqx.Module`` and evaluated with :func:`evaluate_map`; get one from
    :meth:`Surface.surface_map`. ``stages`` are the factors of the map, applied in order
    (one per level, then the limit masks), each with its transposed tables (what the VJP
    applies, :func:`~diffffd._stencil.factor_product`). In a padded map
    (:meth:`Surface._padded_map`) the last stage writes each of its (padded) blocks of rows
    from the block's unpadded start on, over the padding of the block before it, so the
    finest vertices come first, in order.

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> points = [[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]]
        >>> mesh = diffffd.ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> smap = diffffd.Surface(mesh, levels=1).surface_map()
        >>> isinstance(smap, diffffd.SurfaceMap), len(smap.stages)  # level 1, then the limit
        (True, 2)
    """

    stages: tuple[FactorArrays, ...]
    ghosts: _GhostArrays


def evaluate_map(
    surface_map: SurfaceMap,
    points: Float[AnyArray, "n 2"],
    tension: Float[AnyArray, " k"],
    normal: Float[AnyArray, " k"],
) -> Float[AnyArray, "N 2"]:
    """Finest positions ``(N, 2)`` of a pose through ``surface_map`` (pure, unchecked).

    The traceable core of :meth:`Surface.evaluate`: ``points (n, 2)``, ``tension (k,)`` and
    ``normal (k,)`` must already be arrays of the right shapes and one float dtype.
    Differentiable in all three.

    Unchecked, on purpose (it runs inside solver and animation loops): NaN or infinite
    points, tensions outside [1e-3, 1e3] or wrong shapes give garbage positions, not an
    error. :meth:`Surface.evaluate` is the checked entry point.

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> points = np.array([[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]], np.float32)
        >>> mesh = diffffd.ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> surface = diffffd.Surface(mesh, levels=1)
        >>> no_tags = np.zeros(0, np.float32)  # tension and normal of no interpolating vertex
        >>> x = diffffd.evaluate_map(surface.surface_map(), points, no_tags + 1, no_tags)
        >>> x.shape == (surface.n_vertices, 2), bool(np.allclose(x, surface.rest, atol=1e-4))
        (True, True)
    """
    x = _extended(surface_map.ghosts, points, tension, normal)
    for stage in surface_map.stages:  # none: level 0 without the limit (the control points)
        x = factor_product(stage, x)
    return x


@functools.cache
def _evaluate_jit():
    """:func:`evaluate_map`, compiled (made on first use: importing this module does not
    import JAX)."""
    return jax.jit(evaluate_map)


# Surfaces of at most this many finest vertices evaluate concrete poses on the host, with the
# composed stencil (bench_surface.py: composing it costs at most ~30 ms there, and the CSR
# product takes microseconds where a jitted call pays 0.1-1 ms of dispatch and padding).
_HOST_VERTICES = 16384
# Up to this many (1 024 control points at level 4) the composed stencil is built in the
# background for later concrete calls (1.3 s and 23 MB there); larger surfaces stay on the
# jitted path.
_HOST_VERTICES_MAX = 300_000
_HOST_AFTER_CALLS = 3


def _host_eligible(*arrays) -> bool:
    """Concrete arrays on a CPU device (not traced, not on an accelerator)."""
    if not jax_loaded():  # no JAX array or tracer exists yet
        return True
    for v in arrays:
        if isinstance(v, jax.core.Tracer):
            return False
        if isinstance(v, jax.Array) and any(d.platform != "cpu" for d in v.devices()):
            return False
    return True


def _host_float(a) -> np.ndarray:
    """A host value as a NumPy array of JAX's dtype for it (float64 -> float32 without x64;
    integers -> the default float)."""
    arr = np.asarray(a)
    if arr.dtype.kind != "f":
        return arr.astype(jnp.result_type(float))
    return arr.astype(jax.dtypes.canonicalize_dtype(arr.dtype), copy=False)


def _to_device(a, dtype=None):
    """A host value as a device array, converted on the host (``jnp.asarray`` with a new
    dtype compiles one small XLA conversion per shape: a stall for each new topology)."""
    arr = np.asarray(a)
    if dtype is None:
        if arr.dtype.kind != "f":
            return jnp.asarray(arr)
        dtype = jax.dtypes.canonicalize_dtype(arr.dtype)  # float64 -> float32 without x64
    return jax.device_put(np.asarray(arr, dtype=jnp.dtype(dtype)))


def _eager(method):
    """Run a caching method outside any trace: the device arrays it stores on the surface must
    be concrete, also when the first ``evaluate`` happens inside the caller's ``jax.jit``."""

    @functools.wraps(method)
    def wrapper(*args, **kwargs):
        with jax.ensure_compile_time_eval():
            return method(*args, **kwargs)

    return wrapper


def _morton(pos: np.ndarray) -> np.ndarray:
    """Z-order keys of 2-D positions (16 bits a coordinate over their bounding box)."""
    lo, hi = pos.min(axis=0), pos.max(axis=0)
    q = ((pos - lo) / np.maximum(hi - lo, 1e-12) * 65535).astype(np.uint64)
    key = np.zeros(pos.shape[0], dtype=np.uint64)
    for b in range(16):
        for j in range(2):
            key |= ((q[:, j] >> np.uint64(b)) & np.uint64(1)) << np.uint64(2 * b + j)
    return key


def _locality_order(factor: Factor, pos: np.ndarray):
    """``factor`` with the rows of each block sorted by the Z-order of their rest positions
    ``pos`` (the factor's output rows), and per block the new row of each old row.

    The level-by-level numbering (old vertices, then edge points, recursively) puts mesh
    neighbours far apart, and the transposed tables of a level gather the cotangent of the
    next, four times larger level at those rows: at 10 000 control points, level 4, the
    transposed product of level 3 -> 4 took 35 ms against 12 ms for its forward product on
    as many table cells. :meth:`Surface._padded_map` sorts the intermediate levels this way
    (internal rows: the finest level, the public one, keeps its order). Old and new order in
    one process, interleaved (``bench_surface.py`` sizes, four runs): the jitted VJP 3-10 %
    faster at 10 000 control points level 4, 0-22 % at level 3, 3-31 % at 1 024 points
    levels 3-4 (level 4: neutral in one of two runs), unchanged within noise at 100 points.
    Sorting level ``L-1`` too was slower, and level ``L`` (read out of order by the limit
    stage) made the forward 1.5x slower. The forward products stay bitwise the same (each
    row keeps its entries, in order)."""
    cols, weights, inv = [], [], []
    first = 0
    for c, w in zip(factor.cols, factor.weights, strict=True):
        r = c.shape[1]
        order = np.argsort(_morton(pos[first : first + r]), kind="stable")
        cols.append(c[:, order])
        weights.append(w[:, order])
        where = np.empty(r, dtype=np.int64)
        where[order] = np.arange(r)
        inv.append(where)
        first += r
    return Factor(tuple(cols), tuple(weights), factor.n_in), inv


def _pad_rows(x, rows: int, fill: float):
    """``x`` with rows of ``fill`` appended up to ``rows`` (host copy for concrete arrays, so
    no per-shape eager XLA op is compiled; traced ops under a transformation)."""
    if x.shape[0] == rows:
        return x
    if isinstance(x, jax.core.Tracer):
        extra = jnp.full((rows - x.shape[0],) + x.shape[1:], fill, dtype=x.dtype)
        return jnp.concatenate([x, extra], axis=0)
    host = np.asarray(x)
    out = np.full((rows,) + host.shape[1:], fill, dtype=host.dtype)
    out[: host.shape[0]] = host
    return jax.device_put(out)


def _padded_input(x, rows: int, fill: float):
    """:func:`_pad_rows` for an argument of a jitted call: a concrete array is padded on the
    host and passed as a NumPy array (the call's own transfer is several times cheaper than
    ``jax.device_put``)."""
    if isinstance(x, jax.core.Tracer):
        return _pad_rows(x, rows, fill)
    host = np.asarray(x)
    if host.shape[0] == rows:
        return host
    out = np.full((rows,) + host.shape[1:], fill, dtype=host.dtype)
    out[: host.shape[0]] = host
    return out


def _take_rows(x, rows: int):
    """The first ``rows`` rows of ``x`` (a host copy for concrete arrays, see _pad_rows)."""
    if x.shape[0] == rows:
        return x
    if isinstance(x, jax.core.Tracer):
        return x[:rows]
    return jax.device_put(np.ascontiguousarray(np.asarray(x)[:rows]))


class Surface:
    """Loop limit surface (or level-``L`` mesh) of a :class:`ControlMesh` with ghost points.

    Args:
        mesh: the control mesh (its ``interpolating`` vertices get ghost points).
        levels: number of Loop subdivision levels ``L >= 0`` of the finest mesh.

    Attributes:
        mesh: the control mesh.
        levels: ``L``.
        triangles: ``(M, 3)`` numpy int64, finest triangles (positive orientation).
        rest: ``(N, 2)`` numpy float64, rest limit positions of the finest vertices (the
            texture coordinates).
        rest_level: ``(N, 2)`` rest positions of the level-``L`` mesh (no limit masks).
        face_parent: ``(M,)`` control triangle each finest triangle descends from.
        layers: ``(M,)`` layer of each finest triangle (the parent's).
        boundary_loops: ordered finest boundary loops (lists of finest vertex indices).
        ghost_owner: ``(g,)`` control vertex of each ghost point.
        level_stencil, limit_stencil: the two :class:`~diffffd._stencil.Stencil` maps
            ``(N, n + g)`` from extended control points to finest positions.

        rest_folds: control triangles (sorted) where the rest level-``L`` or limit mesh
            inverts or flattens. Subdivision is defined for every valid mesh, so the surface
            builds and evaluates anyway; what textures from the rest pose (locate, render,
            fitting) refuses it (:meth:`check_rest`). Empty for meshes from
            :func:`~diffffd.mesh_from_points` and :func:`~diffffd.mesh_from_image`.
        layout.spread: ``(k,)`` rest ghost spread per interpolating vertex (1 by default;
            halved, down to 1/32, where the default ghosts would fold the rest surface).

    Raises:
        MeshError, GhostError: if ``levels`` is invalid, or a tag cannot get ghosts without a
            rest fold the untagged mesh does not have, at any spread (names the vertex).

    Examples:
        >>> from diffffd import ControlMesh, Surface
        >>> points = [[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]]
        >>> triangles = [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]
        >>> surface = Surface(ControlMesh(points, triangles, interpolating=[4]), levels=2)
        >>> surface.rest.shape == (surface.n_vertices, 2)
        True
        >>> surface.rest[4]  # finest vertex 4 is control vertex 4, interpolated at rest
        array([7.5, 7.5])
        >>> bool((surface.face_parent < 4).all())  # each finest triangle's control triangle
        True
    """

    def __init__(self, mesh: ControlMesh, *, levels: int = 3):
        if not isinstance(mesh, ControlMesh):
            raise MeshError(f"`mesh` must be a diffffd.ControlMesh; got {type(mesh).__name__}.")
        if isinstance(levels, bool) or not isinstance(levels, (int, np.integer)):
            raise MeshError(f"`levels` must be an integer in [0, {_MAX_LEVELS}]; got {levels!r}.")
        levels = int(levels)
        if not 0 <= levels <= _MAX_LEVELS:
            raise MeshError(f"`levels` must be in [0, {_MAX_LEVELS}]; got {levels}.")
        self.mesh = mesh
        self.levels = levels
        self._topo0 = Topology.from_triangles(mesh.triangles, mesh.n_points)
        self._build(_layout_with_spread(mesh, self._topo0))
        folds = self._folded_controls()
        if folds and mesh.interpolating:
            own = set(Surface(_untagged(mesh), levels=levels).rest_folds)
            if set(folds) - own:
                self._shrink_ghosts(own)
                folds = self._folded_controls()
        self.rest_folds: tuple[int, ...] = tuple(folds)
        for arr in (self.triangles, self.face_parent, self.layers, self.rest, self.rest_level):
            arr.setflags(write=False)
        self._device: dict = {}

    def _build(self, layout: GhostLayout) -> None:
        with _no_hugepages():
            self._build_arrays(layout)

    def _build_arrays(self, layout: GhostLayout) -> None:
        """Subdivide the ghost-extended mesh ``layout`` and compute the rest positions.

        The map is kept factorized (one :class:`~diffffd._stencil.Factor` per level and the
        limit masks), built from padded one-rings without sorting; the finest level's edges
        are never built (its vertex rings follow from the level above).
        """
        mesh, levels = self.mesh, self.levels
        n_ext = layout.n_extended

        topo = Topology.from_triangles(layout.triangles, n_ext)
        rings = topo.edge_rings()
        self.layout = layout
        x = self.extended_points_numpy()
        factors = []
        for i in range(levels):
            factors.append(subdivision_factor(topo, topo.vertex_rings(rings)))
            x = factors[-1].apply(x)  # rest positions level by level
            if i < levels - 1:  # the finest level's topology is never built (below)
                rings, topo = topo.refined_edge_rings(rings), topo.refined()
        last = topo

        def finest_triangles():  # and where the rest level-L mesh folds
            tri = last.refined_triangles() if levels else last.triangles
            return tri, _fold_mask(mesh.points, x, tri)

        # The finest level's two halves run side by side (NumPy releases the GIL): its
        # triangles and the level-L fold test in a thread, its vertex rings, limit masks and
        # rest limit positions here; then the limit fold test, half in each.
        with ThreadPoolExecutor(max_workers=1) as pool:
            job = pool.submit(finest_triangles)
            finest = topo.refined_vertex_rings(rings) if levels else topo.vertex_rings(rings)
            self.limit_factor: Factor = limit_factor(finest)
            rest = self.limit_factor.apply(x)
            triangles, level_folds = job.result()
            # and the limit fold test in two halves, one in the thread
            half = len(triangles) // 2
            job = pool.submit(_fold_mask, mesh.points, rest, triangles[:half])
            tail = _fold_mask(mesh.points, rest, triangles[half:])
            self._rest_folds_mask = level_folds | np.concatenate([job.result(), tail])
        self.level_factors: tuple[Factor, ...] = tuple(factors)
        self._n_vertices = finest.n_vertices
        self._level_stencil = None
        self._limit_stencil = None
        self._topology = None
        self.rest_level, self.rest = x, rest

        self.triangles = triangles
        self.face_parent = np.repeat(layout.face_parent, 4**levels)  # child-face order
        self.layers = np.repeat(mesh.layers[layout.face_parent], 4**levels)
        self.boundary_loops = boundary_loops(finest)
        self.ghost_owner = layout.ghost_owner

    @property
    def topology(self) -> Topology:
        """The finest level's full :class:`~diffffd._topology.Topology` (built on first use;
        the surface itself never needs the finest edges)."""
        if self._topology is None:
            topo = Topology.from_triangles(self.layout.triangles, self.layout.n_extended)
            for _ in range(self.levels):
                topo = topo.refined()
            self._topology = topo
        return self._topology

    @property
    def level_stencil(self) -> Stencil:
        """The ``(N, n + g)`` map to the level-``L`` mesh, composed on first use (host CSR
        work; evaluation applies the factors instead)."""
        if self._level_stencil is None:
            mats = [f.to_csr() for f in self.level_factors]
            n_ext = self.layout.n_extended
            level = compose(mats) if mats else sp.identity(n_ext, format="csr")
            self._level_stencil = Stencil.from_sparse(level)
        return self._level_stencil

    @property
    def limit_stencil(self) -> Stencil:
        """The ``(N, n + g)`` map to the limit positions, composed on first use."""
        if self._limit_stencil is None:
            mats = [f.to_csr() for f in self.level_factors + (self.limit_factor,)]
            self._limit_stencil = Stencil.from_sparse(compose(mats))
        return self._limit_stencil

    # -- rest folds -------------------------------------------------------------------------

    def _folded_controls(self) -> list[int]:
        return np.unique(self.face_parent[self._rest_folds_mask]).tolist()

    def _shrink_ghosts(self, own: set[int]) -> None:
        """Halve the rest spread of the tags next to folds the ghosts made, until none is left.

        Interpolation is exact for any spread (docs/method.md §Ghost points), so only the rest
        geometry changes. Raises GhostError, naming the vertex, where even 1/32 of the default
        spread folds the rest surface (a fold the untagged mesh does not have, ``own``).
        """
        mesh = self.mesh
        slot = {v: j for j, v in enumerate(mesh.interpolating)}
        near = _tags_near_triangles(mesh)
        spread = self.layout.spread.copy()
        for _ in range(_MAX_SHRINK + 1):
            extra = [f for f in self._folded_controls() if f not in own]
            if not extra:
                return
            suspects = sorted({slot[v] for f in extra for v in near[f]})
            if not suspects or spread[suspects].max() <= 0.5**_MAX_SHRINK:
                break
            spread[suspects] *= 0.5
            try:
                self._build(build_ghost_layout(mesh, self._topo0, spread=spread))
            except GhostError:
                continue  # this spread cannot be connected; a smaller one may
        f = extra[0]
        corners = [int(v) for v in mesh.triangles[f]]
        culprit = next((v for v in corners if v in slot), None)
        if culprit is None:
            culprit = near[f][0] if near[f] else corners[0]
        raise GhostError(
            f"interpolating vertex {culprit} folds the rest surface in control triangle {f} = "
            f"{tuple(corners)} even with its ghosts at 1/{2**_MAX_SHRINK} of the default spread, "
            "where the mesh without tags does not fold: the control triangles around it are too "
            "thin or uneven for its ghosts (or the border turns back on itself there, or "
            "`normal` turns the ghosts across an edge). Add or move control points near it to "
            f"make its triangles rounder, reduce |normal|, or do not tag it.{_widest_hint(mesh, culprit)}",
            vertex=culprit,
            triangle=f,
        )

    def check_rest(self, purpose: str = "texturing from the rest pose") -> None:
        """Raise :class:`~diffffd.MeshError` if the rest surface folds (``rest_folds``).

        What textures from the rest pose (locate, render, ``fit_image``, landmark location)
        needs a one-to-one rest surface; subdivision itself does not (invariant rest-pose,
        docs/method.md).
        """
        if not self.rest_folds:
            return
        f = self.rest_folds[0]
        corners = tuple(int(v) for v in self.mesh.triangles[f])
        more = f" (and {len(self.rest_folds) - 1} more)" if len(self.rest_folds) > 1 else ""
        raise MeshError(
            f"{purpose} needs an unfolded rest surface, but the rest level-{self.levels} or "
            f"limit mesh inverts in control triangle {f} = {corners}{more}. Build the mesh with "
            "diffffd.mesh_from_points or mesh_from_image (they remove such border slivers), "
            f"remove triangle {f} (diffffd.remove_triangles), or move its vertices.",
            triangle=f,
        )

    def folds(self, positions: Float[AnyArray, "N 2"]) -> Int[np.ndarray, " F"]:
        """Finest triangles ``(F,)`` that are inverted or flat in a pose (sorted, host int64).

        ``positions`` ``(N, 2)`` are finest positions, e.g. ``surface.evaluate(points)``;
        ``surface.face_parent[folds]`` gives their control triangles. Not differentiable.
        """
        pos = np.asarray(positions, dtype=np.float64)
        if pos.shape != (self.n_vertices, 2):
            raise MeshError(
                f"`positions` must have shape ({self.n_vertices}, 2), the finest vertices of this "
                f"surface (surface.evaluate(points)); got {pos.shape}."
            )
        bad = ~(signed_areas(pos, self.triangles) > 0)
        return np.flatnonzero(bad).astype(np.int64)

    def fold_message(self, positions: Float[AnyArray, "N 2"]) -> str | None:
        """One line naming the folds of a pose (:meth:`folds`), or ``None`` if it has none."""
        bad = self.folds(positions)
        if bad.size == 0:
            return None
        parents = np.unique(np.asarray(self.face_parent)[bad])
        shown = ", ".join(str(int(t)) for t in parents[:8])
        more = f" and {parents.size - 8} more" if parents.size > 8 else ""
        return (
            f"the pose folds the surface over itself: {bad.size} of {len(self.triangles)} finest "
            f"triangles are inverted, in control triangles {shown}{more}; move those control "
            "points apart or raise the tension there."
        )

    # -- host helpers -----------------------------------------------------------------------
    @property
    def n_control(self) -> int:
        return self.mesh.n_points

    @property
    def n_vertices(self) -> int:
        return int(self._n_vertices)

    def ghost_positions(
        self,
        points: Real[AnyArray, "n 2"] | ArrayInput | None = None,
        *,
        tension: Real[AnyArray, " k"] | ArrayInput | None = None,
        normal: Real[AnyArray, " k"] | ArrayInput | None = None,
    ) -> Float[np.ndarray, "g 2"]:
        """Ghost points ``(g, 2)`` (NumPy, float64) of a pose (the rest pose by default)."""
        p, t, a = self._host_pose(points, tension, normal)
        return ghost_positions(self.layout, p, t, a, xp=np)

    def extended_points_numpy(
        self,
        points: Real[AnyArray, "n 2"] | ArrayInput | None = None,
        *,
        tension: Real[AnyArray, " k"] | ArrayInput | None = None,
        normal: Real[AnyArray, " k"] | ArrayInput | None = None,
    ) -> Float[np.ndarray, "n_ext 2"]:
        """Control points followed by ghost points, ``(n + g, 2)`` (NumPy, float64)."""
        p, t, a = self._host_pose(points, tension, normal)
        return np.concatenate([p, ghost_positions(self.layout, p, t, a, xp=np)], axis=0)

    def interior_frames(
        self,
        points: Real[AnyArray, "n 2"] | ArrayInput | None = None,
        *,
        tension: Real[AnyArray, " k"] | ArrayInput | None = None,
        normal: Real[AnyArray, " k"] | ArrayInput | None = None,
    ) -> Float[np.ndarray, "ni 2 2"]:
        """Frames ``F`` ``(ni, 2, 2)`` of the interior interpolating vertices (NumPy)."""
        p, t, a = self._host_pose(points, tension, normal)
        return interior_frames(self.layout, p, t, a, xp=np)

    def _host_pose(self, points, tension, normal):
        p = self.mesh.points if points is None else np.asarray(points, dtype=np.float64)
        t = self.mesh.tension if tension is None else np.asarray(tension, dtype=np.float64)
        a = self.mesh.normal if normal is None else np.asarray(normal, dtype=np.float64)
        return p, t, a

    # -- device evaluation ------------------------------------------------------------------
    def _factors(self, limit: bool) -> tuple[Factor, ...]:
        return self.level_factors + ((self.limit_factor,) if limit else ())

    @_eager
    def surface_map(self, *, limit: bool = True) -> SurfaceMap:
        """The device arrays of this surface's map (limit or level-``L``), for
        :func:`evaluate_map` inside your own jitted code. Built once and cached."""
        key = (bool(limit), bool(jax.config.read("jax_enable_x64")))
        if key not in self._device:
            lay = self.layout
            gh = _GhostArrays(*(jnp.asarray(getattr(lay, name)) for name in _GhostArrays._fields))
            stages = tuple(factor_arrays(f) for f in self._factors(limit))
            self._device[key] = SurfaceMap(stages, gh)
        return self._device[key]

    @_eager
    def _padded_map(self, limit: bool) -> tuple[SurfaceMap, int, int]:
        """This surface's map with every array padded to a size bucket, and the padded control
        point and tag counts: surfaces of similar size share one compiled :func:`evaluate_map`.

        Padded control points are zeros, padded tags have tension 1 and normal 0, padded ghosts
        sit on control point 0 and no stencil column refers to them; each stage's blocks of
        rows are padded (zero rows), and the last stage writes its blocks from their unpadded
        starts, so the finest vertices come first (the padding after them is cut off by
        :meth:`evaluate`). Each stage's transposed tables (what the VJP applies) are padded
        too: their width and rest length are bucketed, padded entries weigh 0, and the padded
        input rows get zero cotangents.
        """
        key = ("padded", bool(limit), bool(jax.config.read("jax_enable_x64")))
        if key in self._device:
            return self._device[key]
        lay = self.layout
        n, k = self.mesh.n_points, len(self.mesh.interpolating)
        nb, ni, ns = lay.border_p.size, lay.interior_p.size, lay.spoke_p.size
        factors = self._factors(limit)
        # Every block's rows are padded; of the widths only each factor's first block's (the
        # control level's vertices: the largest valence plus one), the others' are fixed by
        # the rules (7 and 4, docs/method.md §Stencils).
        rows = [c.shape[1] for f in factors for c in f.cols]
        heads = [f.cols[0].shape[0] for f in factors]
        # The transposed tables (the VJP's): each factor's width (tight: the work grows with
        # it) and rest of entries past it.
        t_sizes = [transposed_sizes(f) for f in factors]
        t_widths, t_rests = [w for w, _ in t_sizes], [r for _, r in t_sizes]
        padded = shared_buckets(
            ("evaluate", bool(limit), self.levels),
            (n, k, nb, ni, ns, self.n_vertices, *rows, *heads, *t_rests, *t_widths),
            steps=8,  # a fine grid: padded rows cost forward and VJP time at every size
            tight=len(t_widths),
        )
        n_b, k_b, nb_b, ni_b, ns_b = padded[:5]
        padded_rows = iter(padded[6 : 6 + len(rows)])
        padded_heads = iter(padded[6 + len(rows) : 6 + len(rows) + len(factors)])
        padded_rests = iter(padded[6 + len(rows) + len(factors) : 6 + len(rows) + 2 * len(factors)])
        padded_widths = iter(padded[6 + len(rows) + 2 * len(factors) :])

        def pad(a, size, fill=0):
            a = np.asarray(a)
            extra = np.full((size - a.shape[0],) + a.shape[1:], fill, dtype=a.dtype)
            return jax.device_put(np.concatenate([a, extra]))

        gh = _GhostArrays(
            border_slot=pad(lay.border_slot, nb_b),
            border_p=pad(lay.border_p, nb_b),
            border_a=pad(lay.border_a, nb_b),
            border_b=pad(lay.border_b, nb_b),
            interior_slot=pad(lay.interior_slot, ni_b),
            interior_p=pad(lay.interior_p, ni_b),
            spoke_islot=pad(lay.spoke_islot, ns_b),
            spoke_p=pad(lay.spoke_p, ns_b),
            spoke_q=pad(lay.spoke_q, ns_b),
            spoke_w=pad(lay.spoke_w, ns_b),
            spoke_se=pad(lay.spoke_se, ns_b),
            border_spread=pad(lay.border_spread, nb_b),
        )
        # Extended columns: points (n_b), then 2 nb_b border ghosts, then ns_b spoke ghosts.
        where = np.concatenate(
            [np.arange(n), n_b + np.arange(2 * nb), n_b + 2 * nb_b + np.arange(ns)]
        )
        n_in = n_b + 2 * nb_b + ns_b
        stages = []
        # Levels 1 .. L-1 (the inputs of the last two stages stay in the public order: the
        # limit stage maps each finest vertex from its own neighbourhood, which a reordered
        # level L would scatter) are reordered for locality (_locality_order).
        n_sorted = len(factors) - 2
        pos = self.extended_points_numpy() if n_sorted > 0 else None
        for i, f in enumerate(factors):
            f_rows = [next(padded_rows) for _ in f.cols]
            last = i == len(factors) - 1
            reorder = i < n_sorted
            if reorder:
                pos = f.apply(pos)  # rest positions of this level, in the factor's order
                f, new_rows = _locality_order(f, pos)
            widths = [next(padded_heads)] + [c.shape[0] for c in f.cols[1:]]
            stages.append(
                factor_arrays(
                    f,
                    Padding(
                        rows=f_rows,
                        widths=widths,
                        col_map=where,
                        n_in=n_in,
                        # The last stage's blocks, written one after the other over the
                        # padding before them (a chain of dynamic_update_slice).
                        assemble=last,
                        t_rest=next(padded_rests),
                        t_width=next(padded_widths),
                    ),
                )
            )
            # Where each output row of this stage sits in its padded output.
            starts = np.cumsum([0] + f_rows[:-1])
            where = np.concatenate(
                [
                    s0 + (new_rows[b] if reorder else np.arange(c.shape[1]))
                    for b, (s0, c) in enumerate(zip(starts, f.cols, strict=True))
                ]
            )
            n_in = int(sum(f_rows))
        sm = SurfaceMap(tuple(stages), gh)
        self._device[key] = (sm, n_b, k_b)
        return self._device[key]

    def _check_pose(self, points, tension, normal):
        # Host values stay NumPy arrays (in JAX's float dtype): a jitted call takes them as
        # they are, and a device copy here costs more than a small evaluation.
        x = points if isinstance(points, jax.Array) else _host_float(points)
        if not jnp.issubdtype(x.dtype, jnp.floating):
            x = x.astype(jnp.result_type(float))
        n = self.mesh.n_points
        if x.shape != (n, 2):
            raise MeshError(f"`points` must have shape ({n}, 2) for this surface; got {x.shape}.")
        k = len(self.mesh.interpolating)
        # Value checks (docs/file-format.md: tension range): host checks on concrete arrays,
        # equinox `error_if` with the same words under jit.
        out = [checked_finite(x, "points", MeshError, "give finite control points (pixels).")]
        for name, val in (("tension", tension), ("normal", normal)):
            if val is None:
                v = self._own_tags(name, x.dtype)
            else:
                v = val if isinstance(val, jax.Array) else np.asarray(val, dtype=x.dtype)
                v = v if v.dtype == x.dtype else v.astype(x.dtype)
            if v.shape != (k,):
                raise MeshError(
                    f"`{name}` must have shape ({k},), one entry per interpolating vertex in the "
                    f"order of `mesh.interpolating`; got {v.shape}."
                )
            if val is not None and name == "tension":
                v = checked_tension(v, "tension", MeshError)
            elif val is not None:
                v = checked_finite(v, "normal", MeshError, "give finite angles in radians.")
            out.append(v)
        return out

    @_eager
    def _own_tags(self, name: str, dtype):
        key = (name, jnp.dtype(dtype))
        if key not in self._device:
            self._device[key] = _to_device(getattr(self.mesh, name), dtype)
        return self._device[key]

    def evaluate(
        self,
        points: Real[AnyArray, "n 2"] | ArrayInput,
        *,
        tension: Real[AnyArray, " k"] | ArrayInput | None = None,
        normal: Real[AnyArray, " k"] | ArrayInput | None = None,
        limit: bool = True,
    ) -> Float[AnyArray, "N 2"]:
        """Finest positions ``(N, 2)`` of a pose.

        Args:
            points: ``(n, 2)`` control points (pixels).
            tension: ``(k,)`` per interpolating vertex in the order of ``mesh.interpolating``;
                ``None`` means the mesh's own values.
            normal: ``(k,)`` angles in radians; ``None`` means the mesh's own values.
            limit: limit positions (default) or the level-``L`` mesh.

        Differentiable in ``points``, ``tension`` and ``normal``; follows the dtype of
        ``points``. With tension and normal fixed it is linear in ``points``.

        Examples:
            >>> import numpy as np
            >>> from diffffd import ControlMesh, Surface
            >>> points = np.array([[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]])
            >>> triangles = [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]
            >>> surface = Surface(ControlMesh(points, triangles, interpolating=[4]), levels=2)
            >>> moved = points.copy()
            >>> moved[4] = [9.0, 7.0]  # drag the interpolating centre vertex
            >>> x = surface.evaluate(moved)
            >>> x.shape == (surface.n_vertices, 2)
            True
            >>> print(np.round(np.asarray(x[4]), 3))  # the surface passes through it exactly
            [9. 7.]
            >>> x = surface.evaluate(points, tension=[2.0], normal=[0.3])
            >>> print(np.round(np.asarray(x[4]), 3))  # tension and normal keep it interpolated
            [7.5 7.5]
        """
        x, t, a = self._check_pose(points, tension, normal)
        if _host_eligible(x, t, a) and self._host_ready(limit):
            return self._evaluate_host(x, t, a, limit)
        padded, n_b, k_b = self._padded_map(limit)
        args = (_padded_input(x, n_b, 0.0), _padded_input(t, k_b, 1.0), _padded_input(a, k_b, 0.0))
        return _take_rows(_evaluate_jit()(padded, *args), self.n_vertices)

    def _host_ready(self, limit: bool) -> bool:
        """Whether concrete poses evaluate on the host (:meth:`_evaluate_host`): small surfaces
        compose their stencil at once; up to :data:`_HOST_VERTICES_MAX` finest vertices it is
        composed in a background thread from the :data:`_HOST_AFTER_CALLS`-th concrete call (a
        surface evaluated once or twice, an editor's passing topology, does not pay for it; the
        jitted path serves meanwhile)."""
        key = ("host", bool(limit))
        if key in self._device:
            return True
        if self.n_vertices <= _HOST_VERTICES:
            self._device[key] = self._composed_csr(limit)
            return True
        calls = self._device.get(("eager calls", key), 0) + 1
        self._device["eager calls", key] = calls
        if (
            self.n_vertices <= _HOST_VERTICES_MAX
            and calls >= _HOST_AFTER_CALLS
            and ("composing", key) not in self._device
        ):
            self._device["composing", key] = True

            def compose_later():
                self._device[key] = self._composed_csr(limit)

            threading.Thread(target=compose_later, daemon=True).start()
        return False

    def _composed_csr(self, limit: bool) -> sp.csr_matrix:
        with _no_hugepages():
            return (self.limit_stencil if limit else self.level_stencil).to_csr()

    def _evaluate_host(self, x, t, a, limit: bool) -> AnyArray:
        """Concrete CPU poses: ghosts in NumPy and one ``scipy.sparse`` CSR product of the
        composed stencil (in the pose's dtype), no XLA dispatch and no padding; the same values
        as the jitted path up to float rounding. On this 2-core CPU the composed product beats
        XLA's gathers of the factors at every size measured (``bench_surface.py``)."""
        dtype = np.dtype(x.dtype)
        key = ("host", bool(limit), dtype.str)
        if key not in self._device:
            self._device[key] = self._device["host", bool(limit)].astype(dtype)
        p, tt, aa = (np.asarray(v) for v in (x, t, a))
        ext = np.concatenate([p, ghost_positions(self.layout, p, tt, aa, xp=np).astype(dtype)])
        return jax.device_put(self._device[key] @ ext)

    def evaluate_numpy(
        self,
        points: Real[AnyArray, "n 2"] | ArrayInput,
        *,
        tension: Real[AnyArray, " k"] | ArrayInput | None = None,
        normal: Real[AnyArray, " k"] | ArrayInput | None = None,
        limit: bool = True,
    ) -> Float[np.ndarray, "N 2"]:
        """Finest positions ``(N, 2)`` of a concrete pose on the host (NumPy, float64): the
        values of :meth:`evaluate` (same checks) through the composed stencil, without JAX.

        Examples:
            >>> import numpy as np
            >>> from diffffd import ControlMesh, Surface
            >>> points = np.array([[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]])
            >>> triangles = [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]
            >>> surface = Surface(ControlMesh(points, triangles), levels=1)
            >>> x = surface.evaluate_numpy(points + [2.0, 1.0])
            >>> bool(np.allclose(x, np.asarray(surface.evaluate(points + [2.0, 1.0]))))
            True
        """
        p = np.asarray(points, dtype=np.float64)
        n, k = self.mesh.n_points, len(self.mesh.interpolating)
        if p.shape != (n, 2):
            raise MeshError(f"`points` must have shape ({n}, 2) for this surface; got {p.shape}.")
        checked_finite(p, "points", MeshError, "give finite control points (pixels).")
        for name, val in (("tension", tension), ("normal", normal)):
            if val is not None and np.shape(val) != (k,):
                raise MeshError(
                    f"`{name}` must have shape ({k},), one entry per interpolating vertex in the "
                    f"order of `mesh.interpolating`; got {np.shape(val)}."
                )
        if tension is not None:
            checked_tension(np.asarray(tension, np.float64), "tension", MeshError)
        if normal is not None:
            checked_finite(
                np.asarray(normal, np.float64),
                "normal",
                MeshError,
                "give finite angles in radians.",
            )
        key = ("host", bool(limit))
        if key not in self._device:
            self._device[key] = self._composed_csr(limit)
        ext = self.extended_points_numpy(p, tension=tension, normal=normal)
        return np.asarray(self._device[key] @ ext)

    def extended_points(
        self,
        points: Real[AnyArray, "n 2"] | ArrayInput,
        *,
        tension: Real[AnyArray, " k"] | ArrayInput | None = None,
        normal: Real[AnyArray, " k"] | ArrayInput | None = None,
    ) -> Float[AnyArray, "n_ext 2"]:
        """Control points followed by their ghost points ``(n + g, 2)`` (JAX, differentiable)."""
        x, t, a = self._check_pose(points, tension, normal)
        return _extended(self.surface_map().ghosts, x, t, a)

    def __repr__(self) -> str:
        return (
            f"Surface(levels={self.levels}, control_points={self.n_control}, "
            f"ghosts={self.layout.n_ghost}, vertices={self.n_vertices}, "
            f"triangles={self.triangles.shape[0]})"
        )


def __getattr__(name: str):
    if name == "_evaluate":  # the compiled evaluate_map, made on first use
        return _evaluate_jit()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
