"""Local interpolation with ghosts (docs/method.md §Ghost points), gradients, JAX behaviour.

Invariants (docs/method.md §Invariants): exact-interpolation, tangent-and-frame, gradients,
rest-pose, slit-independence, no-retrace.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import zoo
from hypothesis import assume, given
from hypothesis import strategies as st
from jax.test_util import check_grads

import diffffd._surface as surfmod
from diffffd import ControlMesh, GhostError, MeshError, Surface
from diffffd._loop import tangent_masks
from diffffd._surface import _evaluate
from diffffd._topology import vertex_ring

# A jittered 6x6 grid: border vertices 0, 2, 3 (3 and 2 adjacent), interior 7, 8 (adjacent),
# 14, 21, and the interior triangle (14, 15, 21)/(14, 20, 21) corners.
GRID = zoo.jittered_grid(6, 6, amount=0.15, seed=4)
TAGS = [2, 3, 30, 7, 8, 14, 15, 21]


def _grid_mesh(tension=None, normal=None, tags=TAGS):
    pts, tri = GRID
    return ControlMesh(pts, tri, interpolating=tags, tension=tension, normal=normal)


@pytest.fixture(scope="module")
def grid_surface():
    return Surface(_grid_mesh(), levels=3)


@pytest.fixture(scope="module")
def small_surface():
    return Surface(_grid_mesh(tags=[2, 7, 8, 14]), levels=1)


def test_three_interpolating_corners_share_a_triangle():
    pts, tri = GRID
    mesh = _grid_mesh()
    faces = {tuple(sorted(t)) for t in mesh.triangles.tolist()}
    assert any(set(f) <= set(TAGS) and len(set(f) & {7, 8, 14, 15, 21}) == 3 for f in faces)


def test_interpolation_is_exact_at_every_level_and_in_the_limit(grid_surface):
    rng = np.random.default_rng(0)
    pts = GRID[0] + rng.normal(scale=2.0, size=GRID[0].shape)
    k = len(TAGS)
    tension = rng.uniform(0.4, 3.0, k)
    normal = rng.uniform(-1.0, 1.0, k)
    for limit in (False, True):
        out = np.asarray(grid_surface.evaluate(pts, tension=tension, normal=normal, limit=limit))
        np.testing.assert_allclose(out[TAGS], pts[TAGS], atol=1e-12)
    for L in (0, 1, 2):
        s = Surface(_grid_mesh(tension, normal), levels=L)
        host = s.level_stencil.to_csr() @ s.extended_points_numpy(pts)
        np.testing.assert_allclose(host[TAGS], pts[TAGS], atol=1e-12)


@given(st.integers(0, 10_000), st.integers(1, 4))
def test_interpolation_property(seed, n_tags):
    rng = np.random.default_rng(seed)
    pts, tri = zoo.random_delaunay(int(rng.integers(12, 30)), seed)
    tags = rng.choice(len(pts), size=min(n_tags, len(pts)), replace=False).tolist()
    k = len(tags)
    try:
        s = Surface(
            ControlMesh(pts, tri, interpolating=tags, tension=rng.uniform(0.5, 2, k)), levels=2
        )
    except MeshError:
        assume(False)
    pose = pts + rng.normal(scale=3.0, size=pts.shape)
    t, a = rng.uniform(0.2, 5.0, k), rng.uniform(-np.pi, np.pi, k)
    for st_ in (s.level_stencil, s.limit_stencil):
        out = st_.to_csr() @ s.extended_points_numpy(pose, tension=t, normal=a)
        np.testing.assert_allclose(out[tags], pose[tags], atol=1e-11)


def test_border_ghosts_follow_the_formula(grid_surface):
    s = grid_surface
    topo_prev, topo_next = s.layout.border_a, s.layout.border_b
    X = GRID[0]
    g = s.ghost_positions()
    for row, v in enumerate(s.layout.border_p.tolist()):
        t = (X[topo_next[row]] - X[topo_prev[row]]) / 6
        np.testing.assert_allclose(g[2 * row], X[v] - t, atol=1e-13)
        np.testing.assert_allclose(g[2 * row + 1], X[v] + t, atol=1e-13)
    # Interior fractions balance the rest ring and lie in (0, 1/2).
    lay = s.layout
    assert np.all((lay.spoke_fraction > 0) & (lay.spoke_fraction < 0.5))
    resid = np.zeros((lay.interior_p.size, 2))
    np.add.at(resid, lay.spoke_islot, lay.spoke_se)
    np.testing.assert_allclose(resid, 0, atol=1e-12)


def _rotate(v, a):
    c, s = np.cos(a), np.sin(a)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


@pytest.mark.parametrize("alpha", [0.0, 0.4, -1.1])
def test_border_limit_tangent_is_parallel_to_t_and_turns_with_normal(grid_surface, alpha):
    s = grid_surface
    k = len(TAGS)
    rng = np.random.default_rng(1)
    pose = GRID[0] + rng.normal(scale=1.5, size=GRID[0].shape)
    tension = np.full(k, 1.7)
    normal = np.zeros(k)
    normal[TAGS.index(30)] = alpha
    fine = np.asarray(s.evaluate(pose, tension=tension, normal=normal, limit=False))
    topo = s.topology
    v = 30
    tangent = fine[topo.boundary_next[v]] - fine[topo.boundary_prev[v]]
    row = list(s.layout.border_p).index(v)
    A, B = pose[s.layout.border_a[row]], pose[s.layout.border_b[row]]
    t = _rotate((B - A) / (6 * 1.7), alpha)
    cross = tangent[0] * t[1] - tangent[1] * t[0]
    assert abs(cross) < 1e-10 * np.linalg.norm(t) * np.linalg.norm(tangent)
    assert np.dot(tangent, t) > 0
    # Turning: angle relative to the alpha = 0 tangent is alpha.
    t0 = (B - A) / 6
    ang = np.arctan2(t0[0] * tangent[1] - t0[1] * tangent[0], np.dot(t0, tangent))
    assert ang == pytest.approx(alpha, abs=1e-10)


def test_interior_jacobian_at_p_equals_the_frame(grid_surface):
    s = grid_surface
    k = len(TAGS)
    rng = np.random.default_rng(2)
    pose = GRID[0] + rng.normal(scale=2.0, size=GRID[0].shape)
    tension = rng.uniform(0.5, 2.0, k)
    normal = rng.uniform(-0.8, 0.8, k)
    fine = np.asarray(s.evaluate(pose, tension=tension, normal=normal, limit=False))
    frames = s.interior_frames(pose, tension=tension, normal=normal)
    for j, v in enumerate(s.layout.interior_p.tolist()):
        ring, boundary = vertex_ring(s.triangles, v)
        assert not boundary
        c, si = tangent_masks(len(ring))
        T_rest = np.stack([c @ s.rest_level[ring], si @ s.rest_level[ring]], axis=1)
        T_def = np.stack([c @ fine[ring], si @ fine[ring]], axis=1)
        np.testing.assert_allclose(T_def, frames[j] @ T_rest, atol=1e-10)
    # Under an affine map of the whole mesh the frame is that map (normal 0, tension 1).
    M = np.array([[1.1, 0.4], [-0.3, 0.8]])
    np.testing.assert_allclose(
        s.interior_frames(GRID[0] @ M.T + 5), np.broadcast_to(M, frames.shape), atol=1e-12
    )


def test_rest_subdivided_mesh_has_no_inverted_triangle(grid_surface):
    for pos in (grid_surface.rest, grid_surface.rest_level):
        a, b, c = (pos[grid_surface.triangles[:, j]] for j in range(3))
        area = (b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]
        assert area.min() > 0


def test_a_tag_that_inverts_the_rest_mesh_fails_naming_the_vertex():
    # An L-shaped region; `reflex` is the reflex corner of its border.
    pts, tri = zoo.grid(4, 4, alternate=True)
    cent = pts[tri].mean(axis=1)
    tri = tri[~((cent[:, 0] > 20) & (cent[:, 1] < 10))]
    used = np.unique(tri)
    remap = np.full(len(pts), -1)
    remap[used] = np.arange(used.size)
    pts, tri = pts[used], remap[tri]
    reflex = int(np.flatnonzero((pts[:, 0] == 20) & (pts[:, 1] == 10))[0])
    assert Surface(ControlMesh(pts, tri, interpolating=[reflex]), levels=2).rest_folds == ()
    # Loose ghosts (tension 0.15) would fold the rest mesh: their rest spread shrinks instead.
    loose = Surface(ControlMesh(pts, tri, interpolating=[reflex], tension=[0.15]), levels=2)
    assert loose.rest_folds == () and loose.layout.spread[0] < 1
    pose = pts + np.random.default_rng(0).normal(size=pts.shape)
    np.testing.assert_allclose(np.asarray(loose.evaluate(pose))[reflex], pose[reflex], atol=1e-12)
    # A normal that turns the ghosts across the border folds it at every spread: refused.
    straight = int(np.flatnonzero((pts[:, 0] == 0) & (pts[:, 1] == 20))[0])
    with pytest.raises(GhostError, match=rf"interpolating vertex {straight}\b"):
        Surface(ControlMesh(pts, tri, interpolating=[straight], normal=[2.8]), levels=2)


def test_bad_pose_shapes_are_rejected(small_surface):
    with pytest.raises(MeshError, match=r"`points` must have shape \(36, 2\)"):
        small_surface.evaluate(np.zeros((35, 2)))
    with pytest.raises(MeshError, match=r"`tension` must have shape \(4,\)"):
        small_surface.evaluate(GRID[0], tension=np.ones(3))
    with pytest.raises(MeshError, match=r"`levels` must be in"):
        Surface(_grid_mesh(), levels=-1)


def test_gradients_match_finite_differences(small_surface):
    s = small_surface
    x = jnp.asarray(GRID[0]) + 0.3
    t = jnp.asarray([1.2, 0.8, 1.5, 1.0])
    a = jnp.asarray([0.1, -0.2, 0.3, 0.05])

    def f(x, t, a):
        return s.evaluate(x, tension=t, normal=a)

    # jitted: each derivative program compiles once instead of dispatching op by op
    check_grads(jax.jit(f), (x, t, a), order=2, modes=("fwd", "rev"), eps=1e-4)
    level = jax.jit(lambda x: s.evaluate(x, limit=False))
    check_grads(level, (x,), order=1, modes=("fwd", "rev"))


def test_float32_by_default_follows_input_dtype(small_surface):
    out = small_surface.evaluate(jnp.asarray(GRID[0], dtype=jnp.float32))
    assert out.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(out), small_surface.rest, atol=1e-3)


def test_new_poses_do_not_retrace(small_surface, monkeypatch):
    monkeypatch.setattr(surfmod, "_HOST_VERTICES", 0)  # the jitted path (not the host one)
    monkeypatch.setattr(surfmod, "_HOST_VERTICES_MAX", 0)
    s = small_surface
    x = jnp.asarray(GRID[0])
    s.evaluate(x)
    before = _evaluate._cache_size()
    for i in range(3):
        s.evaluate(x + i, tension=jnp.full(4, 1.0 + i), normal=jnp.full(4, 0.1 * i))
    assert _evaluate._cache_size() == before


def test_vmap_over_poses_and_jacfwd(small_surface):
    s = small_surface
    x = jnp.asarray(GRID[0])
    batch = jnp.stack([x, x * 1.1, x + 3.0])
    out = jax.vmap(s.evaluate)(batch)
    for i in range(3):
        np.testing.assert_allclose(out[i], s.evaluate(batch[i]), atol=1e-12)
    tb = jnp.stack([jnp.ones(4), jnp.full(4, 2.0)])
    out_t = jax.vmap(lambda t: s.evaluate(x, tension=t))(tb)
    np.testing.assert_allclose(out_t[1], s.evaluate(x, tension=tb[1]), atol=1e-12)
    J = jax.jacfwd(lambda t: s.evaluate(x, tension=t))(jnp.ones(4))
    assert J.shape == (s.n_vertices, 2, 4)
    # Linear in points for fixed tension and normal: the Jacobian is the stencil.
    Jx = jax.jacrev(lambda p: s.evaluate(p)[:5])(x)
    Jx2 = jax.jacrev(lambda p: s.evaluate(p)[:5])(x * 2 + 1)
    np.testing.assert_allclose(Jx, Jx2, atol=1e-12)


def test_slit_sides_are_independent():
    pts, tri, top, bottom = zoo.with_slit()
    s = Surface(ControlMesh(pts, tri), levels=3)
    moved = pts.copy()
    moved[bottom] += np.array([0.0, 6.0])
    below = pts[:, 1] > 20
    moved[below] += np.array([0.0, 6.0])
    a = np.asarray(s.evaluate(pts))
    b = np.asarray(s.evaluate(moved))
    changed = np.abs(a - b).max(axis=1) > 0
    # Finest vertices above the slit (y < 20 at rest, left of the slit's end) do not move.
    above = (s.rest[:, 1] < 19.9) & (s.rest[:, 0] < 15)
    assert above.any() and not changed[above].any()


def test_ghost_errors_carry_the_vertex_and_triangle():
    pts, tri = zoo.grid(4, 4, alternate=True)
    with pytest.raises(GhostError) as info:
        Surface(ControlMesh(pts, tri, interpolating=[5], normal=[2.8]), levels=1)
    assert info.value.vertex == 5
    assert info.value.triangle is not None and 5 in tri[info.value.triangle]


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_host_path_matches_the_jitted_path(dtype, monkeypatch):
    # Concrete CPU poses take the host path (composed CSR); under jit the factorized JAX path.
    mesh = ControlMesh(*zoo.jittered_grid(6, 5, seed=4), interpolating=[0, 8, 14])
    s = Surface(mesh, levels=2)
    rng = np.random.default_rng(0)
    x = (mesh.points + rng.normal(0, 0.5, mesh.points.shape)).astype(dtype)
    t, a = np.array([1.5, 0.7, 2.0], dtype), np.array([0.2, -0.1, 0.0], dtype)
    tol = 1e-9 if dtype == np.float64 else 2e-3
    calls = []
    monkeypatch.setattr(s, "_evaluate_host", lambda *args: calls.append(1) or orig(*args))
    orig = Surface._evaluate_host.__get__(s)
    for limit in (True, False):
        host = s.evaluate(x, tension=t, normal=a, limit=limit)
        jitted = jax.jit(
            lambda p, tt, aa, lim=limit: s.evaluate(p, tension=tt, normal=aa, limit=lim)
        )
        ref = jitted(jnp.asarray(x), jnp.asarray(t), jnp.asarray(a))
        assert host.dtype == ref.dtype == jnp.dtype(dtype)
        np.testing.assert_allclose(np.asarray(host), np.asarray(ref), rtol=0, atol=tol)
    assert len(calls) == 2


def test_large_surfaces_compose_for_the_host_in_the_background(monkeypatch):
    import time

    monkeypatch.setattr(surfmod, "_HOST_VERTICES", 0)  # every surface counts as large here
    mesh = ControlMesh(*zoo.jittered_grid(5, 5, seed=1), interpolating=[6])
    s = Surface(mesh, levels=1)
    x = mesh.points + 0.25
    ref = np.asarray(jax.jit(s.evaluate)(jnp.asarray(x)))
    for _ in range(surfmod._HOST_AFTER_CALLS - 1):  # the first calls: jitted, nothing composed
        np.testing.assert_allclose(np.asarray(s.evaluate(x)), ref, atol=1e-9)
        assert ("composing", ("host", True)) not in s._device
    s.evaluate(x)
    t0 = time.perf_counter()
    while ("host", True) not in s._device and time.perf_counter() - t0 < 60:
        time.sleep(0.01)
    assert s._host_ready(True)
    np.testing.assert_allclose(np.asarray(s.evaluate(x)), ref, atol=1e-9)
