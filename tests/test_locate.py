"""Point location: against a brute-force oracle, the tie rule, outside points, errors."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial import Delaunay
from zoo import oriented

from diffffd._errors import DiffffdError
from diffffd._locate import locate_pixels, locate_points


def delaunay_mesh(n=9, size=40.0, seed=0):
    rng = np.random.default_rng(seed)
    g = np.linspace(-1.5, size + 0.5, n)
    x, y = np.meshgrid(g, g)
    pts = np.stack([x.ravel(), y.ravel()], 1)
    pts += rng.uniform(-0.3, 0.3, pts.shape) * (g[1] - g[0])
    return pts, oriented(pts, Delaunay(pts).simplices)


def brute_force(points, rest, tri, tol=1e-9):
    """Barycentric coordinates of every point in every triangle by solving the 2x2 system."""
    a, b, c = rest[tri[:, 0]], rest[tri[:, 1]], rest[tri[:, 2]]
    m = np.stack([b - a, c - a], axis=-1)  # (M, 2, 2)
    minv = np.linalg.inv(m)
    d = points[:, None, :] - a[None]  # (P, M, 2)
    uv = np.einsum("mij,pmj->pmi", minv, d)
    lam = np.concatenate([1 - uv.sum(-1, keepdims=True), uv], axis=-1)  # (P, M, 3)
    inside = np.all(lam >= -tol, axis=-1)
    clear = np.all(np.abs(lam) > tol, axis=-1) | ~inside  # not within tol of an edge
    return lam, inside, clear


@pytest.fixture(scope="module")
def mesh():
    return delaunay_mesh()


def test_matches_brute_force(mesh):
    rest, tri = mesh
    rng = np.random.default_rng(1)
    pts = rng.uniform(-6, 46, (3000, 2))
    loc = locate_points(pts, rest, tri)
    lam, inside, clear = brute_force(pts, rest, tri)
    decided = clear.all(axis=1)  # skip the (improbable) points within 1e-9 of an edge
    assert decided.mean() > 0.99
    expected_in = inside.any(axis=1)
    np.testing.assert_array_equal(loc.inside[decided], expected_in[decided])
    ok = decided & expected_in
    first = np.argmax(inside, axis=1)
    np.testing.assert_array_equal(loc.triangle[ok], first[ok])
    np.testing.assert_allclose(loc.barycentric[ok], lam[ok, first[ok]], atol=1e-10)
    # Outside points carry the documented fill values.
    out = ~loc.inside
    assert out.sum() > 100
    assert np.all(loc.triangle[out] == 0)
    assert np.all(loc.barycentric[out] == 0)


def test_barycentric_reproduces_points(mesh):
    rest, tri = mesh
    rng = np.random.default_rng(2)
    pts = rng.uniform(0, 40, (2000, 2))
    loc = locate_points(pts, rest, tri)
    assert loc.inside.all()
    corners = rest[loc.vertices(tri)]
    np.testing.assert_allclose(np.einsum("pk,pkd->pd", loc.barycentric, corners), pts, atol=1e-9)
    assert np.all(loc.barycentric >= 0)
    np.testing.assert_allclose(loc.barycentric.sum(1), 1.0, atol=1e-12)


def test_pixels_equal_points(mesh):
    rest, tri = mesh
    shape = (37, 45)  # wider than the mesh: some pixels outside
    loc = locate_pixels(shape, rest, tri)
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]]
    ref = locate_points(np.stack([xx.ravel(), yy.ravel()], 1), rest, tri)
    np.testing.assert_array_equal(loc.inside, ref.inside)
    np.testing.assert_array_equal(loc.triangle, ref.triangle)
    np.testing.assert_array_equal(loc.barycentric, ref.barycentric)
    assert loc.inside.reshape(shape)[:, :40].all() and not loc.inside.reshape(shape)[:, 42:].any()


def grid_mesh(n=6, h=4):
    """Regular grid with integer coordinates: pixel centres fall on edges and vertices."""
    x, y = np.meshgrid(np.arange(n + 1) * h, np.arange(n + 1) * h)
    pts = np.stack([x.ravel(), y.ravel()], 1).astype(float)
    tri = []
    for j in range(n):
        for i in range(n):
            a = j * (n + 1) + i
            b, c, d = a + 1, a + n + 1, a + n + 2
            tri += [[a, b, d], [a, d, c]] if (i + j) % 2 else [[a, b, c], [b, d, c]]
    pts_tri = np.array(tri)
    return pts, oriented(pts, pts_tri)


def exact_containment(points, rest, tri):
    """Closed containment with exact integer arithmetic (integer coordinates only)."""
    p = points.astype(np.int64)[:, None, :]
    v = rest.astype(np.int64)[tri]  # (M, 3, 2)
    res = []
    for k in range(3):
        a, b = v[:, k], v[:, (k + 1) % 3]
        res.append(
            (b[:, 0] - a[:, 0]) * (p[..., 1] - a[:, 1])
            - (b[:, 1] - a[:, 1]) * (p[..., 0] - a[:, 0])
        )
    return np.all(np.stack(res, -1) >= 0, axis=-1)  # (P, M)


def test_tie_rule_lowest_index_on_edges_and_vertices():
    rest, tri = grid_mesh()
    perm = np.random.default_rng(3).permutation(len(tri))  # indices unrelated to geometry
    tri = tri[perm]
    shape = (25, 25)
    loc = locate_pixels(shape, rest, tri)
    yy, xx = np.mgrid[0:25, 0:25]
    pts = np.stack([xx.ravel(), yy.ravel()], 1)
    contain = exact_containment(pts, rest, tri)
    assert (contain.sum(1) > 1).sum() > 200  # many ties are exercised
    assert loc.inside.all()
    np.testing.assert_array_equal(loc.triangle, np.argmax(contain, axis=1))
    ref = locate_points(pts.astype(float), rest, tri)
    np.testing.assert_array_equal(ref.triangle, loc.triangle)


def test_outside_hole_and_nonfinite():
    rest, tri = grid_mesh()
    cent = rest[tri].mean(1)
    hole = (cent[:, 0] > 8) & (cent[:, 0] < 16) & (cent[:, 1] > 8) & (cent[:, 1] < 16)
    tri = tri[~hole]
    pts = np.array([[12.0, 12.0], [10.5, 13.0], [8.0, 12.0], [7.9, 12.0], [np.nan, 1.0]])
    pts = np.concatenate([pts, [[np.inf, 3.0], [-0.5, 3.0], [24.0, 24.0], [24.01, 3.0]]])
    loc = locate_points(pts, rest, tri)
    np.testing.assert_array_equal(
        loc.inside, [False, False, True, True, False, False, False, True, False]
    )
    assert np.all(loc.barycentric[~loc.inside] == 0)


@given(
    seed=st.integers(0, 2**31),
    n=st.integers(4, 40),
)
def test_random_delaunay_property(seed, n):
    rng = np.random.default_rng(seed)
    rest = rng.uniform(0, 30, (n, 2))
    try:
        tri = Delaunay(rest).simplices
    except Exception:  # noqa: BLE001 - degenerate point sets
        return
    tri = oriented(rest, tri)
    a, b, c = rest[tri[:, 0]], rest[tri[:, 1]], rest[tri[:, 2]]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    tri = tri[area > 1e-6]
    if len(tri) == 0:
        return
    pts = rng.uniform(-2, 32, (300, 2))
    loc = locate_points(pts, rest, tri)
    lam, inside, clear = brute_force(pts, rest, tri, tol=1e-7)
    decided = clear.all(axis=1)
    np.testing.assert_array_equal(loc.inside[decided], inside.any(1)[decided])
    ok = decided & loc.inside
    np.testing.assert_array_equal(loc.triangle[ok], np.argmax(inside, 1)[ok])


def test_zero_area_triangle_contains_nothing():
    rest = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0], [2.0, 2.0]])
    tri = np.array([[0, 1, 2], [1, 3, 2]])  # the second is degenerate (collinear)
    loc = locate_points(np.array([[2.0, 2.0], [1.0, 1.0]]), rest, tri)
    np.testing.assert_array_equal(loc.triangle, [0, 0])
    assert loc.inside.all()


@pytest.mark.parametrize(
    "points, rest, tri, match",
    [
        (np.zeros((3, 3)), np.zeros((3, 2)), [[0, 1, 2]], "points"),
        (np.zeros((3, 2)), np.zeros((3, 3)), [[0, 1, 2]], "rest"),
        (np.zeros((3, 2)), [[0, 0], [1, 0], [np.nan, 1]], [[0, 1, 2]], "not finite"),
        (np.zeros((3, 2)), [[0, 0], [1, 0], [0, 1]], [[0, 1, 3]], "outside"),
        (np.zeros((3, 2)), [[0, 0], [1, 0], [0, 1]], [[0, 2, 1]], "inverted"),
        (np.zeros((3, 2)), [[0, 0], [1, 0], [0, 1]], [[0, 1]], "triangles"),
        (np.zeros((3, 2)), [[0, 0], [1, 0], [0, 1]], [[0.0, 1.0, 2.0]], "integer"),
    ],
)
def test_bad_input(points, rest, tri, match):
    with pytest.raises(DiffffdError, match=match):
        locate_points(points, np.asarray(rest, float), np.asarray(tri))


def test_bad_shape_for_pixels(mesh):
    rest, tri = mesh
    with pytest.raises(DiffffdError, match="shape"):
        locate_pixels((0, 4), rest, tri)


def test_large_triangle_and_chunks(monkeypatch):
    """One triangle much larger than the pixel tiles and work pieces gives the same answer."""
    import diffffd._locate as locate

    rest = np.array([[-3.0, -2.0], [150.0, 10.0], [20.0, 140.0], [200.0, 200.0]])
    tri = np.array([[0, 1, 2], [1, 3, 2]])
    full = locate_pixels((160, 170), rest, tri)
    monkeypatch.setattr(locate, "_PAIRS_PER_CHUNK", 1000)
    small = locate_pixels((160, 170), rest, tri)
    np.testing.assert_array_equal(full.triangle, small.triangle)
    np.testing.assert_array_equal(full.inside, small.inside)
    yy, xx = np.mgrid[0:160, 0:170]
    pts = np.stack([xx.ravel(), yy.ravel()], 1).astype(float)
    ref = locate_points(pts, rest, tri)
    np.testing.assert_array_equal(full.triangle, ref.triangle)
    lam, inside, clear = brute_force(pts, rest, tri)
    decided = clear.all(1)
    np.testing.assert_array_equal(full.inside[decided], inside.any(1)[decided])
