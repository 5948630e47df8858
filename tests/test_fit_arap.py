"""Landmark and pose fits with rigidity by local-global iterations (diffffd._fit.arap)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import zoo

import diffffd._fit.observations as obsmod
import diffffd._fit.problem as fitmod
from diffffd import ControlMesh, Pins, Regularisation, Surface, Unknowns, fit_landmarks, fit_pose

TAGS = [2, 3, 30, 7, 8, 14, 21]


@pytest.fixture(scope="module")
def tagged():
    pts, tri = zoo.jittered_grid(6, 6, amount=0.15, seed=4)
    return Surface(ControlMesh(pts, tri, interpolating=TAGS), levels=1)


@pytest.fixture(scope="module")
def turned():
    """Non-zero normals: the ghost map mixes x and y."""
    pts, tri = zoo.jittered_grid(6, 6, amount=0.15, seed=4)
    normal = np.linspace(-0.3, 0.3, len(TAGS))
    return Surface(ControlMesh(pts, tri, interpolating=TAGS, normal=normal), levels=1)


def _objective(surface, obs, reg):
    """The fit's own (JAX) cost and its gradient in the control points."""
    setup = fitmod._Setup(surface, Unknowns())
    problem = obsmod._observation_problem(setup, [obs], [1.0], reg, jnp.float64)
    cost_and_grad = jax.jit(
        lambda y: (fitmod._report(y, problem)[1], jax.grad(fitmod._half_cost)(y, problem))
    )

    def at(points):
        cost, grad = cost_and_grad(setup.y0(points=np.asarray(points), dtype=jnp.float64))
        return float(cost), np.asarray(grad["displacement"])

    return at


@pytest.mark.parametrize("name", ["tagged", "turned"])
def test_landmark_fit_with_rigidity_is_a_stationary_point(name, request):
    tagged = request.getfixturevalue(name)
    rng = np.random.default_rng(0)
    src = rng.uniform(8, 42, (8, 2))
    tgt = src + rng.normal(scale=3.0, size=src.shape)
    reg = Regularisation(smoothness=1e-3, rigidity=0.5)
    r = fit_landmarks(tagged, src, tgt, regularisation=reg, atol=1e-9)
    assert r.success, r.message
    assert [h["stage"] for h in r.history] == ["linear", "arap"]
    assert set(r.residuals) == {"landmarks", "smoothness", "rigidity"}
    objective = _objective(tagged, obsmod._landmark_observations(tagged, src, tgt, None, "l"), reg)
    start = fit_landmarks(tagged, src, tgt, regularisation=reg, max_steps=1)
    cost0, g0 = objective(start.points)
    cost, g = objective(r.points)
    assert cost == pytest.approx(r.cost, rel=1e-9)  # the reported cost is the fit's objective
    assert cost < cost0
    assert np.abs(g).max() < 1e-6 * np.abs(g0).max()


def test_pose_fit_with_stiff_data_matches_pins(tagged):
    # Interpolating vertices: the limit surface passes through their control points, so a pose
    # fit of those finest vertices with a tiny rigidity weight is the hard-pinned ARAP problem.
    mesh = tagged.mesh
    targets = mesh.points[TAGS] + np.array([[4.0, -2.0]] * 3 + [[-3.0, 1.0]] * 4)
    np.testing.assert_allclose(
        np.asarray(tagged.evaluate(mesh.points))[TAGS], mesh.points[TAGS], atol=1e-9
    )
    r = fit_pose(tagged, targets, vertices=TAGS, rigidity=1e-6, atol=1e-11, max_steps=5000)
    assert r.success, r.message
    hard = np.asarray(Pins(mesh, TAGS, iterations=5000)(targets))
    np.testing.assert_allclose(r.points, hard, atol=1e-4)


def test_iteration_cap_is_reported(tagged):
    rng = np.random.default_rng(1)
    src = rng.uniform(8, 42, (6, 2))
    r = fit_landmarks(
        tagged, src, src + 5.0 * rng.normal(size=src.shape), rigidity=1.0, max_steps=2
    )
    assert not r.success and r.steps == 2
    assert "arap" in r.message and "maximum number of steps" in r.message
