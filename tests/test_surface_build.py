"""Every net builds, every vertex can be tagged (invariant rest-pose, docs/method.md §Ghosts).

Property tests: random point sets (uniform, clustered, a ring of landmarks) give nets whose rest
surface does not fold; on jittered grids (up to 30 % jitter) every vertex, border and interior,
can be tagged, alone or all at once, without a rest fold the untagged mesh lacks, and the
tagged vertices are interpolated exactly.
"""

import numpy as np
import pytest
import zoo
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from diffffd import Cleanup, ControlMesh, GhostError, MeshError, Surface, mesh_from_points
from diffffd._ghosts import _balanced_fractions
from diffffd._surface import untagged_rest_folds


def _points(kind: str, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if kind == "uniform":
        return rng.uniform(0, 200, (n, 2))
    if kind == "clustered":
        centres = rng.uniform(0, 200, (4, 2))
        return np.concatenate([rng.normal(c, 8.0, (n // 4 + 1, 2)) for c in centres])
    ang = rng.uniform(0, 2 * np.pi, n)  # a ring of landmarks, with noise
    return np.stack([100 + 80 * np.cos(ang), 100 + 60 * np.sin(ang)], 1) + rng.normal(0, 2, (n, 2))


@given(
    st.sampled_from(["uniform", "clustered", "ring"]), st.integers(12, 160), st.integers(0, 10**6)
)
def test_every_random_point_set_builds_without_rest_folds(kind, n, seed):
    pts = _points(kind, n, seed)
    mesh, report = mesh_from_points(pts, return_report=True)
    assert Surface(mesh, levels=3).rest_folds == ()
    assert untagged_rest_folds(mesh, 3) == []
    # What was peeled is reported in input indices and is gone from the mesh.
    kept = {tuple(sorted(report.source_index[t].tolist())) for t in mesh.triangles}
    for t in report.folded:
        assert all(0 <= v < len(pts) for v in t)
        assert tuple(sorted(t)) not in kept


def test_peeled_folds_are_counted_in_the_report():
    pts = np.random.default_rng(5).uniform(0, 100, (20, 2))
    # border caps kept: here they are what folds (peeled as caps by default, n_caps == 2)
    mesh, report = mesh_from_points(pts, cleanup=Cleanup(max_cap_angle=180), return_report=True)
    assert report.folded and "folding border triangles peeled" in str(report)
    assert mesh_from_points(pts, return_report=True)[1].folded == ()
    raw, raw_report = mesh_from_points(
        pts, cleanup=Cleanup(max_cap_angle=180, check_folds=False), return_report=True
    )
    assert raw_report.folded == () and Surface(raw, levels=3).rest_folds != ()
    assert mesh.n_triangles == raw.n_triangles - len(report.folded)
    with pytest.raises(MeshError, match="fold_levels"):
        mesh_from_points(pts, cleanup=Cleanup(fold_levels=0))


def _jittered(seed: int, amount: float):
    pts, tri = zoo.jittered_grid(6, 6, amount=amount, seed=seed)
    try:
        return ControlMesh(pts, tri)
    except MeshError:  # the jitter flipped a triangle: not a valid mesh
        return None


def _tagged(mesh, tags):
    return mesh.replace(interpolating=tags, tension=None, normal=None)


def _exact(surface, pose, tags):
    for st_ in (surface.level_stencil, surface.limit_stencil):
        out = st_.to_csr() @ surface.extended_points_numpy(pose)
        np.testing.assert_allclose(out[tags], pose[tags], atol=1e-10)


def _widest_angle_at(mesh) -> np.ndarray:
    """Per control vertex, the widest interior angle (degrees) at it in its triangles."""
    tri = np.asarray(mesh.triangles)
    p = np.asarray(mesh.points)[tri]  # (M, 3, 2)
    widest = np.zeros(mesh.n_points)
    for i in range(3):
        u, w = p[:, (i + 1) % 3] - p[:, i], p[:, (i + 2) % 3] - p[:, i]
        cos = np.sum(u * w, 1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1))
        np.maximum.at(widest, tri[:, i], np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return widest


@settings(max_examples=6)
@given(st.integers(0, 10**6), st.floats(0.0, 0.3))
@example(seed=227379, amount=0.296875)  # vertex 15 is the 164-degree apex of a sliver
@example(seed=9797, amount=0.296875)  # vertex 25: 162 degrees, the fold in the next triangle
def test_every_vertex_of_a_jittered_grid_can_be_tagged(seed, amount):
    """Every vertex can be tagged (exact, no new folds), except the apex of a sliver (an
    angle over 150 degrees at it in one of its control triangles, which Hypothesis finds at
    the largest jitters): that one is refused by a GhostError naming it and a triangle of its
    own (the one its ghosts fold, which need not be the sliver)."""
    mesh = _jittered(seed, amount)
    assume(mesh is not None)
    own = set(Surface(mesh, levels=2).rest_folds)
    pose = mesh.points + np.random.default_rng(seed).normal(scale=2.0, size=mesh.points.shape)
    widest = _widest_angle_at(mesh)
    refused = []
    for v in range(mesh.n_points):
        try:
            s = Surface(_tagged(mesh, [v]), levels=2)
        except GhostError as e:
            assert e.vertex == v and v in mesh.triangles[e.triangle], str(e)
            assert widest[v] > 150.0, str(e)
            refused.append(v)
            continue
        assert set(s.rest_folds) <= own
        _exact(s, pose, [v])
    if refused:  # (tagging every vertex would meet the same refusal)
        return
    every = list(range(mesh.n_points))
    s = Surface(_tagged(mesh, every), levels=2)
    assert set(s.rest_folds) <= own
    _exact(s, pose, every)


def test_loose_ghosts_on_a_short_border_edge_are_pulled_in():
    # Adjacent border tags whose default ghosts would cross on their short shared edge.
    mesh = _jittered(10, 0.3)
    s = Surface(_tagged(mesh, [11, 17]), levels=2)
    assert s.rest_folds == () and s.layout.spread.max() < 1


@given(st.integers(3, 12), st.integers(0, 10**6))
def test_interior_fractions_balance_their_ring_and_stay_in_range(k, seed):
    rng = np.random.default_rng(seed)
    ang = np.sort(rng.uniform(0, 2 * np.pi, k))
    assume(np.max(np.diff(np.concatenate([ang, [ang[0] + 2 * np.pi]]))) < np.pi * 0.95)
    E = np.stack([np.cos(ang), np.sin(ang)], 1) * rng.uniform(0.2, 5.0, (k, 1))
    s = _balanced_fractions(E, 0)
    assert np.all(s > 0) and s.max() <= 0.5 + 1e-15
    np.testing.assert_allclose(s @ E, 0, atol=1e-12 * np.abs(E).max())


def test_regular_ring_gets_one_third_and_a_vertex_outside_its_ring_is_refused():
    ang = 2 * np.pi * np.arange(6) / 6
    E = np.stack([np.cos(ang), np.sin(ang)], 1)
    np.testing.assert_allclose(_balanced_fractions(E, 0), 1 / 3, atol=1e-12)
    with pytest.raises(GhostError, match="vertex 4: its neighbours do not surround it"):
        _balanced_fractions(E[:3] + [2.0, 0.0], 4)
