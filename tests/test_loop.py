"""Loop stencils (docs/method.md §Loop rules, §Border rules, §Limit masks and limit tangents,
§Stencils): oracle comparison, golden values, row sums, limits.

Invariants (docs/method.md §Invariants): loop-oracle, affine-invariance, limit-positions.
"""

import numpy as np
import pytest
import zoo
from hypothesis import given
from hypothesis import strategies as st
from oracle import plain_limit_positions, plain_loop_step, same_point_sets
from scipy.interpolate import BSpline

from diffffd import ControlMesh, Surface
from diffffd._loop import limit_chi, loop_beta
from diffffd._topology import Topology, boundary_loops


def _host_positions(surface, points=None, *, limit):
    st_ = surface.limit_stencil if limit else surface.level_stencil
    return st_.to_csr() @ surface.extended_points_numpy(points)


def test_beta_is_loops_not_warrens():
    assert loop_beta(6) == pytest.approx(1 / 16, abs=1e-15)
    assert loop_beta(4) == pytest.approx(31 / 256, abs=1e-15)  # Warren would give 3/32
    assert loop_beta(3) == pytest.approx(3 / 16, abs=1e-15)
    assert limit_chi(6) == pytest.approx(1 / 12, abs=1e-15)


def test_golden_one_triangle_matrix():
    mesh = ControlMesh([[0, 0], [10, 0], [0, 10]], [[0, 1, 2]])
    s = Surface(mesh, levels=1)
    expected = np.array(
        [
            [6 / 8, 1 / 8, 1 / 8],
            [1 / 8, 6 / 8, 1 / 8],
            [1 / 8, 1 / 8, 6 / 8],
            [1 / 2, 1 / 2, 0],  # edge (0, 1)
            [1 / 2, 0, 1 / 2],  # edge (0, 2)
            [0, 1 / 2, 1 / 2],  # edge (1, 2)
        ]
    )
    np.testing.assert_allclose(s.level_stencil.to_csr().toarray(), expected, atol=1e-15)
    np.testing.assert_array_equal(s.triangles, [[0, 3, 4], [3, 1, 5], [4, 5, 2], [3, 5, 4]])


def test_golden_valence4_vertex_row():
    pts, tri = zoo.fan(4)
    s = Surface(ControlMesh(pts, tri), levels=1)
    row = s.level_stencil.to_csr().toarray()[0]
    np.testing.assert_allclose(row[0], 1 - 4 * 31 / 256, atol=1e-15)
    np.testing.assert_allclose(row[1:5], 31 / 256, atol=1e-15)


def test_golden_valence6_limit_row():
    pts, tri = zoo.grid(5, 5)
    s = Surface(ControlMesh(pts, tri), levels=0)
    row = s.limit_stencil.to_csr().toarray()[12]  # the centre vertex, valence 6
    assert row[12] == pytest.approx(0.5, abs=1e-15)
    nz = np.flatnonzero(row)
    assert len(nz) == 7
    np.testing.assert_allclose(row[nz[nz != 12]], 1 / 12, atol=1e-15)


@pytest.mark.parametrize("name", sorted(zoo.VALID))
def test_one_level_matches_plain_implementation(name):
    pts, tri = zoo.VALID[name]()
    mesh = ControlMesh(pts, tri)
    s = Surface(mesh, levels=1)
    ours = _host_positions(s, limit=False)
    plain, _ = plain_loop_step(mesh.points, mesh.triangles)
    assert same_point_sets(ours, plain, tol=1e-10)
    # Old vertices first: vertex point i is finest vertex i.
    np.testing.assert_allclose(ours[: mesh.n_points], plain[: mesh.n_points], atol=1e-12)


@pytest.mark.parametrize("name", ["delaunay", "hole", "slit", "limb", "fan16"])
def test_two_levels_and_limit_match_plain_implementation(name):
    pts, tri = zoo.VALID[name]()
    mesh = ControlMesh(pts, tri)
    s = Surface(mesh, levels=2)
    p1, t1 = plain_loop_step(mesh.points, mesh.triangles)
    p2, t2 = plain_loop_step(p1, t1)
    assert same_point_sets(_host_positions(s, limit=False), p2, tol=1e-10)
    assert same_point_sets(_host_positions(s, limit=True), plain_limit_positions(p2, t2), tol=1e-10)


def test_jax_evaluation_equals_host_stencil():
    pts, tri = zoo.jittered_grid()
    mesh = ControlMesh(pts, tri, interpolating=[7, 14, 0], tension=[2.0, 0.7, 1.5])
    s = Surface(mesh, levels=2)
    rng = np.random.default_rng(3)
    y = pts + rng.normal(size=pts.shape)
    for limit in (False, True):
        st_ = s.limit_stencil if limit else s.level_stencil
        host = st_.to_csr() @ s.extended_points_numpy(y)
        np.testing.assert_allclose(np.asarray(s.evaluate(y, limit=limit)), host, atol=1e-11)


@st.composite
def tagged_meshes(draw):
    seed = draw(st.integers(0, 10_000))
    n = draw(st.integers(10, 30))
    pts, tri = zoo.random_delaunay(n, seed)
    rng = np.random.default_rng(seed)
    k = draw(st.integers(0, 4))
    tags = rng.choice(n, size=k, replace=False).tolist()
    tension = rng.uniform(0.5, 3.0, k)
    normal = rng.uniform(-0.5, 0.5, k)
    return pts, tri, tags, tension, normal


def _surface_or_reject(pts, tri, tags, tension, normal, levels):
    from hypothesis import assume

    from diffffd import MeshError

    try:
        return Surface(
            ControlMesh(pts, tri, interpolating=tags, tension=tension, normal=normal),
            levels=levels,
        )
    except MeshError:
        assume(False)


@given(tagged_meshes(), st.integers(0, 3))
def test_stencil_rows_sum_to_one(case, levels):
    s = _surface_or_reject(*case, levels=levels)
    np.testing.assert_allclose(s.level_stencil.row_sums(), 1.0, atol=1e-12)
    np.testing.assert_allclose(s.limit_stencil.row_sums(), 1.0, atol=1e-12)


@given(tagged_meshes(), st.floats(-2, 2), st.floats(0.3, 3), st.floats(-40, 40))
def test_affine_reproduction(case, shear, scale, shift):
    pts, tri, tags, tension, _ = case
    # affine-invariance (docs/method.md) holds with the default frames (normal 0); tension
    # commutes with linear maps.
    s = _surface_or_reject(pts, tri, tags, tension, np.zeros(len(tags)), levels=2)
    M = np.array([[scale, shear], [0.3, 1.1]])
    b = np.array([shift, -shift / 2])
    for limit in (False, True):
        st_ = s.limit_stencil if limit else s.level_stencil
        moved = st_.to_csr() @ s.extended_points_numpy(pts @ M.T + b)
        rest = st_.to_csr() @ s.extended_points_numpy(pts)
        np.testing.assert_allclose(moved, rest @ M.T + b, atol=1e-9)


def test_affine_reproduction_through_jax():
    pts, tri = zoo.with_hole()
    mesh = ControlMesh(pts, tri, interpolating=[0, 8, 27], tension=[1.0, 2.0, 0.6])
    s = Surface(mesh, levels=2)
    M = np.array([[0.9, -0.4], [0.5, 1.3]])
    b = np.array([3.0, -7.0])
    np.testing.assert_allclose(np.asarray(s.evaluate(pts @ M.T + b)), s.rest @ M.T + b, atol=1e-10)


def test_limit_is_the_limit_of_plain_levels():
    pts, tri = zoo.jittered_grid(4, 4)
    mesh = ControlMesh(pts, tri)
    limit = Surface(mesh, levels=0).rest
    errors = []
    for L in range(1, 8):
        errors.append(np.abs(Surface(mesh, levels=L).rest_level[: mesh.n_points] - limit).max())
    assert errors[-1] < 1e-3 * np.ptp(pts)
    assert all(b < a for a, b in zip(errors, errors[1:], strict=False))
    # Limit positions are stationary: limit of level L == limit of level 0 at old vertices.
    np.testing.assert_allclose(Surface(mesh, levels=3).rest[: mesh.n_points], limit, atol=1e-10)


@pytest.mark.parametrize("levels", [1, 3])
def test_boundary_limit_curve_is_uniform_cubic_bspline(levels):
    pts, tri = zoo.jittered_grid(5, 4)
    mesh = ControlMesh(pts, tri)
    (loop,) = boundary_loops(Topology.from_triangles(mesh.triangles, mesh.n_points))
    s = Surface(mesh, levels=levels)
    (fine,) = s.boundary_loops
    start = int(np.flatnonzero(fine == loop[0])[0])
    fine = np.roll(fine, -start)
    n = len(loop)
    assert len(fine) == n * 2**levels
    ctrl = mesh.points[loop]
    # Periodic uniform cubic B-spline: pad the control polygon and use integer knots.
    c = np.concatenate([ctrl[-1:], ctrl, ctrl[:2]])
    spline = BSpline(np.arange(len(c) + 4, dtype=float) - 3, c, 3)
    u = np.arange(n * 2**levels) / 2**levels
    np.testing.assert_allclose(s.rest[fine], spline(u), atol=1e-10)
