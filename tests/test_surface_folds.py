"""Folded rest surfaces (invariant rest-pose, docs/method.md) and pose fold diagnostics.

Subdivision is defined for every valid mesh: a raw Delaunay net whose border slivers fold
under Loop's border rule still builds, evaluates and matches the plain Loop oracle; what
textures from the rest pose refuses it, naming the control triangle.
"""

import jax.numpy as jnp
import numpy as np
import pytest
import zoo
from oracle import plain_limit_positions, plain_loop_step, same_point_sets
from scipy.spatial import Delaunay

from diffffd import ControlMesh, MeshError, Renderer, Surface, render
from diffffd._mesh import signed_areas


def _folded_net():
    """A raw Delaunay net of 20 random points whose rest surface folds (border slivers)."""
    rng = np.random.default_rng(5)
    pts = rng.uniform(0, 100, (20, 2))
    return ControlMesh(pts, zoo.oriented(pts, Delaunay(pts).simplices))


def _plain_folds(points, triangles, parent_of):
    area = signed_areas(points, triangles)
    return sorted(set(parent_of[area <= 0].tolist()))


def test_a_folded_net_builds_and_lists_its_folds():
    mesh = _folded_net()
    s = Surface(mesh, levels=2)
    assert s.rest_folds, "the fixture should fold"
    # Independent count: two plain Loop steps, then the limit masks.
    p1, t1 = plain_loop_step(mesh.points, mesh.triangles)
    p2, t2 = plain_loop_step(p1, t1)
    parent = np.repeat(np.arange(mesh.n_triangles), 16)
    plain = sorted(
        set(_plain_folds(p2, t2, parent))
        | set(_plain_folds(plain_limit_positions(p2, t2), t2, parent))
    )
    assert list(s.rest_folds) == plain
    assert all(0 <= f < mesh.n_triangles for f in s.rest_folds)


@pytest.mark.parametrize("levels", [1, 2])
def test_loop_oracle_on_folded_meshes(levels):
    mesh = _folded_net()
    s = Surface(mesh, levels=levels)
    p, t = mesh.points, mesh.triangles
    for _ in range(levels):
        p, t = plain_loop_step(p, t)
    ours = s.level_stencil.to_csr() @ s.extended_points_numpy()
    assert same_point_sets(ours, p, tol=1e-10)
    assert same_point_sets(s.rest, plain_limit_positions(p, t), tol=1e-10)
    # Evaluation in JAX works on a folded rest too, and is the stencil.
    pose = mesh.points + 3.0
    np.testing.assert_allclose(np.asarray(s.evaluate(pose)), s.rest + 3.0, atol=1e-10)


def test_texturing_a_folded_rest_is_refused_naming_the_control_triangle():
    mesh = _folded_net()
    s = Surface(mesh, levels=2)
    f = s.rest_folds[0]
    image = np.zeros((16, 16))
    for call in (
        lambda: s.check_rest(),
        lambda: Renderer.from_surface(s, shape=(16, 16)),
        lambda: render(s, s.rest, image),
    ):
        with pytest.raises(MeshError, match=rf"control triangle {f} .*mesh_from_points") as info:
            call()
        assert info.value.triangle == f
    # The same points through the builder: no fold, texturing works.
    from diffffd import mesh_from_points

    good = Surface(mesh_from_points(mesh.points), levels=2)
    assert good.rest_folds == ()
    good.check_rest()


def test_pose_folds_lists_the_inverted_finest_triangles():
    pts, tri = zoo.grid(4, 4)
    s = Surface(ControlMesh(pts, tri), levels=2)
    assert s.folds(s.rest).size == 0
    pose = pts.copy()
    pose[5] = [45.0, 45.0]  # drag an interior vertex across the mesh
    fine = np.asarray(s.evaluate(jnp.asarray(pose)))
    folds = s.folds(fine)
    area = signed_areas(fine, s.triangles)
    np.testing.assert_array_equal(folds, np.flatnonzero(area <= 0))
    assert folds.size and folds.dtype == np.int64
    assert set(s.face_parent[folds].tolist()) & {int(f) for f in np.flatnonzero((tri == 5).any(1))}
    with pytest.raises(MeshError, match="finest vertices"):
        s.folds(pose)
