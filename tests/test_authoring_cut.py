"""Straight slits: ``cut`` splits the edges the polyline crosses and puts vertices on it."""

import numpy as np
import pytest
import zoo
from hypothesis import given
from hypothesis import strategies as st

from diffffd import ControlMesh, MeshError, Surface, cut, mesh_from_image, mesh_from_points
from diffffd._authoring._shared import _SHORT_TIP, _boundary_loops_of
from diffffd._authoring.editing import _cut_once, _insert_polyline
from diffffd._surface import untagged_rest_folds


def _distance_to_line(p, a, b):
    d = (b - a) / np.linalg.norm(b - a)
    r = p - a
    return np.abs(r[:, 0] * d[1] - r[:, 1] * d[0])


def _slit_vertices(before: ControlMesh, after: ControlMesh):
    """Vertices of ``after`` on its border that are new or copies (the slit's two sides)."""
    is_b = np.zeros(after.n_points, dtype=bool)
    for loop in _boundary_loops_of(after.triangles, after.n_points):
        is_b[loop] = True
    return np.flatnonzero(is_b & (np.arange(after.n_points) >= before.n_points))


@given(st.integers(0, 10**6), st.floats(-0.6, 0.6), st.booleans())
def test_a_straight_cut_gives_a_straight_slit(seed, slope, across):
    pts, tri = zoo.jittered_grid(8, 8, amount=0.2, seed=seed % 1000)
    mesh = ControlMesh(pts, tri)
    a = np.array([-5.0, 35.0 - 20 * slope])  # outside, left of the mesh: opens to the border
    b = np.array([85.0 if across else 45.0, 35.0 + (70 if across else 30) * slope])
    with_path, path = _insert_polyline(mesh, np.array([a, b]))
    # An end inside the mesh may snap to a vertex within half an edge: the slit then runs
    # straight to that vertex.
    end = b if across else with_path.points[path[-1]]
    assert np.linalg.norm(end - b) <= 0.5 * 10.0 * 1.5
    on_path = with_path.points[path]
    assert path.size >= 6
    assert _distance_to_line(on_path, a, end).max() < 1e-9
    out = cut(mesh, [a, b])
    new = _slit_vertices(mesh, out)
    drawn = _cut_once(mesh, np.array([a, b]), _SHORT_TIP)  # the cut as drawn, unrepaired
    if across or not untagged_rest_folds(drawn, 3):
        assert _distance_to_line(out.points[new], a, end).max() < 1e-9
    else:  # the drawn tip folds: the repaired slit runs straight to a tip near the drawn end
        far = out.points[new][np.argmax(np.linalg.norm(out.points[new] - a, axis=1))]
        assert _distance_to_line(out.points[new], a, far).max() < 1e-9
        assert np.linalg.norm(far - b) <= 1.5 * 10.0 * 1.5
    assert untagged_rest_folds(out, 3) == []
    # the old vertices did not move; the slit is open: one border loop, or two parts across
    np.testing.assert_array_equal(out.points[: mesh.n_points], mesh.points)
    assert len(_boundary_loops_of(out.triangles, out.n_points)) == (2 if across else 1)
    Surface(out, levels=1)


def test_straight_cut_across_a_grid_splits_crossed_edges():
    pts, tri = zoo.grid(6, 6)  # spacing 10: the line y = 23 crosses vertical and diagonal edges
    mesh = ControlMesh(pts, tri)
    out = cut(mesh, [(-3.0, 23.0), (53.0, 23.0)])
    new = np.arange(mesh.n_points, out.n_points)
    np.testing.assert_allclose(out.points[new, 1], 23.0, atol=1e-12)
    assert len(_boundary_loops_of(out.triangles, out.n_points)) == 2  # two parts
    assert abs(sum(abs(a) for a in [out.n_triangles]) - mesh.n_triangles) > 0


def test_mesh_report_counts_components_after_a_cut():
    mask = np.zeros((100, 100), dtype=bool)
    mask[10:90, 10:90] = True
    _, rep = mesh_from_image(mask, n_points=120, cuts=[[(0.0, 50.0), (100.0, 50.0)]])
    assert rep.n_components == 2 and "components:      2" in rep.summary()
    _, rep1 = mesh_from_image(mask, n_points=120)
    assert rep1.n_components == 1


@pytest.mark.parametrize(
    "polyline, match",
    [
        ([(-5, 25), (3, 25), (-5, 26), (3, 26)], "leaves the mesh and comes back|passes vertex"),
        ([(-9, -9), (-1, -5)], "does not pass through the mesh"),
    ],
)
def test_bad_straight_cuts_are_refused(polyline, match):
    pts, tri = zoo.grid(6, 6)
    mesh = ControlMesh(pts, tri)
    with pytest.raises(MeshError, match=match):
        cut(mesh, polyline)


@given(st.integers(0, 10**6), st.floats(0, 2 * np.pi), st.floats(-20, 20))
def test_a_cut_ending_inside_a_random_net_does_not_fold(seed, angle, stop):
    """A slit tip inside the mesh retracts under the border rule; where the drawn tip would
    fold the rest surface, ``cut`` moves it (at most 1.5 median edges) to an end that does
    not (measured before the repair: 6 of 30 such cuts folded)."""
    rng = np.random.default_rng(seed)
    mesh = mesh_from_points(rng.uniform(0, 200, (80, 2)))
    c = mesh.points.mean(0)
    d = np.array([np.cos(angle), np.sin(angle)])
    out = cut(mesh, np.array([c + 150 * d, c + stop * d]))
    assert untagged_rest_folds(out, 3) == []
    assert Surface(out, levels=3).rest_folds == ()
    np.testing.assert_array_equal(out.points[: mesh.n_points], mesh.points)
