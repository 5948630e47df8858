"""Ghost points: local interpolation with tension and normal (docs/method.md §Ghost points).

An *interpolating* vertex P gets ghost points, extra control points inserted by splitting its
edges. They are functions of the control points, P's ``tension`` and its ``normal``; they are
never free. The topology of the insertion (which edges are split, how each control triangle is
re-triangulated) is built once here on the host; :func:`ghost_positions` evaluates the ghosts
for any pose, in NumPy or in JAX (differentiable in points, tension and normal).

Frames. ``R(alpha) = [[cos, -sin], [sin, cos]]`` acts on ``(x, y)`` columns; with y pointing
down a positive ``normal`` turns clockwise on screen.

- **Border vertex** P with boundary neighbours A (before) and B (after along its loop): ghosts
  ``G- = P - t`` on edge (A, P) and ``G+ = P + t`` on edge (P, B), with
  ``t = R(normal) (B - A) / (6 tension)``. P and the limit tangent direction ``t`` follow.
- **Interior vertex** P with ordered one-ring ``q_1..q_k``: one ghost per spoke,
  ``g_i = P + F s_i (q_i - P)_rest`` with ``F = R(normal) A / tension`` and ``A`` the
  least-squares linear map of the rest one-ring edge vectors onto the current ones. The
  fractions ``s_i`` (near 1/3, inside (0, 1/2)) are fixed at build time so that
  ``sum_i s_i (q_i - P)_rest = 0``: P is then the mean of its new ring at every level.

Extended vertex order: the ``n`` control points, then the ghosts: first the two ghosts
``(G-, G+)`` of each *border* interpolating vertex in the order of ``mesh.interpolating``, then
the ``k`` ghosts ``g_1..g_k`` (one-ring order) of each *interior* interpolating vertex in the
order of ``mesh.interpolating``.

Re-triangulation: ghosts sit on each original edge in order from one end to the other (an edge
between two interpolating vertices carries two). Each original triangle becomes a polygon; the
corner at every interior interpolating vertex is cut off as the triangle ghost-P-ghost; the rest
is triangulated (exact dynamic programme over the polygon) maximising the smallest angle at
rest, with no triangle whose three vertices lie on one original edge and none with non-positive
rest area. Every extended triangle remembers its parent control triangle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import ModuleType

import numpy as np
from jaxtyping import Float

from diffffd._errors import GhostError
from diffffd._mesh import ControlMesh, signed_areas
from diffffd._topology import Topology, vertex_ring
from diffffd._typing import AnyArray

__all__ = ["GhostLayout", "build_ghost_layout", "ghost_positions"]

_S_MAX = 0.5


@dataclass(frozen=True, eq=False)
class GhostLayout:
    """Static description of the ghost-extended control mesh of one :class:`ControlMesh`.

    Attributes:
        n_control: number of control points ``n``.
        n_ghost: number of ghost points ``g``; extended vertex ``n + j`` is ghost ``j``.
        n_slots: number of interpolating vertices (length of ``mesh.interpolating``).
        triangles: ``(m_ext, 3)`` triangles of the extended mesh.
        face_parent: ``(m_ext,)`` the control triangle each extended triangle comes from.
        ghost_owner: ``(g,)`` the control vertex each ghost belongs to.
        ghost_slot: ``(g,)`` index into ``mesh.interpolating`` of the owner.
        border_slot, border_p, border_a, border_b: ``(nb,)`` per border interpolating vertex.
        spoke_islot: ``(ns,)`` interior-vertex index (0..ni-1) of each spoke.
        spoke_p, spoke_q: ``(ns,)`` spoke ends; ``spoke_w`` ``(ns, 2)`` least-squares
            weights ``(E E^T)^-1 e_i``; ``spoke_se`` ``(ns, 2)`` rest offsets ``s_i e_i``.
        interior_slot, interior_p: ``(ni,)`` per interior interpolating vertex.
        spoke_fraction: ``(ns,)`` the fractions ``s_i`` (rest spread included).
        spoke_e: ``(ns, 2)`` rest spoke vectors ``e_i = (q_i - P)_rest``.
        border_spread: ``(nb,)`` rest spread factor of each border interpolating vertex
            (multiplies its tangent ``t``; 1 by default).
        spread: ``(k,)`` rest spread factor of every interpolating vertex (1 by default; less
            where the default ghosts would fold the rest surface, see :func:`with_spread`).
    """

    n_control: int
    n_ghost: int
    n_slots: int
    triangles: np.ndarray
    face_parent: np.ndarray
    ghost_owner: np.ndarray
    ghost_slot: np.ndarray
    border_slot: np.ndarray
    border_p: np.ndarray
    border_a: np.ndarray
    border_b: np.ndarray
    interior_slot: np.ndarray
    interior_p: np.ndarray
    spoke_islot: np.ndarray
    spoke_p: np.ndarray
    spoke_q: np.ndarray
    spoke_w: np.ndarray
    spoke_se: np.ndarray
    spoke_fraction: np.ndarray
    spoke_e: np.ndarray
    border_spread: np.ndarray
    spread: np.ndarray

    @property
    def n_extended(self) -> int:
        return self.n_control + self.n_ghost


def _segment_sum(xp, data, ids, num):
    if xp is np:
        out = np.zeros((num,) + data.shape[1:], dtype=data.dtype)
        np.add.at(out, ids, data)
        return out
    import jax

    return jax.ops.segment_sum(data, ids, num_segments=num)


def ghost_positions(
    layout: GhostLayout | tuple,
    points: Float[AnyArray, "n 2"],
    tension: Float[AnyArray, " k"],
    normal: Float[AnyArray, " k"],
    *,
    xp: ModuleType = np,
) -> Float[AnyArray, "g 2"]:
    """Ghost positions ``(g, 2)`` for control ``points (n, 2)``, ``tension (k,)``, ``normal (k,)``.

    ``layout`` is a :class:`GhostLayout` or its device arrays (a NamedTuple of the fields read
    here, see ``Surface.surface_map``). ``xp`` is ``numpy`` or ``jax.numpy``; with
    ``jax.numpy`` the result is differentiable in all three arguments. With tension and
    normal fixed it is linear in ``points``.
    """
    X = points
    cos, sin = xp.cos(normal), xp.sin(normal)
    inv_t = 1.0 / tension
    parts = []
    if layout.border_p.size:
        sl = layout.border_slot
        d = (X[layout.border_b] - X[layout.border_a]) / 6.0
        c, s = cos[sl], sin[sl]
        it = inv_t[sl] * layout.border_spread.astype(d.dtype)
        t = xp.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]], axis=1) * it[:, None]
        p = X[layout.border_p]
        parts.append(xp.stack([p - t, p + t], axis=1).reshape(-1, 2))
    if layout.spoke_p.size:
        F = interior_frames(layout, X, tension, normal, xp=xp)
        off = xp.einsum("sij,sj->si", F[layout.spoke_islot], layout.spoke_se.astype(X.dtype))
        parts.append(X[layout.spoke_p] + off)
    if not parts:
        return xp.zeros((0, 2), dtype=X.dtype)
    return xp.concatenate(parts, axis=0) if len(parts) > 1 else parts[0]


def interior_frames(
    layout: GhostLayout | tuple,
    points: Float[AnyArray, "n 2"],
    tension: Float[AnyArray, " k"],
    normal: Float[AnyArray, " k"],
    *,
    xp: ModuleType = np,
) -> Float[AnyArray, "ni 2 2"]:
    """The frames ``F = R(normal) A / tension`` ``(ni, 2, 2)`` of the interior interpolating vertices."""
    ni = layout.interior_p.size
    dq = points[layout.spoke_q] - points[layout.spoke_p]
    w = layout.spoke_w.astype(points.dtype)
    A = _segment_sum(xp, dq[:, :, None] * w[:, None, :], layout.spoke_islot, ni)
    sl = layout.interior_slot
    c, s = xp.cos(normal)[sl], xp.sin(normal)[sl]
    R = xp.stack([xp.stack([c, -s], axis=-1), xp.stack([s, c], axis=-1)], axis=-2)
    return (R @ A) / tension[sl][:, None, None]


def _most_uniform_balance(E: np.ndarray, floor: float) -> np.ndarray | None:
    """The ``s`` closest to all-ones with ``sum_i s_i E_i = 0`` and ``s >= floor``, or None.

    A least-distance problem solved exactly through NNLS (Lawson & Hanson, ch. 23): with ``N``
    an orthonormal basis of the null space of ``E^T``, ``s = N (x + N^T 1)`` where ``x`` is the
    shortest vector with ``N x >= floor - N N^T 1``. The balance holds to rounding whatever
    NNLS returns, because ``s`` lies in the null space by construction.
    """
    from scipy.linalg import null_space
    from scipy.optimize import nnls

    k = E.shape[0]
    N = null_space(E.T)  # (k, k - 2) for a ring that spans the plane
    if N.shape[1] == 0:
        return None
    z0 = N.T @ np.ones(k)
    G = N
    h = floor - N @ z0
    # LDP min ||x|| s.t. G x >= h  <=>  NNLS of [G^T; h^T] u = [0; 1].
    A = np.vstack([G.T, h[None, :]])
    b = np.zeros(A.shape[0])
    b[-1] = 1.0
    u, _ = nnls(A, b, maxiter=50 * A.shape[1])
    r = A @ u - b
    if abs(r[-1]) < 1e-12:
        return None  # infeasible
    x = -r[:-1] / r[-1]
    s = N @ (x + z0)
    if not np.all(s > 0.5 * floor):
        return None
    return s


def _balanced_fractions(E: np.ndarray, vertex: int) -> np.ndarray:
    """Fractions ``s`` with ``sum s_i E_i = 0`` and ``0 < s_i <= 1/2`` (E: (k, 2) rest spokes).

    docs/method.md §Ghost points: the balance condition is homogeneous in ``s``, and an interior
    vertex of a valid mesh lies strictly inside the convex hull of its neighbours, so positive
    solutions exist. Take the most uniform one (closest to all-ones, with every entry at
    least 0.1 of the mean where possible) and scale it to mean 1/3, or down until the largest
    is 1/2. A regular ring gets 1/3 everywhere.
    """
    s = None
    for floor in (0.1, 1e-3):
        s = _most_uniform_balance(E, floor)
        if s is not None:
            break
    if s is None:
        raise GhostError(
            f"interpolating vertex {vertex}: its neighbours do not surround it (it lies on or "
            "outside the convex hull of its one-ring), so no positive ghost fractions balance "
            "its ring. Move it inside its neighbours, or do not tag it.",
            vertex=vertex,
        )
    return s * min(1.0 / 3.0, _S_MAX / float(s.max()))


def _min_angle(a, b, c) -> float:
    """Smallest angle (radians) of the triangle with corners ``a, b, c`` (pairs of floats)."""
    out = math.pi
    for u, v, w in ((a, b, c), (b, c, a), (c, a, b)):
        e1x, e1y, e2x, e2y = v[0] - u[0], v[1] - u[1], w[0] - u[0], w[1] - u[1]
        n = math.hypot(e1x, e1y) * math.hypot(e2x, e2y)
        if n == 0.0:
            return 0.0
        out = min(out, math.acos(max(-1.0, min(1.0, (e1x * e2x + e1y * e2y) / n))))
    return out


def _triangulate_polygon(verts, labels, pos, tiny):
    """Max-min-angle triangulation of a weakly convex polygon, or None if none is valid."""
    L = len(verts)
    P = [tuple(float(c) for c in pos[v]) for v in verts]
    NEG = -math.inf

    def quality(i, k, j):
        if labels[i] & labels[k] & labels[j]:
            return NEG  # three vertices on one original edge
        a, b, c = P[i], P[k], P[j]
        if 0.5 * ((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])) <= tiny:
            return NEG
        return _min_angle(a, b, c)

    best = {}
    arg = {}
    for gap in range(1, L):
        for i in range(0, L - gap):
            j = i + gap
            if gap == 1:
                best[i, j] = math.inf
                continue
            b, bk = NEG, -1
            for k in range(i + 1, j):
                q = min(best[i, k], best[k, j], quality(i, k, j))
                if q > b:
                    b, bk = q, k
            best[i, j], arg[i, j] = b, bk
    if best[0, L - 1] == NEG:
        return None
    out = []
    stack = [(0, L - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        k = arg[i, j]
        out.append((verts[i], verts[k], verts[j]))
        stack.append((i, k))
        stack.append((k, j))
    return out


def build_ghost_layout(
    mesh: ControlMesh, topology: Topology | None = None, *, spread=None
) -> GhostLayout:
    """Insert the ghost points of ``mesh.interpolating`` into its connectivity (host, once).

    ``spread`` ``(k,)`` scales the rest offsets of each interpolating vertex's ghosts (default
    1): the border tangent ``t`` and the interior fractions ``s_i``. Interpolation is exact for
    every positive spread (docs/method.md §Ghost points); a smaller one keeps the ghosts closer to
    their vertex, which is how :class:`~diffffd._surface.Surface` avoids rest folds.

    Raises:
        GhostError: naming the vertex, if no valid fractions or no valid (non-inverted)
            rest triangulation exists for an interpolating vertex.
    """
    n = mesh.n_points
    k_tags = len(mesh.interpolating)
    spread = np.ones(k_tags) if spread is None else np.asarray(spread, dtype=np.float64)
    tri = mesh.triangles
    topo = topology if topology is not None else Topology.from_triangles(tri, n)
    X = mesh.points
    layout, ghost_on = _ghost_slots(mesh, topo, spread)
    if layout.n_ghost == 0:
        return _with_triangles(layout, tri.copy(), np.arange(tri.shape[0], dtype=np.int64))

    rest = np.concatenate([X, ghost_positions(layout, X, mesh.tension, mesh.normal, xp=np)], axis=0)
    scale = float(np.ptp(X, axis=0).max())
    tiny = 1e-12 * scale * scale
    _check_ghost_order(ghost_on, X, rest, tri)
    border_set = {int(v) for v in layout.border_p}
    interior_set = {int(v) for v in layout.interior_p}
    tagged = set(mesh.interpolating)
    out_tri, out_parent = [], []
    for f in range(tri.shape[0]):
        tris = _face_with_ghosts(f, tri, ghost_on, rest, tiny, border_set, interior_set, tagged)
        out_tri += tris
        out_parent += [f] * len(tris)
    return _with_triangles(
        layout, np.asarray(out_tri, dtype=np.int64).reshape(-1, 3), _ints(out_parent)
    )


def _ints(x) -> np.ndarray:
    return np.asarray(x, dtype=np.int64)


def _reals(x, shape) -> np.ndarray:
    return np.asarray(x, dtype=np.float64).reshape(shape)


def _ghost_slots(mesh: ControlMesh, topo: Topology, spread: np.ndarray):
    """The ghosts of every interpolating vertex, their owners and rest data: a
    :class:`GhostLayout` with no triangles yet, and ``ghost_on``: (owner, other end of the
    edge) -> extended index of the ghost on that edge."""
    n = mesh.n_points
    tri = mesh.triangles
    X = mesh.points
    border = [(j, v) for j, v in enumerate(mesh.interpolating) if topo.is_boundary_vertex[v]]
    interior = [(j, v) for j, v in enumerate(mesh.interpolating) if not topo.is_boundary_vertex[v]]

    ghost_on: dict[tuple[int, int], int] = {}  # (owner, other end of the edge) -> ghost id
    owner, slot = [], []
    g = 0
    b_slot, b_p, b_a, b_b, b_spread = [], [], [], [], []
    for j, v in border:
        b_spread.append(spread[j])
        a, b = int(topo.boundary_prev[v]), int(topo.boundary_next[v])
        b_slot.append(j), b_p.append(v), b_a.append(a), b_b.append(b)
        ghost_on[(v, a)] = n + g
        ghost_on[(v, b)] = n + g + 1
        owner += [v, v]
        slot += [j, j]
        g += 2
    i_slot, i_p = [], []
    s_islot, s_p, s_q, s_w, s_se, s_frac, s_e = [], [], [], [], [], [], []
    for local, (j, v) in enumerate(interior):
        ring, _ = vertex_ring(tri, v)
        E = X[ring] - X[v]
        s = _balanced_fractions(E, v) * spread[j]
        M = np.linalg.inv(E.T @ E)
        i_slot.append(j), i_p.append(v)
        for q, e, si in zip(ring.tolist(), E, s, strict=False):
            ghost_on[(v, q)] = n + g
            owner.append(v), slot.append(j)
            g += 1
            s_islot.append(local), s_p.append(v), s_q.append(q)
            s_w.append(M @ e), s_se.append(si * e), s_frac.append(si), s_e.append(e)

    layout = GhostLayout(
        n_control=n,
        n_ghost=g,
        n_slots=len(mesh.interpolating),
        triangles=np.zeros((0, 3), dtype=np.int64),
        face_parent=np.zeros(0, dtype=np.int64),
        ghost_owner=_ints(owner),
        ghost_slot=_ints(slot),
        border_slot=_ints(b_slot),
        border_p=_ints(b_p),
        border_a=_ints(b_a),
        border_b=_ints(b_b),
        interior_slot=_ints(i_slot),
        interior_p=_ints(i_p),
        spoke_islot=_ints(s_islot),
        spoke_p=_ints(s_p),
        spoke_q=_ints(s_q),
        spoke_w=_reals(s_w, (-1, 2)),
        spoke_se=_reals(s_se, (-1, 2)),
        spoke_fraction=_reals(s_frac, (-1,)),
        spoke_e=_reals(s_e, (-1, 2)),
        border_spread=_reals(b_spread, (-1,)),
        spread=spread.copy(),
    )
    return layout, ghost_on


def _check_ghost_order(ghost_on, X: np.ndarray, rest: np.ndarray, tri: np.ndarray) -> None:
    """Two ghosts on one edge must keep their order along it (docs/method.md §Ghosts)."""
    for (u, w), gu in ghost_on.items():
        gw = ghost_on.get((w, u))
        if gw is None or u > w:
            continue
        d = X[w] - X[u]
        if float((rest[gu] - X[u]) @ d) >= float((rest[gw] - X[u]) @ d):
            faces = np.flatnonzero((tri == u).any(axis=1) & (tri == w).any(axis=1))
            raise GhostError(
                f"interpolating vertices {u} and {w}: their ghosts cross on the short edge "
                f"({u}, {w}); raise their tension, or do not tag both.",
                vertex=u,
                triangle=int(faces[0]),
            )


def _face_with_ghosts(f, tri, ghost_on, rest, tiny, border_set, interior_set, tagged):
    """The extended triangles of control triangle ``f``: its corners at interior
    interpolating vertices cut off, the rest of its polygon (corners and the ghosts on its
    edges) triangulated by :func:`_triangulate_polygon`."""
    corners = [int(x) for x in tri[f]]
    verts, labels = [], []
    for jj in range(3):
        u, w, prev = corners[jj], corners[(jj + 1) % 3], corners[(jj + 2) % 3]
        e, e_prev = frozenset((u, w)), frozenset((prev, u))
        verts.append(u)
        labels.append({e, e_prev})
        for key in ((u, w), (w, u)):
            if key in ghost_on:
                verts.append(ghost_on[key])
                # Interior ghosts lie on their spoke; border ghosts lie on the tangent line
                # (off the edge where the border turns), guarded by the rest-area test.
                labels.append(set() if key[0] in border_set else {e})
    if len(verts) == 3:
        return [corners]
    out = []
    # Cut off the corners at interior interpolating vertices.
    for u in corners:
        if u in interior_set:
            i = verts.index(u)
            L = len(verts)
            cut = (verts[i - 1], u, verts[(i + 1) % L])
            if signed_areas(rest, np.asarray([cut]))[0] <= tiny:
                raise GhostError(
                    f"interpolating vertex {u}: its ghosts would invert the rest corner in "
                    f"triangle {f}; lower its |normal| or untag it.",
                    vertex=u,
                    triangle=f,
                )
            out.append(list(cut))
            del verts[i], labels[i]
    tris = _triangulate_polygon(verts, labels, rest, tiny)
    if tris is None:
        culprits = [v for v in corners if v in tagged] or corners
        raise GhostError(
            f"interpolating vertex {culprits[0]}: its ghost points cannot be connected "
            f"inside triangle {f} = {tuple(corners)} without inverting a rest triangle "
            "(the border turns too sharply there, or tension/normal push a ghost across an "
            "edge). Add control points near it, raise its tension, or do not tag it.",
            vertex=culprits[0],
            triangle=f,
        )
    return out + [list(t) for t in tris]


def _with_triangles(layout: GhostLayout, triangles, parent) -> GhostLayout:
    from dataclasses import replace

    return replace(layout, triangles=triangles, face_parent=parent)
