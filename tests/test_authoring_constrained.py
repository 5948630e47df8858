"""Constrained edges (diffffd._authoring.constrained) and hand net edits: connect two vertices,
remove triangles, Add and re-Delaunay that keep constrained edges, triangulating inside a
drawn outline. Checked against independent simple code: edges recomputed from the triangles,
point-in-polygon by ray casting, areas by the shoelace formula, scipy's Delaunay."""

from __future__ import annotations

import numpy as np
import pytest
import zoo
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial import Delaunay

from diffffd import (
    Cleanup,
    ControlMesh,
    MeshError,
    add_points,
    connect_vertices,
    constraint_path,
    delaunay_flips,
    flip_edge,
    mesh_from_outline,
    remove_triangles,
)

RAW = Cleanup(min_angle=0, max_cap_angle=180, check_folds=False)


# --------------------------------------------------------------------------------------------
# independent checks


def edges_of(tri) -> set[tuple[int, int]]:
    out = set()
    for t in np.asarray(tri).tolist():
        for j in range(3):
            a, b = t[j], t[(j + 1) % 3]
            out.add((min(a, b), max(a, b)))
    return out


def areas(pts, tri):
    p = np.asarray(pts)[np.asarray(tri)]
    return 0.5 * (
        (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
        - (p[:, 1, 1] - p[:, 0, 1]) * (p[:, 2, 0] - p[:, 0, 0])
    )


def segment_present(mesh: ControlMesh, p, q, tol=1e-6) -> bool:
    """Whether the straight segment p-q is a chain of mesh edges (through the vertices on it)."""
    p, q = np.asarray(p, float), np.asarray(q, float)
    d = q - p
    L = np.hypot(*d)
    rel = mesh.points - p
    t = rel @ d / L**2
    off = np.abs(rel[:, 0] * d[1] - rel[:, 1] * d[0]) / L
    on = np.flatnonzero((off < tol) & (t > -tol / L) & (t < 1 + tol / L))
    chain = on[np.argsort(t[on])]
    if len(chain) < 2:
        return False
    e = edges_of(mesh.triangles)
    return all((min(a, b), max(a, b)) in e for a, b in zip(chain[:-1], chain[1:], strict=True))


def inside_ray(q, loops) -> bool:
    """Even-odd point in polygons by casting a ray to +x."""
    x, y = q
    inside = False
    for loop in loops:
        loop = np.asarray(loop, float)
        for (x1, y1), (x2, y2) in zip(loop, np.roll(loop, -1, axis=0), strict=True):
            if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
                inside = not inside
    return inside


def shoelace(loop) -> float:
    x, y = np.asarray(loop, float).T
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def assert_valid(mesh: ControlMesh, area=None):
    ControlMesh(mesh.points, mesh.triangles, layers=mesh.layers)  # a manifold, oriented net
    a = areas(mesh.points, mesh.triangles)
    assert (a > 0).all()
    if area is not None:
        assert a.sum() == pytest.approx(area, rel=1e-9)


def delaunay_mesh(n, seed):
    """The whole (convex) Delaunay net of well-spread random points."""
    pts, _ = zoo.random_delaunay(n, seed=seed)
    return ControlMesh(pts, zoo.oriented(pts, Delaunay(pts).simplices))


# --------------------------------------------------------------------------------------------
# the bug of add_points on a slit grid


def test_add_points_many_centroids_into_a_slit_grid():
    pts, tri, top, bottom = zoo.with_slit()
    mesh = ControlMesh(pts, tri)
    centroids = mesh.points[mesh.triangles].mean(axis=1)  # (raised KeyError in _Faces.remove)
    out = add_points(mesh, centroids)
    assert out.n_points == mesh.n_points + len(centroids)
    assert_valid(out, areas(pts, tri).sum())
    # the slit is kept: its two sides share no edge
    e = edges_of(out.triangles)
    assert not any((min(a, b), max(a, b)) in e for a in top for b in bottom)


# --------------------------------------------------------------------------------------------
# connect_vertices


@given(st.integers(0, 10_000), st.integers(0, 10_000), st.integers(0, 10_000))
def test_connect_vertices_on_random_nets(seed, ia, ib):
    mesh = delaunay_mesh(24, seed % 50)  # convex: every pair of vertices sees each other
    a, b = ia % mesh.n_points, ib % mesh.n_points
    if a == b:
        with pytest.raises(MeshError, match="itself"):
            connect_vertices(mesh, a, b)
        return
    total = areas(mesh.points, mesh.triangles).sum()
    before = mesh.triangles.copy()
    out = connect_vertices(mesh, a, b)
    np.testing.assert_array_equal(mesh.triangles, before)  # the input is untouched
    np.testing.assert_array_equal(out.points, mesh.points)  # no split without constraints
    assert_valid(out, total)
    assert segment_present(out, mesh.points[a], mesh.points[b])


@given(st.integers(0, 10_000), st.lists(st.integers(0, 10_000), min_size=4, max_size=4))
def test_connect_vertices_keeps_constraints_splitting_them(seed, picks):
    mesh = delaunay_mesh(24, seed % 50)
    n = mesh.n_points
    a, b, c, d = (k % n for k in picks)
    if a == b or c == d:
        return
    total = areas(mesh.points, mesh.triangles).sum()
    one, cons = connect_vertices(mesh, a, b, return_constraints=True)
    two, cons2 = connect_vertices(one, c, d, constraints=cons, return_constraints=True)
    assert_valid(two, total)
    # both segments are edge chains; the first may be split where the second crosses it
    assert segment_present(two, mesh.points[a], mesh.points[b])
    assert segment_present(two, mesh.points[c], mesh.points[d])
    e = edges_of(two.triangles)
    assert {tuple(x) for x in cons2.tolist()} <= e
    assert two.n_points - n <= 1  # at most one crossing of two straight segments


def test_connect_vertices_flips_the_crossed_edges_of_a_grid():
    pts, tri = zoo.grid(4, 3)
    mesh = ControlMesh(pts, tri)  # diagonals (a, a + nx + 1) everywhere
    out = connect_vertices(mesh, 4, 3)  # (0, 10) to (30, 0): across three diagonals
    assert out.n_points == mesh.n_points
    assert segment_present(out, pts[4], pts[3])
    assert_valid(out, 30 * 20)
    path = constraint_path(out, 4, 3)
    assert path.tolist() == [[4, 3]]


def test_connect_vertices_splits_an_edge_on_another_layer():
    from diffffd import set_layers

    pts, tri = zoo.grid(3, 3)
    mesh = set_layers(ControlMesh(pts, tri), [2, 3, 6, 7], 1)  # the right column of cells
    out = connect_vertices(mesh, 3, 2)  # (0, 10) to (20, 0): crosses the layer change x = 10
    assert out.n_points == mesh.n_points + 1
    np.testing.assert_allclose(out.points[-1], [10, 5])
    assert segment_present(out, pts[3], pts[2])
    assert_valid(out, 400)


@pytest.mark.parametrize(
    "mesh_pair, match",
    [
        ((zoo.with_hole, 14, 21), "leaves the mesh"),  # across the hole in the middle
        ((zoo.with_hole, 3, 3), "itself"),
        ((zoo.with_hole, 3, 99), "vertex 99 does not exist"),
    ],
)
def test_connect_vertices_refusals_name_the_offender(mesh_pair, match):
    make, a, b = mesh_pair
    pts, tri = make()
    mesh = ControlMesh(pts, tri)
    with pytest.raises(MeshError, match=match):
        connect_vertices(mesh, a, b)


def test_connect_vertices_across_a_slit_is_refused():
    pts, tri, top, bottom = zoo.with_slit()
    mesh = ControlMesh(pts, tri)
    # from (0, 10) above the slit to (10, 30) below it
    with pytest.raises(MeshError, match="leaves the mesh"):
        connect_vertices(mesh, 6, 19)


# --------------------------------------------------------------------------------------------
# remove_triangles


@given(st.integers(0, 10_000), st.sets(st.integers(0, 10_000), min_size=1, max_size=6))
def test_remove_triangles_on_random_nets(seed, picks):
    mesh = delaunay_mesh(20, seed % 50)
    faces = sorted({k % mesh.n_triangles for k in picks})
    total = areas(mesh.points, mesh.triangles).sum()
    gone = areas(mesh.points, mesh.triangles[faces]).sum()
    try:
        out = remove_triangles(mesh, faces)
    except MeshError as exc:
        msg = str(exc)
        assert "bowtie" in msg or "empty" in msg
        if "bowtie" in msg:  # it names a removed triangle at the named vertex
            v = int(msg.split("leaves vertex ")[1].split()[0])
            f = int(msg.split("removing triangle ")[1].split()[0])
            assert f in faces and v in mesh.triangles[f]
        return
    assert_valid(out, total - gone)
    assert out.n_triangles == mesh.n_triangles - len(faces)


def test_remove_triangles_makes_a_hole_and_a_concave_outline():
    pts, tri = zoo.grid(5, 5)
    mesh = ControlMesh(pts, tri)
    cent = mesh.points[mesh.triangles].mean(axis=1)
    hole = np.flatnonzero((np.abs(cent - 15) < 5).all(axis=1))  # the cell (10..20)²
    notch = np.flatnonzero((cent[:, 0] > 30) & (cent[:, 1] < 10))  # the top right cell
    out = remove_triangles(mesh, np.concatenate([hole, notch]).tolist())
    from diffffd import Surface

    assert len(Surface(out, levels=1).boundary_loops) == 2
    assert_valid(out, 1600 - 100 * (len(hole) + len(notch)) / 2)


# --------------------------------------------------------------------------------------------
# Add and re-Delaunay keep constrained edges


def test_add_points_keeps_a_flipped_edge_as_a_constraint():
    pts, tri = zoo.grid(3, 3)
    mesh = ControlMesh(pts, tri)
    flipped = flip_edge(mesh, (0, 4))  # now (1, 3): not Delaunay-worse, but a hand choice
    (edge,) = edges_of(flipped.triangles) - edges_of(mesh.triangles)
    q = [[4.0, 3.0]]  # near the flipped edge: Lawson flips would take it back
    assert edge not in edges_of(add_points(flipped, q).triangles)
    kept = add_points(flipped, q, constraints=[edge])
    assert edge in edges_of(kept.triangles) or segment_present(kept, pts[1], pts[3])
    assert_valid(kept, 400)
    on = add_points(flipped, [[5.0, 5.0]], constraints=[edge])  # on it: both halves kept
    assert segment_present(on, pts[1], pts[3])


@given(st.integers(0, 10_000))
def test_delaunay_flips_agree_with_scipy_and_keep_constraints(seed):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 100, (18, 2))
    pts = np.concatenate([pts, [[-10, -10], [110, -10], [110, 110], [-10, 110]]])
    ref = Delaunay(pts).simplices
    mesh = ControlMesh(pts, zoo.oriented(pts, ref))
    # two long hand-made edges take the net away from Delaunay
    loose = connect_vertices(connect_vertices(mesh, 0, 5), 3, 9)
    got = delaunay_flips(loose)
    assert edges_of(got.triangles) == edges_of(ref)  # the Delaunay net, as scipy's
    one, cons = connect_vertices(mesh, 0, 5, return_constraints=True)
    two, cons = connect_vertices(one, 3, 9, constraints=cons, return_constraints=True)
    kept = delaunay_flips(two, constraints=cons)
    assert segment_present(kept, pts[0], pts[5]) and segment_present(kept, pts[3], pts[9])
    assert_valid(kept, areas(pts, ref).sum())
    # and it is Delaunay elsewhere: no unconstrained interior edge fails the circle test
    e = edges_of(kept.triangles) - {tuple(c) for c in cons.tolist()}
    opp = {}
    for t in kept.triangles.tolist():
        for j in range(3):
            opp.setdefault((min(t[j], t[j - 1]), max(t[j], t[j - 1])), []).append(t[j - 2])
    p = kept.points
    for (a, b), cs in opp.items():
        if len(cs) == 2 and (a, b) in e:
            c, d = cs
            m = np.array([[*(p[i] - p[d]), ((p[i] - p[d]) ** 2).sum()] for i in (a, b, c)])
            sign = np.sign(areas(p, [[a, b, c]])[0])
            assert sign * np.linalg.det(m) <= 1e-6 * 100**4


# --------------------------------------------------------------------------------------------
# mesh_from_outline

OUTER = np.array([[0, 0], [60, 0], [60, 60], [30, 60], [30, 30], [0, 30]], float)  # concave L
HOLE = np.array([[10, 10], [20, 10], [20, 20], [10, 20]], float)


@given(st.integers(0, 10_000))
def test_mesh_from_outline_keeps_sides_and_edges_inside(seed):
    rng = np.random.default_rng(seed)
    cand = rng.uniform(0, 60, (60, 2))
    inner = np.array([q for q in cand if inside_ray(q, [OUTER, HOLE])][:12])
    edges = [(0, 1)] if len(inner) >= 2 else []
    try:
        mesh, rep = mesh_from_outline(
            inner, [OUTER, HOLE], edges=edges, cleanup=RAW, return_report=True
        )
    except MeshError as exc:  # the one edge crossed the hole's sides
        assert "cross" in str(exc)
        mesh, rep = mesh_from_outline(inner, [OUTER, HOLE], cleanup=RAW, return_report=True)
        edges = []
    assert_valid(mesh, shoelace(OUTER) - shoelace(HOLE))
    for c in mesh.points[mesh.triangles].mean(axis=1):
        assert inside_ray(c, [OUTER, HOLE])
    for loop in (OUTER, HOLE):
        for p, q in zip(loop, np.roll(loop, -1, axis=0), strict=True):
            assert segment_present(mesh, p, q)
    for a, b in edges:
        assert segment_present(mesh, inner[a], inner[b])
    assert not rep.dropped_points


def test_mesh_from_outline_default_cleanup_and_refusals():
    mesh, rep = mesh_from_outline([[45, 45], [15, 25]], OUTER, return_report=True)
    assert rep.dropped_points == ()  # (15, 25) is inside the L's lower arm
    assert_valid(mesh, shoelace(OUTER))
    out, rep = mesh_from_outline([[45, 15], [5, 5]], OUTER, return_report=True)
    assert rep.dropped_points == ()  # both inside
    _, rep = mesh_from_outline([[10, 45]], OUTER, cleanup=RAW, return_report=True)
    assert rep.dropped_points == (0,)  # in the L's notch: outside
    bow = [[0, 0], [20, 20], [20, 0], [0, 20]]  # crosses itself
    with pytest.raises(MeshError, match=r"cross each other at \(10\.0, 10\.0\)"):
        mesh_from_outline([], bow)
    with pytest.raises(MeshError, match="edges"):
        mesh_from_outline([[40, 10], [50, 50]], OUTER, edges=[(0, 7)])


def test_connect_vertices_through_a_vertex_makes_a_path_of_constraints():
    pts, tri = zoo.grid(5, 3)  # diagonals (a, a + 6)
    mesh = ControlMesh(pts, tri)
    out, cons = connect_vertices(mesh, 0, 14, return_constraints=True)  # (0,0)-(40,20) via (20,10)
    assert out.n_points == mesh.n_points
    assert cons.tolist() == [[0, 7], [7, 14]]
    assert constraint_path(out, 0, 14).tolist() == [[0, 7], [7, 14]]
    assert_valid(out, 40 * 20)
    # a constraint on the way is split where the new edge crosses it (a new vertex)
    split, cons2 = connect_vertices(out, 5, 3, constraints=cons, return_constraints=True)
    assert split.n_points == mesh.n_points + 1
    x = split.points[-1]
    assert segment_present(split, pts[0], pts[14]) and segment_present(split, pts[5], pts[3])
    np.testing.assert_allclose(x, [12, 6])  # where (0, 0)-(40, 20) meets (0, 10)-(30, 0)
    assert {tuple(e) for e in cons2.tolist()} <= edges_of(split.triangles)
