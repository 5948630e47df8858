"""Edits without stalls: surfaces and renders of similar size reuse compiled code.

Topology edits change every array shape; padding them into size buckets
(:func:`diffffd._stencil.size_bucket`) lets the jitted evaluation and render of the last mesh
serve the next one. The tests count traces (one per compilation) of the shared jitted
functions across edits (no timing thresholds: experiments/bench_edits.py measures time).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import diffffd._surface as surfmod
from diffffd import Surface, add_points, mesh_from_points, render, set_interpolating
from diffffd._render import _render_jit
from diffffd._stencil import size_bucket
from diffffd._surface import _evaluate


@pytest.fixture(scope="module")
def net():
    rng = np.random.default_rng(0)
    return mesh_from_points(rng.uniform(10, 118, (60, 2)))


def _edit_once(mesh, image):
    s = Surface(mesh, levels=2)
    y = s.evaluate(mesh.points)
    render(s, y, image).block_until_ready()
    return s, y


def test_size_buckets():
    assert [size_bucket(n) for n in (1, 8, 9, 13, 17, 25, 100, 6400)] == [
        8,
        8,
        12,
        16,
        24,
        32,
        128,
        8192,
    ]
    for n in range(1, 3000, 7):
        b = size_bucket(n)
        assert b >= max(n, 8) and b <= 1.5 * max(n, 8)


def test_a_new_topology_of_similar_size_is_not_recompiled(net, monkeypatch):
    monkeypatch.setattr(surfmod, "_HOST_VERTICES", 0)  # the jitted path (not the host one)
    monkeypatch.setattr(surfmod, "_HOST_VERTICES_MAX", 0)
    image = np.random.default_rng(1).uniform(0, 1, (128, 128, 3))
    _edit_once(net, image)
    evals, renders = _evaluate._cache_size(), _render_jit._cache_size()
    edits = [
        add_points(net, [[64.0, 60.0]]),
        set_interpolating(net, [5]),
        add_points(net, [[40.0, 70.0], [80.0, 50.0]]),
    ]
    for mesh in edits:
        assert mesh.n_points != net.n_points or mesh.interpolating != net.interpolating
        s, y = _edit_once(mesh, image)
        np.testing.assert_allclose(np.asarray(y), s.rest, atol=1e-9)
    assert _evaluate._cache_size() == evals
    assert _render_jit._cache_size() == renders


def test_padded_evaluation_equals_the_stencil_and_differentiates(net):
    mesh = set_interpolating(net, [3, 20], tension=[1.5, 0.7], normal=[0.2, -0.1])
    s = Surface(mesh, levels=2)
    rng = np.random.default_rng(2)
    pose = mesh.points + rng.normal(size=mesh.points.shape)
    t, a = np.array([1.2, 0.9]), np.array([0.3, -0.2])
    host = s.limit_stencil.to_csr() @ s.extended_points_numpy(pose, tension=t, normal=a)
    out = s.evaluate(pose, tension=t, normal=a)
    assert out.shape == (s.n_vertices, 2)
    np.testing.assert_allclose(np.asarray(out), host, atol=1e-10)
    level = s.level_stencil.to_csr() @ s.extended_points_numpy(pose)
    np.testing.assert_allclose(np.asarray(s.evaluate(pose, limit=False)), level, atol=1e-10)
    # under jit, grad and vmap (traced padding)
    f = jax.jit(lambda p: s.evaluate(p, tension=jnp.asarray(t), normal=jnp.asarray(a)))
    np.testing.assert_allclose(np.asarray(f(jnp.asarray(pose))), host, atol=1e-10)
    batch = jnp.stack([jnp.asarray(pose), jnp.asarray(pose) + 1.0])
    np.testing.assert_allclose(np.asarray(jax.vmap(s.evaluate)(batch))[1], s.evaluate(pose + 1.0))
    x = jnp.asarray(pose)

    def loss(x, t, a):
        return jnp.sum(s.evaluate(x, tension=t, normal=a)[:50] ** 2)

    check_grads(loss, (x, jnp.asarray(t), jnp.asarray(a)), order=1, modes=("fwd", "rev"))
