"""The limit surface of a control mesh: built once per topology, evaluated in JAX for any pose.

``Surface(mesh, levels=L)`` inserts the ghost points (:mod:`diffffd._ghosts`), refines the
extended mesh ``L`` times (:mod:`diffffd._topology`), and composes the Loop level matrices and the
limit masks (:mod:`diffffd._loop`) into two static stencils (:mod:`diffffd._stencil`):

    positions = S @ [points; ghosts(points, tension, normal)]

``evaluate`` is one jitted function shared by every surface; new points, tensions or normals
never retrace it (only new array *shapes* do). It works under ``jax.grad``, ``jax.jacfwd`` and
``jax.vmap`` and is differentiable in ``points``, ``tension`` and ``normal``.

Finest vertex ``i`` is control vertex ``i`` for ``i < n`` (then the ghosts, then the edge points
of each level, see :mod:`diffffd._topology`); finest triangle ``F`` descends from control triangle
``surface.face_parent[F]``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jaxtyping import Array, Float

from diffffd._errors import GhostError, MeshError
from diffffd._ghosts import GhostLayout, build_ghost_layout, ghost_positions, interior_frames
from diffffd._loop import limit_matrix, subdivision_matrix
from diffffd._mesh import ControlMesh, signed_areas
from diffffd._stencil import (
    RowBuckets,
    Stencil,
    StencilArrays,
    compose,
    coo_arrays,
    row_buckets,
    stencil_product,
)
from diffffd._topology import Topology, boundary_loops

__all__ = ["Surface", "SurfaceMap", "evaluate_map"]

_MAX_LEVELS = 8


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


def _extended(ghost_arrays, points, tension, normal):
    g = ghost_positions(ghost_arrays, points, tension, normal, xp=jnp)
    return jnp.concatenate([points, g], axis=0)


class SurfaceMap(NamedTuple):
    """The device arrays of a surface's map from control points to finest positions.

    A pytree of arrays (no Python objects), so it can be passed into ``jit``, ``vmap``,
    ``shard_map`` or an ``eqx.Module`` and evaluated with :func:`evaluate_map`; get one from
    :meth:`Surface.surface_map`.
    """

    stencil: RowBuckets
    coo: StencilArrays
    ghosts: _GhostArrays


def evaluate_map(surface_map: SurfaceMap, points, tension, normal):
    """Finest positions ``(N, 2)`` of a pose through ``surface_map`` (pure, unchecked).

    The traceable core of :meth:`Surface.evaluate`: ``points (n, 2)``, ``tension (k,)`` and
    ``normal (k,)`` must already be arrays of the right shapes and one float dtype.
    Differentiable in all three.
    """
    x_ext = _extended(surface_map.ghosts, points, tension, normal)
    return stencil_product(surface_map.stencil, surface_map.coo, x_ext)


_evaluate = jax.jit(evaluate_map)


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

    Raises:
        MeshError, GhostError: if ``levels`` is invalid, a tag cannot get ghosts, or the rest
            subdivided mesh would have an inverted triangle (the error names the vertex).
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
        self.layout: GhostLayout = build_ghost_layout(mesh)
        n_ext = self.layout.n_extended

        topo = Topology.from_triangles(self.layout.triangles, n_ext)
        mats = []
        for _ in range(levels):
            mats.append(subdivision_matrix(topo))
            topo = topo.refined()
        self.topology = topo
        level = compose(mats) if mats else sp.identity(n_ext, format="csr")
        limit = limit_matrix(topo) @ level
        self.level_stencil = Stencil.from_sparse(level)
        self.limit_stencil = Stencil.from_sparse(limit)

        self.triangles = topo.triangles
        self.face_parent = self.layout.face_parent[np.arange(topo.n_faces) // 4**levels]
        self.layers = mesh.layers[self.face_parent]
        self.boundary_loops = boundary_loops(topo)
        self.ghost_owner = self.layout.ghost_owner

        x_ext = self.extended_points_numpy()
        self.rest_level = level @ x_ext
        self.rest = limit @ x_ext
        for pos, what in ((self.rest_level, f"level-{levels} mesh"), (self.rest, "limit surface")):
            self._check_not_inverted(pos, what)
        for arr in (self.triangles, self.face_parent, self.layers, self.rest, self.rest_level):
            arr.setflags(write=False)
        self._device: dict = {}

    # -- host helpers -----------------------------------------------------------------------
    @property
    def n_control(self) -> int:
        return self.mesh.n_points

    @property
    def n_vertices(self) -> int:
        return int(self.topology.n_vertices)

    def ghost_positions(self, points=None, *, tension=None, normal=None) -> np.ndarray:
        """Ghost points ``(g, 2)`` (NumPy, float64) of a pose (the rest pose by default)."""
        p, t, a = self._host_pose(points, tension, normal)
        return ghost_positions(self.layout, p, t, a, xp=np)

    def extended_points_numpy(self, points=None, *, tension=None, normal=None) -> np.ndarray:
        """Control points followed by ghost points, ``(n + g, 2)`` (NumPy, float64)."""
        p, t, a = self._host_pose(points, tension, normal)
        return np.concatenate([p, ghost_positions(self.layout, p, t, a, xp=np)], axis=0)

    def interior_frames(self, points=None, *, tension=None, normal=None) -> np.ndarray:
        """Frames ``F`` ``(ni, 2, 2)`` of the interior interpolating vertices (NumPy)."""
        p, t, a = self._host_pose(points, tension, normal)
        return interior_frames(self.layout, p, t, a, xp=np)

    def _host_pose(self, points, tension, normal):
        p = self.mesh.points if points is None else np.asarray(points, dtype=np.float64)
        t = self.mesh.tension if tension is None else np.asarray(tension, dtype=np.float64)
        a = self.mesh.normal if normal is None else np.asarray(normal, dtype=np.float64)
        return p, t, a

    def _check_not_inverted(self, positions: np.ndarray, what: str) -> None:
        area = signed_areas(positions, self.triangles)
        scale = float(np.ptp(self.mesh.points, axis=0).max())
        bad = np.flatnonzero(area <= 1e-14 * scale * scale)
        if bad.size == 0:
            return
        F = int(bad[0])
        f = int(self.face_parent[F])
        corners = [int(v) for v in self.mesh.triangles[f]]
        tagged = [v for v in corners if v in self.mesh.interpolating]
        if tagged:
            raise GhostError(
                f"interpolating vertex {tagged[0]} inverts the rest {what} (finest triangle {F}, "
                f"in control triangle {f}); raise its tension, reduce |normal|, add control "
                "points near it, or do not tag it.",
                vertex=tagged[0],
                triangle=f,
            )
        raise MeshError(
            f"the rest {what} has an inverted triangle {F} inside control triangle {f} = "
            f"{tuple(corners)}; the control mesh is too skewed there. Move or add control points.",
            triangle=f,
        )

    # -- device evaluation ------------------------------------------------------------------
    def surface_map(self, *, limit: bool = True) -> SurfaceMap:
        """The device arrays of this surface's map (limit or level-``L``), for
        :func:`evaluate_map` inside your own jitted code. Built once and cached."""
        key = (bool(limit), bool(jax.config.read("jax_enable_x64")))
        if key not in self._device:
            st = self.limit_stencil if limit else self.level_stencil
            lay = self.layout
            gh = _GhostArrays(*(jnp.asarray(getattr(lay, name)) for name in _GhostArrays._fields))
            self._device[key] = SurfaceMap(row_buckets(st), coo_arrays(st), gh)
        return self._device[key]

    def _check_pose(self, points, tension, normal):
        x = points if isinstance(points, jax.Array) else jnp.asarray(points)
        if not jnp.issubdtype(x.dtype, jnp.floating):
            x = x.astype(jnp.result_type(float))
        n = self.mesh.n_points
        if x.shape != (n, 2):
            raise MeshError(f"`points` must have shape ({n}, 2) for this surface; got {x.shape}.")
        k = len(self.mesh.interpolating)
        out = [x]
        for name, val in (("tension", tension), ("normal", normal)):
            if val is None:
                v = self._own_tags(name, x.dtype)
            else:
                v = val if isinstance(val, jax.Array) else jnp.asarray(val)
                v = v.astype(x.dtype)
            if v.shape != (k,):
                raise MeshError(
                    f"`{name}` must have shape ({k},), one entry per interpolating vertex in the "
                    f"order of `mesh.interpolating`; got {v.shape}."
                )
            out.append(v)
        return out

    def _own_tags(self, name: str, dtype):
        key = (name, jnp.dtype(dtype))
        if key not in self._device:
            self._device[key] = jnp.asarray(getattr(self.mesh, name), dtype=dtype)
        return self._device[key]

    def evaluate(
        self, points, *, tension=None, normal=None, limit: bool = True
    ) -> Float[Array, "N 2"]:
        """Finest positions ``(N, 2)`` of a pose.

        Args:
            points: ``(n, 2)`` control points (pixels).
            tension: ``(k,)`` per interpolating vertex in the order of ``mesh.interpolating``;
                ``None`` means the mesh's own values.
            normal: ``(k,)`` angles in radians; ``None`` means the mesh's own values.
            limit: limit positions (default) or the level-``L`` mesh.

        Differentiable in ``points``, ``tension`` and ``normal``; follows the dtype of
        ``points``. With tension and normal fixed it is linear in ``points``.
        """
        x, t, a = self._check_pose(points, tension, normal)
        return _evaluate(self.surface_map(limit=limit), x, t, a)

    def extended_points(self, points, *, tension=None, normal=None) -> Float[Array, "n_ext 2"]:
        """Control points followed by their ghost points ``(n + g, 2)`` (JAX, differentiable)."""
        x, t, a = self._check_pose(points, tension, normal)
        return _extended(self.surface_map().ghosts, x, t, a)

    def __repr__(self) -> str:
        return (
            f"Surface(levels={self.levels}, control_points={self.n_control}, "
            f"ghosts={self.layout.n_ghost}, vertices={self.n_vertices}, "
            f"triangles={self.triangles.shape[0]})"
        )
