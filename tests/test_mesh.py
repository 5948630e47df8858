"""ControlMesh validation (docs/method.md §Control mesh): the zoo is valid; bad input is named."""

import numpy as np
import pytest
import zoo

from diffffd import ControlMesh, MeshError


@pytest.mark.parametrize("name", sorted(zoo.VALID))
def test_zoo_meshes_are_valid(name):
    pts, tri = zoo.VALID[name]()
    mesh = ControlMesh(pts, tri)
    assert mesh.n_points == len(pts)
    assert mesh.n_triangles == len(tri)
    a, b, c = (mesh.points[mesh.triangles[:, j]] for j in range(3))
    area = (b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]
    assert np.all(area > 0)


def test_slit_vertices_are_coincident_but_distinct():
    pts, tri, top, bottom = zoo.with_slit()
    mesh = ControlMesh(pts, tri)
    np.testing.assert_array_equal(mesh.points[top], mesh.points[bottom])
    edges = {
        frozenset(e) for t in mesh.triangles for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))
    }
    for u, v in zip(top, bottom, strict=True):
        assert frozenset((u, v)) not in edges


def test_component_is_reoriented_as_a_whole():
    p1, t1 = zoo.grid(3, 3)
    p2, t2 = zoo.fan(5)
    pts = np.concatenate([p1, p2 + 100])
    tri = np.concatenate([t1, (t2 + len(p1))[:, [0, 2, 1]]])  # second component reversed
    mesh = ControlMesh(pts, tri)
    assert mesh.reoriented == (1,)
    np.testing.assert_array_equal(mesh.triangles[: len(t1)], t1)
    np.testing.assert_array_equal(mesh.triangles[len(t1) :], t2 + len(p1))


def test_input_arrays_are_not_modified_and_mesh_is_immutable():
    pts, tri = zoo.grid(3, 3)
    tri_rev = tri[:, [0, 2, 1]].copy()
    before = tri_rev.copy()
    mesh = ControlMesh(pts, tri_rev)
    np.testing.assert_array_equal(tri_rev, before)
    with pytest.raises(ValueError):
        mesh.points[0, 0] = 1.0
    with pytest.raises(AttributeError):
        mesh.points = pts


def _raises(match, *args, **kwargs):
    with pytest.raises(MeshError, match=match) as info:
        ControlMesh(*args, **kwargs)
    assert isinstance(info.value, ValueError)
    return str(info.value)


def test_bowtie_vertex_is_rejected():
    _raises(r"vertex 0 joins 2 separate fans", *zoo.bowtie())


def test_fin_edge_is_rejected():
    msg = _raises(r"non-manifold edge \(0, 1\): it is shared by 3 triangles", *zoo.fin())
    assert "manifold" in msg


def test_flipped_face_is_rejected():
    pts, tri, f = zoo.flipped()
    _raises(rf"triangle {f} = .* is flipped", pts, tri)


def test_nan_point_is_rejected():
    pts, tri = zoo.grid(3, 3)
    pts = pts.copy()
    pts[4, 1] = np.nan
    _raises(r"point 4 is not finite", pts, tri)
    pts[4, 1] = np.inf
    _raises(r"point 4 is not finite", pts, tri)


def test_duplicate_index_in_triangle_is_rejected():
    pts, tri = zoo.grid(3, 3)
    tri = tri.copy()
    tri[2] = [1, 1, 4]
    _raises(r"triangle 2 = \(1, 1, 4\) repeats a vertex index", pts, tri)


def test_duplicate_triangle_is_rejected():
    pts, tri = zoo.grid(3, 3)
    _raises(r"triangles 0 and 8 are duplicates", pts, np.concatenate([tri, tri[:1]]))


def test_out_of_range_index_is_rejected():
    pts, tri = zoo.grid(3, 3)
    tri = tri.copy()
    tri[3, 2] = 9
    _raises(r"triangle 3 = .* vertex index 9 outside \[0, 9\)", pts, tri)
    tri[3, 2] = -1
    _raises(r"triangle 3", pts, tri)


def test_zero_area_triangle_is_rejected():
    pts = np.array([[0, 0], [10, 0], [20, 0], [10, 10.0]])
    _raises(r"triangle 0 = \(0, 1, 2\) has zero area", pts, [[0, 1, 2], [0, 1, 3]])


def test_isolated_vertex_is_rejected():
    pts, tri = zoo.grid(3, 3)
    pts = np.concatenate([pts, [[100.0, 100.0]]])
    _raises(r"vertex 9 is isolated", pts, tri)


def test_overlapping_same_direction_faces_are_rejected():
    pts = np.array([[0, 0], [10, 0], [5, 8], [5, 4.0]])
    _raises(r"triangles 0 and 1 both traverse edge \(0, 1\)", pts, [[0, 1, 2], [0, 1, 3]])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(interpolating=[12]), r"entry 0 tags vertex 12, which does not exist"),
        (dict(interpolating=[1, 1]), r"lists vertex 1 twice"),
        (dict(interpolating=[1, 4], tension=[1.0, 0.0]), r"tension of interpolating vertex 4"),
        (dict(interpolating=[1, 4], tension=[np.nan, 1.0]), r"tension of interpolating vertex 1"),
        (dict(interpolating=[1, 4], tension=[1.0]), r"`tension` must have shape \(2,\)"),
        (dict(interpolating=[4], normal=[np.inf]), r"normal of interpolating vertex 4"),
        (dict(layers=[0, 1]), r"`layers` must have shape \(8,\)"),
    ],
)
def test_bad_tags_are_rejected(kwargs, match):
    pts, tri = zoo.grid(3, 3)
    _raises(match, pts, tri, **kwargs)


@pytest.mark.parametrize(
    ("points", "triangles", "match"),
    [
        (np.zeros((4, 3)), [[0, 1, 2]], r"`points` must have shape \(n, 2\); got \(4, 3\)"),
        ([[0, 0], [1, 0], [0, 1]], [[0, 1, 2, 3]], r"`triangles` must have shape \(m, 3\)"),
        ([[0, 0], [1, 0], [0, 1]], [[0, 1.5, 2]], r"integer vertex indices"),
        ([[0, 0], [1, 0], [0, 1]], np.zeros((0, 3), int), r"`triangles` is empty"),
    ],
)
def test_bad_shapes_are_rejected(points, triangles, match):
    _raises(match, points, triangles)


def test_replace_revalidates():
    pts, tri = zoo.grid(3, 3)
    mesh = ControlMesh(pts, tri, interpolating=[4])
    moved = mesh.replace(points=pts + 1.0)
    assert moved.interpolating == (4,)
    bad = pts.copy()
    bad[0] = np.nan
    with pytest.raises(MeshError, match="point 0"):
        mesh.replace(points=bad)


def test_vectorised_fan_check_agrees_with_the_link_walk(monkeypatch):
    from diffffd import _mesh

    def walk_accepts(tri, n):  # the oracle: the per-vertex link walk alone
        with monkeypatch.context() as m:
            m.setattr(_mesh, "_one_fan_each", lambda t: False)
            try:
                _mesh._check_vertex_fans(tri, n)
            except MeshError:
                return False
        return True

    fan_tri = zoo.fan(5)[1]
    cases = [np.asarray(zoo.VALID[name]()[1]) for name in sorted(zoo.VALID)]
    cases += [zoo.bowtie()[1], np.concatenate([fan_tri, [[0, 6, 7]]])]  # bowtie; disk + fan
    for tri in cases:
        n = int(tri.max()) + 1
        assert _mesh._one_fan_each(tri) == walk_accepts(tri, n), tri
    assert not _mesh._one_fan_each(cases[-1]) and not _mesh._one_fan_each(cases[-2])
