"""Factorized stencils and sort-free one-rings (docs/method.md §Stencils).

The rings that refinement carries from level to level must be the rings of the refined
topology built from scratch; the factors must be the level matrices; evaluation through the
factors (padded or not) must equal the composed stencil and differentiate correctly.
"""

import jax
import jax.numpy as jnp
import numpy as np
import oracle
import pytest
import zoo
from hypothesis import given
from hypothesis import strategies as st
from jax.test_util import check_grads

from diffffd import ControlMesh, Surface, evaluate_map, mesh_from_points, set_interpolating
from diffffd._loop import limit_factor, subdivision_factor
from diffffd._topology import Topology, boundary_loops


def _as_sets(block_rows):
    return [frozenset(int(v) for v in col if v >= 0) for col in block_rows.T]


def _ring_sets(rings):
    return _as_sets(rings.head) + _as_sets(rings.tail)


def _plain_vertex_neighbours(topo: Topology):
    """Neighbour sets from the edge list (the plain definition)."""
    out = [set() for _ in range(topo.n_vertices)]
    for a, b in topo.edges.tolist():
        out[a].add(b)
        out[b].add(a)
    return [frozenset(s) for s in out]


def _meshes():
    return {
        "hole": ControlMesh(*zoo.with_hole()),
        "slit": ControlMesh(*zoo.with_slit()[:2]),
        "limb": ControlMesh(*zoo.with_limb()),
        "two": ControlMesh(*zoo.two_components()),
    }


def _check_rings(mesh, levels):
    topo = Topology.from_triangles(mesh.triangles, mesh.n_points)
    rings = topo.edge_rings()
    for _ in range(levels):
        fine = topo.refined()
        # Vertex rings of the refined level, without its edges, against its edge list.
        vr = topo.refined_vertex_rings(rings)
        assert _ring_sets(vr.neighbours) == _plain_vertex_neighbours(fine)
        assert np.array_equal(vr.valence, fine.valence)
        assert np.array_equal(vr.is_boundary_vertex, fine.is_boundary_vertex)
        assert np.array_equal(vr.boundary_next, fine.boundary_next)
        assert np.array_equal(vr.boundary_prev, fine.boundary_prev)
        assert [x.tolist() for x in boundary_loops(vr)] == [
            x.tolist() for x in boundary_loops(fine)
        ]
        # Edge rings carried over equal the refined level's own (one sort).
        rings = topo.refined_edge_rings(rings)
        assert _ring_sets(rings) == _ring_sets(fine.edge_rings())
        assert rings.tail.shape[0] == 6 and rings.head.shape[1] == mesh.n_points
        topo = fine


@pytest.mark.parametrize("name", ["hole", "slit", "limb", "two"])
def test_carried_rings_equal_the_refined_topology(name):
    _check_rings(_meshes()[name], 3)


@given(st.integers(8, 60), st.integers(0, 10**6))
def test_carried_rings_on_random_nets(n, seed):
    pts = np.random.default_rng(seed).uniform(0, 100, (n, 2))
    _check_rings(mesh_from_points(pts), 2)


@pytest.mark.parametrize("name", ["hole", "slit"])
def test_factors_are_the_level_matrices(name):
    mesh = _meshes()[name]
    topo = Topology.from_triangles(mesh.triangles, mesh.n_points)
    x = np.random.default_rng(0).normal(size=(mesh.n_points, 2))
    f = subdivision_factor(topo)
    # The entry-major blocks, applied on the host, equal their CSR form.
    assert f.shape == (topo.n_vertices + topo.n_edges, topo.n_vertices)
    np.testing.assert_allclose(f.apply(x), f.to_csr() @ x, atol=1e-13)
    # ... and are Loop's rules: an independent plain-loop step and limit masks
    assert oracle.same_point_sets(f.apply(x), oracle.plain_loop_step(x, mesh.triangles)[0])
    lim = limit_factor(topo.vertex_rings(topo.edge_rings()))
    want = oracle.plain_limit_positions(x, mesh.triangles)
    np.testing.assert_allclose(lim.apply(x), want, atol=1e-12)


def test_surface_never_builds_the_finest_edges_but_can():
    mesh = set_interpolating(ControlMesh(*zoo.with_hole()), [3])
    s = Surface(mesh, levels=3)
    assert s._topology is None
    full = s.topology  # on demand
    assert full.n_vertices == s.n_vertices
    assert np.array_equal(full.triangles, s.triangles)
    assert [x.tolist() for x in boundary_loops(full)] == [x.tolist() for x in s.boundary_loops]
    assert [f.n_out for f in s.level_factors][-1] == s.n_vertices
    assert s.limit_factor.shape == (s.n_vertices, s.n_vertices)


@pytest.mark.parametrize("levels", [0, 1, 3])
@pytest.mark.parametrize("limit", [True, False])
def test_factor_evaluation_equals_the_composed_stencil(levels, limit):
    mesh = set_interpolating(
        mesh_from_points(np.random.default_rng(2).uniform(0, 80, (40, 2))), [4, 9]
    )
    s = Surface(mesh, levels=levels)
    rng = np.random.default_rng(1)
    pose = mesh.points + rng.normal(0, 1.0, mesh.points.shape)
    t, a = np.array([1.5, 0.7]), np.array([0.2, -0.1])
    st_ = s.limit_stencil if limit else s.level_stencil
    host = st_.to_csr() @ s.extended_points_numpy(pose, tension=t, normal=a)
    padded = np.asarray(s.evaluate(pose, tension=t, normal=a, limit=limit))
    plain = np.asarray(
        evaluate_map(s.surface_map(limit=limit), jnp.asarray(pose), jnp.asarray(t), jnp.asarray(a))
    )
    np.testing.assert_allclose(padded, host, atol=1e-10)
    np.testing.assert_allclose(plain, host, atol=1e-10)


def test_factor_evaluation_gradients():
    mesh = set_interpolating(ControlMesh(*zoo.with_slit()[:2]), [2])
    s = Surface(mesh, levels=2)
    pts = jnp.asarray(mesh.points)
    k = len(mesh.interpolating)
    t0, a0 = jnp.full((k,), 1.3), jnp.full((k,), 0.2)
    w = jnp.asarray(np.random.default_rng(0).normal(size=(s.n_vertices, 2)))

    def padded(p, t, a):
        return jnp.sum(w * s.evaluate(p, tension=t, normal=a))

    def plain(p, t, a):
        return jnp.sum(w * evaluate_map(s.surface_map(), p, t, a))

    for f in (padded, plain):  # jitted: one compile per mode, not op-by-op dispatch
        check_grads(jax.jit(f), (pts, t0, a0), order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6)
    # Without tags the map is the limit stencil itself: its Jacobian is the stencil.
    plain_surface = Surface(ControlMesh(*zoo.with_slit()[:2]), levels=2)
    jac = jax.jacfwd(lambda p: plain_surface.evaluate(p))(pts)
    dense = plain_surface.limit_stencil.to_csr().toarray()
    np.testing.assert_allclose(np.asarray(jac)[:, 0, :, 0], dense, atol=1e-12)


def test_builds_in_threads_restore_numpys_huge_page_setting():
    """The build turns NumPy's huge-page advice off (docs: README §Editing speed) and the last
    of several concurrent builds turns it back to what it was."""
    import threading

    from diffffd._surface import _no_hugepages

    multiarray = (getattr(np, "_core", None) or np.core).multiarray
    setter = multiarray._set_madvise_hugepage
    setter(True)
    with _no_hugepages():  # what a build runs in: the advice is off
        assert multiarray._get_madvise_hugepage() is False
    assert multiarray._get_madvise_hugepage() is True
    mesh = mesh_from_points(np.random.default_rng(0).uniform(0, 100, (60, 2)))
    for before in (True, False):
        setter(before)
        threads = [
            threading.Thread(target=lambda: [Surface(mesh, levels=2) for _ in range(4)])
            for _ in range(3)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert setter(True) is before
