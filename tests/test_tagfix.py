"""fix_tag: a refused tag with the local edit its refusal names (flip, remove a border cap,
split), after which the tag holds (docs/method.md §Rest spread and folds)."""

import numpy as np
import pytest
import zoo

from diffffd import ControlMesh, GhostError, MeshError, Surface, fix_tag, mesh_from_points
from diffffd._surface import untagged_rest_folds


def _refused(mesh: ControlMesh) -> list[int]:
    out = []
    for v in range(mesh.n_points):
        try:
            Surface(mesh.replace(interpolating=[v], tension=None, normal=None), levels=3)
        except GhostError:
            out.append(v)
    return out


@pytest.mark.parametrize("delaunay, seed", [(False, 2), (True, 3)])
def test_every_refused_vertex_of_a_jittered_grid_holds_after_its_fix(delaunay, seed):
    pts, tri = zoo.jittered_grid(8, 8, amount=0.3, seed=seed)
    mesh = mesh_from_points(pts) if delaunay else ControlMesh(pts, tri)
    refused = _refused(mesh)
    assert refused  # these seeds are chosen to have refusals
    for v in refused:
        with pytest.raises(GhostError, match=f"fix_tag\\(mesh, {v}\\)"):
            Surface(mesh.replace(interpolating=[v], tension=None, normal=None), levels=3)
        fixed = fix_tag(mesh, v)
        assert fixed.interpolating == (v,)
        np.testing.assert_array_equal(fixed.points[: mesh.n_points], mesh.points)  # v kept
        ControlMesh(fixed.points, fixed.triangles)  # still a valid mesh
        surface = Surface(fixed, levels=3)  # the tag holds ...
        assert set(surface.rest_folds) <= set(untagged_rest_folds(fixed, 3))  # ... unfolded
        assert fixed.n_points - mesh.n_points <= 1  # a local edit: at most one split


def test_a_tag_that_holds_is_only_tagged_and_bad_input_is_refused():
    pts, tri = zoo.grid(4, 4)
    mesh = ControlMesh(pts, tri)
    fixed = fix_tag(mesh, 5, tension=2.0)
    np.testing.assert_array_equal(fixed.triangles, mesh.triangles)
    assert fixed.interpolating == (5,) and fixed.tension.tolist() == [2.0]
    with pytest.raises(MeshError, match="`vertex` 16 does not exist"):
        fix_tag(mesh, 16)
    with pytest.raises(MeshError, match="`levels`"):
        fix_tag(mesh, 5, levels=0)
