"""Pins: as-rigid-as-possible local-global solve against a plain dense reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from jax.test_util import check_grads
from zoo import grid, jittered_grid, two_components

from diffffd._errors import PinError
from diffffd._mesh import ControlMesh
from diffffd._pins import _TRACES, Pins, _bisect, arap_energy


def reference_arap(points, triangles, pins, targets, iterations, stiffness=None, initial=None):
    """Sorkine & Alexa's local-global loop, written out with cotangent edge weights.

    ``E = sum_f s_f sum_{edges ij of f} cot(theta_k) / 2 ||(p_i - p_j) - R_f (x_i - x_j)||^2``,
    local step by SVD of the per-triangle covariance (det fixed to +1), global step by one
    dense ``np.linalg.solve`` of the Laplacian with the pins eliminated. Starts from
    ``initial`` (default the rest points).
    """
    x = np.asarray(points, float)
    tri = np.asarray(triangles)
    n, m = x.shape[0], tri.shape[0]
    s = np.ones(m) if stiffness is None else np.asarray(stiffness, float)
    edges = []  # (f, i, j, weight) for each directed half of each triangle edge
    for f, (a, b, c) in enumerate(tri):
        for i, j, k in ((a, b, c), (b, c, a), (c, a, b)):
            u, v = x[i] - x[k], x[j] - x[k]
            cot = (u @ v) / abs(u[0] * v[1] - u[1] * v[0])
            edges.append((f, i, j, s[f] * cot / 2))
    L = np.zeros((n, n))
    for _, i, j, w in edges:
        L[i, i] += w
        L[j, j] += w
        L[i, j] -= w
        L[j, i] -= w
    pins = np.asarray(pins)
    free = np.setdiff1d(np.arange(n), pins)
    p = x.copy() if initial is None else np.array(initial, float)
    for _ in range(iterations):
        cov = np.zeros((m, 2, 2))
        for f, i, j, w in edges:
            cov[f] += w * np.outer(p[i] - p[j], x[i] - x[j])
        R = np.zeros((m, 2, 2))
        for f in range(m):
            U, _, Vt = np.linalg.svd(cov[f])
            if np.linalg.det(U @ Vt) < 0:
                U[:, -1] *= -1
            R[f] = U @ Vt
        b = np.zeros((n, 2))
        for f, i, j, w in edges:
            r = w * R[f] @ (x[i] - x[j])
            b[i] += r
            b[j] -= r
        p = np.zeros((n, 2))
        p[pins] = targets
        p[free] = np.linalg.solve(L[np.ix_(free, free)], b[free] - L[np.ix_(free, pins)] @ targets)
    if iterations == 0:
        p[pins] = targets
    return p


def reference_energy(points, triangles, p, stiffness=None):
    """``sum_f s_f area_f min_R ||J_f - R||_F^2`` by SVD (independent of the library)."""
    x, p = np.asarray(points, float), np.asarray(p, float)
    total = 0.0
    for f, (a, b, c) in enumerate(np.asarray(triangles)):
        E = np.stack([x[b] - x[a], x[c] - x[a]], 1)
        D = np.stack([p[b] - p[a], p[c] - p[a]], 1)
        J = D @ np.linalg.inv(E)
        U, _, Vt = np.linalg.svd(J)
        if np.linalg.det(U @ Vt) < 0:
            U[:, -1] *= -1
        w = 1.0 if stiffness is None else stiffness[f]
        total += w * 0.5 * abs(np.linalg.det(E)) * np.sum((J - U @ Vt) ** 2)
    return total


def _mesh(nx=7, ny=6, seed=0):
    return ControlMesh(*jittered_grid(nx, ny, seed=seed))


def _drag(mesh, pins, shift=(12.0, -7.0), angle=0.0):
    """Targets: the first half of the pins stay, the rest are rotated about their mean and moved."""
    t = mesh.points[pins].copy()
    moved = t[len(pins) // 2 :]
    c, s = np.cos(angle), np.sin(angle)
    centre = moved.mean(0)
    t[len(pins) // 2 :] = (moved - centre) @ np.array([[c, s], [-s, c]]) + centre + shift
    return t


PINS = [0, 6, 35, 41, 17]


def test_pins_hit_targets_exactly():
    mesh = _mesh()
    targets = _drag(mesh, PINS, angle=0.4)
    out = np.asarray(Pins(mesh, PINS)(targets))
    assert out.shape == (mesh.n_points, 2)
    np.testing.assert_array_equal(out[PINS], targets)
    for iterations in (0, 1):
        out = np.asarray(Pins(mesh, PINS, iterations=iterations)(targets))
        np.testing.assert_array_equal(out[PINS], targets)


@pytest.mark.parametrize("iterations", [0, 1, 4, 10])
def test_matches_dense_reference(iterations):
    mesh = _mesh()
    targets = _drag(mesh, PINS, angle=0.5)
    ours = np.asarray(Pins(mesh, PINS, iterations=iterations)(targets))
    ref = reference_arap(mesh.points, mesh.triangles, PINS, targets, iterations)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-9)


def test_matches_reference_with_stiffness_and_warm_start():
    mesh = _mesh(seed=3)
    rng = np.random.default_rng(1)
    stiffness = rng.uniform(0.1, 10.0, mesh.n_triangles)
    targets = _drag(mesh, PINS, angle=-0.6)
    initial = mesh.points + rng.normal(0, 1.0, mesh.points.shape)
    ours = np.asarray(Pins(mesh, PINS, stiffness=stiffness, iterations=6)(targets, initial=initial))
    ref = reference_arap(mesh.points, mesh.triangles, PINS, targets, 6, stiffness, initial)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-9)


def test_nested_dissection_solve_matches_reference():
    # Big enough that the global step is cut into blocks plus a separator.
    mesh = ControlMesh(*jittered_grid(20, 16, seed=2))
    pins = [0, 19, 300, 319, 150]
    p = Pins(mesh, pins, iterations=3)
    assert p.block_inverse.shape[0] > 1 and p.schur_inverse.shape[0] > 0
    targets = _drag(mesh, pins, angle=0.3, shift=(20.0, 5.0))
    ref = reference_arap(mesh.points, mesh.triangles, pins, targets, 3)
    np.testing.assert_allclose(np.asarray(p(targets)), ref, rtol=0, atol=1e-8)


def test_sparse_host_solver_matches_reference_gradients_and_vmap():
    mesh = _mesh(seed=5)
    targets = _drag(mesh, PINS, angle=0.4)
    p = Pins(mesh, PINS, iterations=4, solver="sparse")
    assert p.host_solve is not None
    ref = reference_arap(mesh.points, mesh.triangles, PINS, targets, 4)
    np.testing.assert_allclose(np.asarray(p(targets)), ref, rtol=0, atol=1e-9)
    batch = jnp.asarray(np.stack([targets, targets + 3.0]))
    np.testing.assert_allclose(np.asarray(jax.vmap(p)(batch))[1], ref + 3.0, atol=1e-9)
    weights = jnp.asarray(np.random.default_rng(2).normal(size=(mesh.n_points, 2)))
    check_grads(
        jax.jit(lambda t: jnp.sum(p(t) * weights)), (jnp.asarray(targets),), 1, ("fwd", "rev")
    )
    before = _TRACES["solve"]
    p(targets + 1.0).block_until_ready()
    assert _TRACES["solve"] == before


def test_bisect_balances_parts():
    pts = np.random.default_rng(0).uniform(0, 100, (1000, 2))
    label = _bisect(pts, 8)
    counts = np.bincount(label, minlength=8)
    assert counts.sum() == 1000 and counts.max() - counts.min() <= 1


def test_energy_matches_reference_and_is_rotation_invariant():
    mesh = _mesh()
    rng = np.random.default_rng(0)
    p = mesh.points + rng.normal(0, 2.0, mesh.points.shape)
    stiffness = rng.uniform(0.5, 2.0, mesh.n_triangles)
    e = float(arap_energy(mesh, p, stiffness=stiffness))
    assert e == pytest.approx(reference_energy(mesh.points, mesh.triangles, p, stiffness), 1e-10)
    c, s = np.cos(1.1), np.sin(1.1)
    q = p @ np.array([[c, s], [-s, c]]) + [40.0, -3.0]
    assert float(arap_energy(mesh, q, stiffness=stiffness)) == pytest.approx(e, 1e-10)
    assert float(Pins(mesh, PINS, stiffness=stiffness).energy(p)) == pytest.approx(e, 1e-12)


def test_rigid_motion_of_all_pins_gives_the_rigid_mesh():
    mesh = _mesh()
    c, s = np.cos(0.7), np.sin(0.7)
    rigid = mesh.points @ np.array([[c, s], [-s, c]]) + [30.0, 12.0]
    targets = rigid[PINS]
    # Rigid is a fixed point of the iteration ...
    out = np.asarray(Pins(mesh, PINS, iterations=3)(targets, initial=rigid))
    np.testing.assert_allclose(out, rigid, atol=1e-9)
    # ... the limit from the rest shape ...
    p = Pins(mesh, PINS, iterations=300)
    out = p(targets)
    np.testing.assert_allclose(np.asarray(out), rigid, atol=1e-6)
    assert float(p.energy(out)) < 1e-10
    # ... and a translation is exact after one iteration (the rotations stay the identity).
    out = np.asarray(Pins(mesh, PINS, iterations=1)(mesh.points[PINS] + [5.0, -2.0]))
    np.testing.assert_allclose(out, mesh.points + [5.0, -2.0], atol=1e-10)


def test_energy_no_worse_than_initial_guess():
    mesh = _mesh()
    targets = _drag(mesh, PINS, angle=0.8, shift=(15.0, 10.0))
    energies = [
        float(arap_energy(mesh, Pins(mesh, PINS, iterations=k)(targets))) for k in (0, 1, 2, 5, 10)
    ]
    # Iteration 0 is the rest shape with the pins moved; local-global never increases E after.
    assert all(b <= a * (1 + 1e-12) for a, b in zip(energies[1:], energies[2:], strict=False))
    assert energies[-1] < energies[0]
    # A warm start that already satisfies the pins: the result is no worse than it.
    rng = np.random.default_rng(0)
    start = mesh.points + rng.normal(0, 1.0, mesh.points.shape)
    start[PINS] = targets
    out = Pins(mesh, PINS, iterations=2)(targets, initial=start)
    assert float(arap_energy(mesh, out)) <= float(arap_energy(mesh, start))


def test_gradients_in_targets():
    mesh = ControlMesh(*jittered_grid(4, 4, seed=1))
    pins = [0, 3, 15]
    p = Pins(mesh, pins, iterations=3)
    targets = jnp.asarray(_drag(mesh, pins, angle=0.3))
    weights = jnp.asarray(np.random.default_rng(0).normal(size=(mesh.n_points, 2)))

    @jax.jit
    def loss(t, x0):
        out = p(t, initial=x0)
        return jnp.sum(out * weights) + p.energy(out)

    x0 = jnp.asarray(mesh.points)
    check_grads(loss, (targets, x0), order=1, modes=("fwd", "rev"))


def test_works_under_jit_and_vmap():
    mesh = _mesh()
    p = Pins(mesh, PINS)
    batch = np.stack([_drag(mesh, PINS, angle=a) for a in (0.0, 0.3, -0.3)])
    looped = np.stack([np.asarray(p(t)) for t in batch])
    np.testing.assert_allclose(np.asarray(jax.vmap(p)(jnp.asarray(batch))), looped, atol=1e-10)
    jitted = jax.jit(lambda pins, t: pins(t))(p, jnp.asarray(batch[1]))
    np.testing.assert_allclose(np.asarray(jitted), looped[1], atol=1e-10)


def test_stiffness_keeps_a_region_rigid():
    mesh = _mesh(9, 8, seed=4)
    pins = [0, 8, 63, 71]  # the four corners; drag the right pair up
    targets = mesh.points[pins].copy()
    targets[[1, 3]] += [0.0, -25.0]
    centre = mesh.points[mesh.triangles].mean(1)
    stiff = (centre[:, 0] > 40) & (centre[:, 0] < 60)  # a vertical band in the middle
    soft = Pins(mesh, pins)(targets)
    hard = Pins(mesh, pins, stiffness=np.where(stiff, 100.0, 1.0))(targets)

    def band_energy(p):
        return reference_energy(mesh.points, mesh.triangles[stiff], p)

    assert band_energy(np.asarray(hard)) < 0.2 * band_energy(np.asarray(soft))
    # A constant stiffness scales E and changes nothing.
    np.testing.assert_allclose(
        np.asarray(Pins(mesh, pins, stiffness=7.0)(targets)), np.asarray(soft), atol=1e-9
    )


def test_interpolating_vertices_as_pins():
    pts, tri = grid(5, 5)
    mesh = ControlMesh(pts, tri, interpolating=[12, 0, 24])
    p = Pins(mesh, "interpolating")
    assert p.pins == (12, 0, 24)
    targets = pts[[12, 0, 24]] + [[4.0, 0.0], [0.0, 0.0], [0.0, 0.0]]
    np.testing.assert_array_equal(np.asarray(p(targets))[[12, 0, 24]], targets)


def test_no_retrace_for_new_targets():
    mesh = _mesh()
    p = Pins(mesh, PINS)
    p(_drag(mesh, PINS)).block_until_ready()
    before = _TRACES["solve"]
    for k in range(5):
        p(_drag(mesh, PINS, shift=(k, -k), angle=0.1 * k)).block_until_ready()
    p(_drag(mesh, PINS), initial=mesh.points + 1.0).block_until_ready()
    # Another Pins with as many pins on a mesh of the same sizes reuses the compiled solve.
    Pins(mesh, [1, 7, 30, 40, 20])(_drag(mesh, PINS)).block_until_ready()
    assert _TRACES["solve"] == before


@pytest.mark.parametrize(
    "pins, words",
    [
        ([0, 99], ["entry 1", "vertex 99", "does not exist", "0..41"]),
        ([-1], ["vertex -1", "does not exist"]),
        ([3, 5, 3], ["vertex 3 twice", "entries 0 and 2", "once"]),
        ([], ["empty", "pin at least one"]),
        ([[0, 1]], ["1-D", "integer"]),
        ([0.5], ["integer"]),
        ("corners", ["interpolating", "'corners'"]),
        ("interpolating", ["no interpolating vertex", "set_interpolating"]),
    ],
)
def test_bad_pins(pins, words):
    with pytest.raises(PinError) as info:
        Pins(_mesh(), pins)
    assert isinstance(info.value, ValueError)
    for w in words:
        assert w in str(info.value)


def test_unpinned_component_is_refused():
    mesh = ControlMesh(*two_components())
    with pytest.raises(PinError, match="component containing vertex 9 has no pin") as info:
        Pins(mesh, [0, 4])
    assert info.value.vertex == 9
    Pins(mesh, [0, 9])  # one pin per component is enough


@pytest.mark.parametrize(
    "stiffness, words",
    [
        (0.0, ["triangle 0", "finite and positive"]),
        (-1.0, ["finite and positive"]),
        (np.r_[np.ones(10), np.nan, np.ones(49)], ["triangle 10", "nan"]),
        (np.ones(7), ["shape (60,)", "one weight per control triangle", "(7,)"]),
        ("stiff", ["numeric"]),
    ],
)
def test_bad_stiffness(stiffness, words):
    with pytest.raises(PinError) as info:
        Pins(_mesh(), PINS, stiffness=stiffness)
    for w in words:
        assert w in str(info.value)


@pytest.mark.parametrize(
    "targets, words",
    [
        (np.zeros((4, 2)), ["`targets` must have shape (5, 2)", "one row per pin", "(4, 2)"]),
        (np.zeros(10), ["shape (5, 2)", "(10,)"]),
        (np.r_[np.zeros((3, 2)), [[np.inf, 0.0]], np.zeros((1, 2))], ["row 3", "vertex 41"]),
        ([["a", "b"]] * 5, ["numeric"]),
    ],
)
def test_bad_targets(targets, words):
    p = Pins(_mesh(), PINS)
    with pytest.raises(PinError) as info:
        p(targets)
    for w in words:
        assert w in str(info.value)


def test_bad_initial_and_iterations():
    mesh = _mesh()
    p = Pins(mesh, PINS)
    with pytest.raises(PinError, match=r"`initial` must have shape \(42, 2\)"):
        p(mesh.points[PINS], initial=np.zeros((3, 2)))
    bad = mesh.points.copy()
    bad[7, 1] = np.nan
    with pytest.raises(PinError, match="`initial` row 7"):
        p(mesh.points[PINS], initial=bad)
    with pytest.raises(PinError, match="non-negative int"):
        Pins(mesh, PINS, iterations=-1)
    with pytest.raises(PinError, match='`solver` must be "auto", "dense" or "sparse"'):
        Pins(mesh, PINS, solver="cholmod")


_PROPERTY_MESH = ControlMesh(*jittered_grid(6, 5, seed=7))
_PROPERTY_PINS = Pins(_PROPERTY_MESH, [0, 5, 24, 29], iterations=4)


@given(
    moves=hnp.arrays(np.float64, (4, 2), elements=st.floats(-15, 15)),
    shift=hnp.arrays(np.float64, (2,), elements=st.floats(-1e3, 1e3)),
)
def test_translation_equivariance_and_descent(moves, shift):
    mesh, p = _PROPERTY_MESH, _PROPERTY_PINS
    targets = mesh.points[[0, 5, 24, 29]] + moves
    out = np.asarray(p(targets))
    np.testing.assert_array_equal(out[[0, 5, 24, 29]], targets)
    np.testing.assert_allclose(np.asarray(p(targets + shift)), out + shift, atol=1e-8)
    # One more iteration from the result never raises the energy.
    again = p(targets, initial=out)
    assert float(p.energy(again)) <= float(p.energy(out)) * (1 + 1e-12) + 1e-12


def test_new_pin_set_of_a_similar_mesh_does_not_retrace():
    # Sizes are bucketed: another pin count on another mesh of about the same size reuses the
    # compiled solve (dense blocks, and the sparse host solve, found by its key).
    for solver in ("dense", "sparse"):
        mesh = ControlMesh(*jittered_grid(20, 16, seed=2))
        Pins(mesh, [0, 19, 300, 319, 150], solver=solver)(mesh.points[[0, 19, 300, 319, 150]])
        before = _TRACES["solve"]
        other = ControlMesh(*jittered_grid(20, 16, seed=9))
        pins = [0, 19, 300, 319, 150, 77, 200]
        p = Pins(other, pins, solver=solver, iterations=10)
        targets = _drag(other, pins, angle=0.2, shift=(9.0, 4.0))
        out = np.asarray(p(targets))
        assert _TRACES["solve"] == before, solver
        assert out.shape == (other.n_points, 2)
        ref = reference_arap(other.points, other.triangles, pins, targets, 10)
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-8)
        np.testing.assert_allclose(
            float(p.energy(out)), reference_energy(other.points, other.triangles, out), rtol=1e-9
        )


def test_separator_covers_every_cut_edge():
    from diffffd._pins import _separator

    rng = np.random.default_rng(3)
    for _ in range(20):
        nf = 60
        row, col = rng.integers(0, nf, (2, 300))
        keep = row < col
        row, col = row[keep], col[keep]
        label = rng.integers(0, 4, nf)
        sep = _separator(label, row, col, nf)
        cut = label[row] != label[col]
        assert np.all(sep[row[cut]] | sep[col[cut]])
        # never larger than taking the lower-part endpoint of every cut edge
        low = np.where(label[row] < label[col], row, col)[cut]
        assert sep.sum() <= np.unique(low).size
