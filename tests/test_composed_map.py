"""The composed device map (docs/method.md §Stencils): small surfaces evaluate through one ELL
table of the composed stencil instead of the factors.

Checked against the independent host stencil (``limit_stencil.to_csr()`` / ``level_stencil``
applied to the NumPy ghosts) and against the factorized map; the choice by size is checked on
the maps a surface hands out, never by timing.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import zoo
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

import diffffd._surface as surfmod
from diffffd import ControlMesh, DiffffdError, Surface, evaluate_map, set_interpolating
from diffffd._stencil import composed_arrays


def _slit_mesh():
    pts, tri, cut, _ = zoo.with_slit()
    return ControlMesh(pts, tri, interpolating=[cut[1], 0, 14], tension=[1.3, 0.8, 2.0])


def _meshes():
    return {
        "slit": _slit_mesh(),
        "hole": set_interpolating(ControlMesh(*zoo.with_hole()), [3, 14]),
        "limb": set_interpolating(ControlMesh(*zoo.with_limb()), [1]),
    }


def _pose(mesh, seed):
    rng = np.random.default_rng(seed)
    k = len(mesh.interpolating)
    return (
        mesh.points + rng.normal(0, 1.0, mesh.points.shape),
        rng.uniform(0.5, 2.0, k),
        rng.uniform(-0.5, 0.5, k),
    )


def _host(s, pose, limit=True):
    """The independent value: the composed stencil (host CSR) on the NumPy ghosts."""
    p, t, a = pose
    stencil = s.limit_stencil if limit else s.level_stencil
    return stencil.to_csr() @ s.extended_points_numpy(p, tension=t, normal=a)


def _factorized_map(s, limit=True):
    """The factorized map of ``s`` (whatever the size choice), not cached on the surface."""
    keep = surfmod._COMPOSED_VERTICES
    surfmod._COMPOSED_VERTICES = 0
    try:
        fresh = Surface(s.mesh, levels=s.levels)
        return fresh.surface_map(limit=limit)
    finally:
        surfmod._COMPOSED_VERTICES = keep


@pytest.mark.parametrize(
    ("name", "levels", "limit"),
    [("slit", 0, False), ("hole", 1, True), ("limb", 2, False), ("slit", 3, True)],
)
def test_composed_map_equals_the_stencil_padded_or_not(name, levels, limit):
    mesh = _meshes()[name]
    s = Surface(mesh, levels=levels)
    smap = s.surface_map(limit=limit)
    assert smap.composed is not None and smap.stages == ()  # small: the composed map
    pose = _pose(mesh, levels)
    want = _host(s, pose, limit)
    args = tuple(jnp.asarray(v) for v in pose)
    fn = surfmod._evaluate_jit()  # jitted: one compile, not op-by-op dispatch
    np.testing.assert_allclose(np.asarray(fn(smap, *args)), want, atol=1e-10)
    # traced: the padded (bucketed) composed map, rows past the surface's cut off
    traced = jax.jit(lambda p, t, a: s.evaluate(p, tension=t, normal=a, limit=limit))
    np.testing.assert_allclose(np.asarray(traced(*args)), want, atol=1e-10)


def test_composed_map_equals_the_factorized_map():
    mesh = _meshes()["slit"]
    s = Surface(mesh, levels=2)
    args = tuple(jnp.asarray(v) for v in _pose(mesh, 5))
    factor = _factorized_map(s, limit=False)  # the limit map: in the Hypothesis test below
    assert factor.composed is None and factor.stages
    fn = surfmod._evaluate_jit()
    np.testing.assert_allclose(
        np.asarray(fn(s.surface_map(limit=False), *args)),
        np.asarray(fn(factor, *args)),
        atol=1e-10,
    )


@pytest.fixture(scope="module")
def slit_surface():
    return Surface(_slit_mesh(), levels=1)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10**6), st.floats(0.2, 3.0))
def test_random_poses_match_the_stencil_and_the_factors(slit_surface, seed, scale):
    s = slit_surface
    p, t, a = _pose(s.mesh, seed)
    p = s.mesh.points + scale * (p - s.mesh.points)
    args = (jnp.asarray(p), jnp.asarray(t), jnp.asarray(a))
    fn = surfmod._evaluate_jit()  # one compile per map for all examples
    want = _host(s, (p, t, a))
    np.testing.assert_allclose(np.asarray(fn(s.surface_map(), *args)), want, atol=1e-9)
    if seed % 3 == 0:  # the factorized map on a third of them (its compile is the dear one)
        factor = _factorized_map(s)
        np.testing.assert_allclose(np.asarray(fn(factor, *args)), want, atol=1e-9)


def test_composed_map_gradients_and_vmap(slit_surface):
    s = slit_surface
    p, t, a = (jnp.asarray(v) for v in _pose(s.mesh, 1))
    w = jnp.asarray(np.random.default_rng(0).normal(size=(s.n_vertices, 2)))

    def f(p, t, a):  # traced: the padded composed map
        return jnp.sum(w * s.evaluate(p, tension=t, normal=a))

    check_grads(jax.jit(f), (p, t, a), order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6)
    # Without tags the map is the stencil: its Jacobian in the points is the stencil itself.
    plain = Surface(ControlMesh(*zoo.with_slit()[:2]), levels=1)
    jac = jax.jit(jax.jacrev(plain.evaluate))(jnp.asarray(plain.mesh.points))
    dense = plain.limit_stencil.to_csr().toarray()
    np.testing.assert_allclose(np.asarray(jac)[:, 0, :, 0], dense, atol=1e-12)
    batch = jnp.stack([p, p + 1.0])
    out = jax.jit(jax.vmap(lambda q: evaluate_map(s.surface_map(), q, t, a)))(batch)
    np.testing.assert_allclose(out[1], _host(s, (np.asarray(p) + 1.0, t, a)), atol=1e-10)


def test_the_map_is_chosen_by_size(monkeypatch):
    mesh = _meshes()["hole"]
    s = Surface(mesh, levels=1)
    assert surfmod._uses_composed(s.n_vertices)
    assert s.surface_map().composed is not None
    assert s._padded_map(True)[0].composed is not None
    monkeypatch.setattr(surfmod, "_COMPOSED_VERTICES", s.n_vertices - 1)
    big = Surface(mesh, levels=1)  # one vertex over the threshold: the factors
    assert big.surface_map().composed is None and len(big.surface_map().stages) == 2
    assert big._padded_map(True)[0].composed is None
    assert not surfmod._uses_composed(surfmod._COMPOSED_VERTICES + 1)


def test_composed_arrays_refuse_padding_smaller_than_the_map():
    s = Surface(_meshes()["limb"], levels=1)
    csr = s.limit_stencil.to_csr()
    with pytest.raises(DiffffdError, match=r"cannot be padded to 2 rows"):
        composed_arrays(csr, rows=2)
