"""Mesh authoring and editing (diffffd._authoring): valid meshes from points and images, slits
that keep two sides independent, and edits that raise on bad input and never touch their input."""

from __future__ import annotations

import numpy as np
import pytest
import zoo
from hypothesis import given
from hypothesis import strategies as st
from matplotlib.path import Path
from skimage import data
from skimage.transform import resize

from diffffd import (
    ControlMesh,
    GhostError,
    ImageError,
    MeshError,
    Surface,
    add_points,
    cut,
    flip_edge,
    mesh_from_image,
    mesh_from_points,
    move_points,
    remove_points,
    remove_triangles,
    set_interpolating,
    set_layers,
    unset_interpolating,
)
from diffffd._authoring import Cleanup, OutlineOptions, object_mask
from diffffd._authoring._shared import _boundary_loops_of
from diffffd._authoring.editing import _insert_polyline

# --------------------------------------------------------------------------------------------
# helpers


def grid_mesh(nx=6, ny=5, h=10.0, **kw) -> ControlMesh:
    pts, tri = zoo.grid(nx, ny, h)
    return ControlMesh(pts, tri, **kw)


def n_loops(mesh: ControlMesh) -> int:
    return len(_boundary_loops_of(mesh.triangles, mesh.n_points))


def covered(surface: Surface, shape) -> np.ndarray:
    """Pixels whose centre lies inside the rest limit surface (even-odd over border loops)."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    xy = np.stack([xx.ravel(), yy.ravel()], 1).astype(float)
    inside = np.zeros(xy.shape[0], dtype=bool)
    for loop in surface.boundary_loops:
        inside ^= Path(surface.rest[loop]).contains_points(xy)
    return inside.reshape(h, w)


def snapshot(mesh: ControlMesh):
    return (
        mesh.points.copy(),
        mesh.triangles.copy(),
        tuple(mesh.interpolating),
        mesh.tension.copy(),
        mesh.normal.copy(),
        mesh.layers.copy(),
    )


def assert_same(mesh: ControlMesh, snap) -> None:
    now = snapshot(mesh)
    for a, b in zip(now, snap, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def ring_mask(size=160, r_out=60.0, r_in=25.0):
    yy, xx = np.mgrid[0:size, 0:size]
    r = np.hypot(xx - size / 2, yy - size / 2)
    return (r <= r_out) & (r >= r_in)


def u_mask(size=160):
    """A 'U': two legs joined at the bottom (a limb-and-gap shape)."""
    m = np.zeros((size, size), dtype=bool)
    m[20:140, 25:65] = True
    m[20:140, 95:135] = True
    m[100:140, 25:135] = True
    return m


# --------------------------------------------------------------------------------------------
# mesh_from_points


def test_points_on_a_grid_triangulate_to_a_valid_mesh():
    pts, _ = zoo.grid(5, 4)
    mesh, rep = mesh_from_points(pts, return_report=True)
    assert isinstance(mesh, ControlMesh)
    assert mesh.n_points == 20 and mesh.n_triangles == 2 * 4 * 3
    np.testing.assert_array_equal(rep.source_index, np.arange(20))
    assert rep.dropped_points == () and rep.n_outside == 0


def test_duplicates_are_dropped_and_reported():
    pts, _ = zoo.grid(4, 4)
    pts = np.concatenate([pts, pts[[5]]])
    mesh, rep = mesh_from_points(pts, return_report=True)
    assert mesh.n_points == 16
    assert rep.dropped_points == (16,)
    np.testing.assert_array_equal(mesh.points, pts[rep.source_index])


def test_polygon_with_hole_gives_an_annulus():
    ang = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    outer = 50 + 40 * np.stack([np.cos(ang), np.sin(ang)], 1)
    inner = 50 + 15 * np.stack([np.cos(ang[::2]), np.sin(ang[::2])], 1)
    r = np.linspace(20, 35, 3)
    mid = np.concatenate([50 + rr * np.stack([np.cos(ang + rr), np.sin(ang + rr)], 1) for rr in r])
    mesh, rep = mesh_from_points(
        np.concatenate([outer, inner, mid]), polygon=[outer, inner], return_report=True
    )
    assert rep.n_outside > 0
    assert n_loops(mesh) == 2
    cent = mesh.points[mesh.triangles].mean(axis=1)
    assert np.all(np.hypot(*(cent - 50).T) > 15)


def test_mask_restriction_keeps_the_gap_of_a_u_open():
    m = u_mask(80)
    yy, xx = np.mgrid[0:80:6, 0:80:6]
    pts = np.stack([xx.ravel(), yy.ravel()], 1).astype(float) + 0.3
    mesh = mesh_from_points(pts, mask=m)
    cent = mesh.points[mesh.triangles].mean(axis=1)
    assert m[np.rint(cent[:, 1]).astype(int), np.rint(cent[:, 0]).astype(int)].all()
    assert n_loops(mesh) == 1


def test_bowtie_vertex_is_split_or_reported():
    # two squares that touch at one corner (10, 10)
    pts = np.array([[0, 0], [10, 0], [0, 10], [10, 10], [20, 10], [10, 20], [20, 20]], float)
    sq1 = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    sq2 = sq1 + 10
    mesh, rep = mesh_from_points(pts, polygon=[sq1, sq2], return_report=True)
    assert rep.split_vertices == (3,)
    assert mesh.n_points == 8
    copies = np.flatnonzero(rep.source_index == 3)
    assert copies.size == 2
    np.testing.assert_array_equal(mesh.points[copies[0]], mesh.points[copies[1]])
    with pytest.raises(MeshError, match="point 3 .*bowtie"):
        mesh_from_points(pts, polygon=[sq1, sq2], cleanup=Cleanup(bowtie="raise"))


def test_tags_follow_the_points_and_dropped_tags_are_reported():
    pts, _ = zoo.grid(4, 4)
    pts = np.concatenate([pts, [[200.0, 200.0]]])  # far point: outside the polygon
    square = np.array([[-1, -1], [31, -1], [31, 31], [-1, 31]], float)
    mesh, rep = mesh_from_points(
        pts, polygon=square, interpolating=[16, 5, 0], tension=[2.0, 3.0, 4.0], return_report=True
    )
    assert rep.dropped_tags == (16,)
    assert [int(rep.source_index[v]) for v in mesh.interpolating] == [5, 0]
    np.testing.assert_array_equal(mesh.tension, [3.0, 4.0])


def test_border_slivers_are_peeled():
    pts, _ = zoo.grid(4, 3)
    pts = np.concatenate([pts, [[15.0, -0.05]]])  # nearly on the top border: a hull sliver
    mesh, rep = mesh_from_points(pts, return_report=True)
    assert rep.n_slivers >= 1
    from diffffd._authoring._shared import _min_angles

    assert _min_angles(mesh.points, mesh.triangles).min() > 0.5


def test_border_caps_are_peeled_so_the_vertex_can_be_tagged():
    """A vertex just inside a straight border (a 157 degree angle facing it): no ghost spread
    avoids a fold, so its tag is refused while the cap is kept; peeled (the default), the
    vertex lies on the border and its tag fits."""
    pts, _ = zoo.grid(4, 3)
    pts = np.concatenate([pts, [[15.0, 1.0]]])  # 2 atan(5 / 1) = 157.4 degrees at (15, 1)
    kept, rep0 = mesh_from_points(pts, cleanup=Cleanup(max_cap_angle=180), return_report=True)
    assert rep0.n_caps == 0
    v = int(np.flatnonzero(rep0.source_index == 12)[0])
    with pytest.raises(GhostError, match=f"vertex {v}"):
        Surface(set_interpolating(kept, [v]), levels=3)
    mesh, rep = mesh_from_points(pts, return_report=True)
    assert rep.n_caps == 1 and "1 border cap triangles dropped" in str(rep)
    assert len(mesh.triangles) == len(kept.triangles) - 1
    v = int(np.flatnonzero(rep.source_index == 12)[0])
    assert v in {int(x) for loop in Surface(mesh, levels=1).boundary_loops for x in loop}
    s = Surface(set_interpolating(mesh, [v]), levels=3)
    assert s.rest_folds == ()
    np.testing.assert_allclose(np.asarray(s.evaluate(mesh.points))[v], mesh.points[v], atol=1e-4)
    # a net of caps only (nearly collinear points) is kept, not peeled away
    flat, rep = mesh_from_points(
        [[0, 0], [10, 0], [20, 0], [5, 0.5], [15, 0.5]], return_report=True
    )
    assert flat.n_triangles == 3 and rep.n_caps == 0


@pytest.mark.parametrize("seed, vertex", [(2, 11), (5, 39)])
def test_a_refused_tag_says_which_edit_lets_it_fit(seed, vertex):
    """A refused interior tag names its widest angle and the edit that lets it fit: remove
    the border cap it faces, or flip the interior edge it faces (random nets where that
    works: the message says "may")."""
    mesh = mesh_from_points(np.random.default_rng(seed).uniform(0, 100, (40, 2)))
    with pytest.raises(GhostError, match="widest angle") as info:
        Surface(set_interpolating(mesh, [vertex]), levels=3)
    msg = str(info.value)
    if "remove_triangles" in msg:
        f = int(msg.split("remove_triangles(mesh, [")[1].split("]")[0])
        fixed = remove_triangles(mesh, [f])
    else:
        a, b = (int(x) for x in msg.split("flip_edge(mesh, (")[1].split(")")[0].split(","))
        fixed = flip_edge(mesh, (a, b))
    s = Surface(set_interpolating(fixed, [vertex]), levels=3)
    assert s.rest_folds == ()


@given(st.lists(st.floats(-50, 50), min_size=6, max_size=6))
def test_corner_angles_sum_to_a_half_turn(xy):
    from diffffd._mesh import corner_angles

    p = np.asarray(xy).reshape(3, 2)
    a, b, c = (np.linalg.norm(p[i] - p[j]) for i, j in ((1, 2), (2, 0), (0, 1)))
    e1, e2 = p[1] - p[0], p[2] - p[0]
    if min(a, b, c) < 1e-3 or abs(e1[0] * e2[1] - e1[1] * e2[0]) < 1e-3:
        return  # degenerate
    got = corner_angles(p, np.array([[0, 1, 2]]))[0]
    want = np.degrees(
        np.arccos(np.clip([(b * b + c * c - a * a) / (2 * b * c), (a * a + c * c - b * b) / (2 * a * c),
                           (a * a + b * b - c * c) / (2 * a * b)], -1, 1))
    )  # law of cosines, the angle at corner j opposite side j  # fmt: skip
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert got.sum() == pytest.approx(180.0)


@pytest.mark.parametrize(
    "points, kw, match",
    [
        ([[0, 0], [1, 1], [2, 2], [3, 3]], {}, "collinear"),
        ([[0, 0], [1, np.nan], [2, 0]], {}, "row 1 is not finite"),
        ([[0, 0, 0], [1, 1, 1], [2, 0, 0]], {}, r"shape \(k, 2\)"),
        ([[0, 0], [1, 0], [0, 1]], {"interpolating": [5]}, "vertex 5"),
        ([[0, 0], [1, 0], [0, 1]], {"polygon": [[50, 50], [60, 50], [60, 60]]}, "no triangle"),
    ],
)
def test_mesh_from_points_rejects_bad_input(points, kw, match):
    with pytest.raises(MeshError, match=match):
        mesh_from_points(points, **kw)


# A value of the wrong type is a MeshError/ImageError naming the field; under the test suite's
# runtime type checker (jaxtyping + beartype) the annotation catches it first, a TypeError
# naming the same field.
WRONG_TYPE = (MeshError, ImageError, TypeError)


def test_settings_objects_of_the_wrong_type_are_refused():
    pts = [[0, 0], [1, 0], [0, 1]]
    with pytest.raises(WRONG_TYPE, match="cleanup"):
        mesh_from_points(pts, cleanup={"bowtie": "split"})
    with pytest.raises(WRONG_TYPE, match="outline"):
        mesh_from_image(ring_mask(64, 30, 10), outline={"dark": True})


@pytest.mark.parametrize(
    "kw, error",
    [
        ({"min_angle": 60}, MeshError),
        ({"min_angle": -1}, MeshError),
        ({"max_cap_angle": 90}, MeshError),
        ({"max_cap_angle": 180.5}, MeshError),
        ({"bowtie": "merge"}, MeshError),
        ({"fold_levels": 0}, MeshError),
        ({"fold_levels": 7}, MeshError),
        ({"max_cap_angle": True}, WRONG_TYPE),
        ({"check_folds": "yes"}, WRONG_TYPE),
        ({"fold_levels": 2.0}, WRONG_TYPE),
    ],
)
def test_cleanup_rejects_values_out_of_range(kw, error):
    with pytest.raises(error, match=next(iter(kw))):
        Cleanup(**kw)


def test_cleanup_keywords_still_work_with_a_deprecation_warning():
    pts = np.random.default_rng(5).uniform(0, 100, (20, 2))
    new, new_rep = mesh_from_points(
        pts, cleanup=Cleanup(max_cap_angle=180, check_folds=False), return_report=True
    )
    with pytest.warns(DeprecationWarning, match=r"cleanup=Cleanup\(max_cap_angle=\.\.\."):
        old, old_rep = mesh_from_points(
            pts, max_cap_angle=180, check_folds=False, return_report=True
        )
    np.testing.assert_array_equal(old.triangles, new.triangles)
    assert old_rep.n_caps == new_rep.n_caps == 0
    # an old keyword goes on top of the object passed
    with pytest.warns(DeprecationWarning):
        both = mesh_from_points(pts, cleanup=Cleanup(max_cap_angle=180), check_folds=False)
    np.testing.assert_array_equal(both.triangles, new.triangles)
    with pytest.warns(DeprecationWarning), pytest.raises(MeshError, match="fold_levels"):
        mesh_from_points(pts, fold_levels=0)
    with pytest.raises(TypeError, match="unexpected keyword"):
        mesh_from_points(pts, min_angel=1.0)
    assert Cleanup() == Cleanup(min_angle=1, max_cap_angle=150, fold_levels=3)


@given(
    st.integers(8, 60),
    st.integers(0, 10_000),
    st.floats(0.0, 0.45),
)
def test_random_points_in_a_random_region_always_give_a_valid_mesh(n, seed, hole):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 100, (n, 2))
    ang = np.linspace(0, 2 * np.pi, 9, endpoint=False)
    outer = 50 + 48 * np.stack([np.cos(ang), np.sin(ang)], 1)
    polys = [outer] + ([50 + 100 * hole * np.stack([np.cos(ang), np.sin(ang)], 1)] if hole else [])
    try:
        mesh = mesh_from_points(pts, polygon=polys)
    except MeshError as exc:
        assert "no triangle" in str(exc)
        return
    assert isinstance(mesh, ControlMesh)  # constructed, hence validated


# --------------------------------------------------------------------------------------------
# mesh_from_image


def _check_image_mesh(mask, mesh, rep, *, tol_max, tol_mean, cover=0.98):
    assert isinstance(mesh, ControlMesh)
    assert rep.n_points == mesh.n_points and rep.n_triangles == mesh.n_triangles
    surf = Surface(mesh, levels=rep.levels)
    inside = covered(surf, mask.shape)
    assert (inside & mask).sum() / mask.sum() >= cover
    assert (inside & ~mask).sum() / max(inside.sum(), 1) <= 1 - cover
    assert rep.border_error_max <= tol_max, rep.summary()
    assert rep.border_error_mean <= tol_mean, rep.summary()
    return surf


def test_horse_mask_mesh_covers_the_horse_and_follows_its_outline():
    mask = resize(~data.horse(), (256, 256), order=0) > 0.5
    mesh, rep = mesh_from_image(mask, n_points=400)
    assert 0.9 * 400 <= mesh.n_points <= 1.1 * 400
    assert rep.pinned > 0.8 * (rep.pinned + len(rep.unpinned))
    _check_image_mesh(mask, mesh, rep, tol_max=2.5, tol_mean=0.4)


def test_coins_threshold_gives_one_outline_per_coin():
    img = resize(data.coins(), (152, 192), anti_aliasing=True)
    mesh, rep = mesh_from_image(img, n_points=500)
    assert rep.n_outlines >= 10
    mask = object_mask(img)
    _check_image_mesh(mask, mesh, rep, tol_max=2.0, tol_mean=0.3, cover=0.93)


def test_coins_smaller_than_the_spacing_keep_their_shape():
    # 24 coins (thresholded, pinholes filled, specks dropped), each smaller than the spacing
    # (21 px at 300 points): each gets an interior point, so its outline samples are not
    # triangulated into ears whose tips cannot be pinned (before: 109 of 350 border vertices
    # unpinned, IoU 0.970 against the mask).
    from scipy import ndimage

    img = resize(data.coins(), (152, 192), anti_aliasing=True)
    parts, _ = ndimage.label(ndimage.binary_fill_holes(object_mask(img)))
    size = np.bincount(parts.ravel())
    mask = ((size >= 20) & (np.arange(size.size) > 0))[parts]
    mesh, rep = mesh_from_image(mask, n_points=300)
    assert (rep.n_outlines, rep.n_holes) == (24, 0)
    assert len(rep.unpinned) <= 0.05 * rep.pinned, rep.summary()
    inside = covered(Surface(mesh, levels=3), mask.shape)
    assert (inside & mask).sum() / (inside | mask).sum() >= 0.975


def test_ring_mask_keeps_its_hole():
    mask = ring_mask()
    mesh, rep = mesh_from_image(mask, n_points=250)
    assert (rep.n_outlines, rep.n_holes) == (1, 1)
    surf = _check_image_mesh(mask, mesh, rep, tol_max=0.6, tol_mean=0.2)
    assert len(surf.boundary_loops) == 2


def test_u_mask_keeps_its_gap_and_legs():
    mask = u_mask()
    mesh, rep = mesh_from_image(mask, n_points=250)
    surf = _check_image_mesh(mask, mesh, rep, tol_max=1.5, tol_mean=0.3)
    assert len(surf.boundary_loops) == 1
    gap = np.zeros_like(mask)
    gap[25:95, 70:90] = True  # well inside the gap between the legs
    assert not (covered(surf, mask.shape) & gap).any()


def test_unpinned_border_is_fitted_through_the_outline():
    mask = ring_mask()
    mesh, rep = mesh_from_image(mask, n_points=250, pin_border=False)
    assert rep.border_fitted and rep.pinned == 0 and mesh.interpolating == ()
    _check_image_mesh(mask, mesh, rep, tol_max=0.6, tol_mean=0.2)


def test_alpha_channel_and_dark_objects():
    mask = ring_mask(96, 40, 15)
    rgba = np.zeros(mask.shape + (4,))
    rgba[..., :3] = 0.3
    rgba[..., 3] = mask
    m1, r1 = mesh_from_image(rgba, n_points=120)
    gray = np.where(mask, 0.1, 0.9)
    m2, r2 = mesh_from_image(gray, n_points=120, outline=OutlineOptions(dark=True))
    for r in (r1, r2):
        assert (r.n_outlines, r.n_holes) == (1, 1)
    np.testing.assert_array_equal(object_mask(gray, dark=True), mask)


def test_image_cuts_make_slits():
    mask = np.zeros((120, 120), dtype=bool)
    mask[10:110, 10:110] = True
    mesh0, _ = mesh_from_image(mask, n_points=200)
    mesh, rep = mesh_from_image(mask, n_points=200, cuts=[[(10, 60), (60, 60)]])
    assert mesh.n_points > mesh0.n_points
    # (the straight slit ends inside a control triangle: its unpinned tip rounds off by a
    # fraction of the 7.9 px spacing)
    assert rep.border_error_max < 2.0


@pytest.mark.parametrize(
    "image, kw, error, match",
    [
        (np.zeros((50, 50), dtype=bool), {}, ImageError, "empty"),
        (np.ones((50, 50, 5)), {}, ImageError, "shape"),
        (np.full((50, 50), np.nan), {}, ImageError, "NaN"),
        (ring_mask(64, 30, 10), {"n_points": 3}, MeshError, "n_points"),
    ],
)
def test_mesh_from_image_rejects_bad_input(image, kw, error, match):
    with pytest.raises(error, match=match):
        mesh_from_image(image, **kw)


@pytest.mark.parametrize(
    "kw, error",
    [
        ({"threshold": float("nan")}, ImageError),
        ({"smooth": -1.0}, MeshError),
        ({"margin": float("nan")}, MeshError),
        ({"min_area": -2}, MeshError),
        ({"threshold": "half"}, WRONG_TYPE),
        ({"dark": 1}, WRONG_TYPE),
    ],
)
def test_outline_options_reject_values_out_of_range(kw, error):
    with pytest.raises(error, match=next(iter(kw))):
        OutlineOptions(**kw)


def test_outline_keywords_still_work_with_a_deprecation_warning():
    gray = np.where(ring_mask(64, 30, 10), 0.1, 0.9)
    new_mesh, new_rep = mesh_from_image(
        gray, n_points=60, outline=OutlineOptions(dark=True, margin=2.0)
    )
    with pytest.warns(DeprecationWarning, match=r"outline=OutlineOptions\(dark=\.\.\., margin="):
        old_mesh, old_rep = mesh_from_image(gray, n_points=60, dark=True, margin=2.0)
    np.testing.assert_array_equal(old_mesh.points, new_mesh.points)
    np.testing.assert_array_equal(old_mesh.triangles, new_mesh.triangles)
    assert old_rep.summary() == new_rep.summary()
    with pytest.warns(DeprecationWarning), pytest.raises(MeshError, match="smooth"):
        mesh_from_image(gray, n_points=60, smooth=-1.0)


# --------------------------------------------------------------------------------------------
# cut: a slit keeps the two sides independent


def test_cut_from_the_border_duplicates_the_path_but_not_its_tip():
    mesh = grid_mesh(6, 5)
    with_path, path = _insert_polyline(mesh, np.array([(0.0, 20.0), (30.0, 20.0)]))
    assert with_path.n_points == mesh.n_points  # the line runs along existing edges
    np.testing.assert_array_equal(mesh.points[path], [[0, 20], [10, 20], [20, 20], [30, 20]])
    out = cut(mesh, [(0, 20), (30, 20)])
    assert out.n_points == mesh.n_points + 3  # border end + 2 inner path vertices; tip kept
    np.testing.assert_array_equal(out.points[: mesh.n_points], mesh.points)
    copies = np.arange(mesh.n_points, out.n_points)
    np.testing.assert_array_equal(out.points[copies], [[0, 20], [10, 20], [20, 20]])
    # copies are used only by faces to the right of the walk (on screen: below, y > 20)
    cent = out.points[out.triangles].mean(axis=1)
    uses_copy = np.isin(out.triangles, copies).any(axis=1)
    assert np.all(cent[uses_copy, 1] > 20)
    assert n_loops(out) == 1
    assert out.n_triangles == mesh.n_triangles


def test_interior_cut_opens_a_slit_loop():
    mesh = grid_mesh(7, 5)
    out = cut(mesh, [(10, 20), (50, 20)])
    assert out.n_points == mesh.n_points + 3  # both tips inside: not duplicated
    assert n_loops(out) == 2


def test_cut_across_splits_the_mesh():
    mesh = grid_mesh(5, 5)
    out = cut(mesh, [(0, 20), (40, 20)])
    assert out.n_points == mesh.n_points + 5
    assert n_loops(out) == 2


def test_cut_copies_inherit_tags():
    mesh = grid_mesh(6, 5, interpolating=[13, 0], tension=[2.0, 1.0])  # 13 = (10, 20)
    out = cut(mesh, [(0, 20), (30, 20)])
    copy = int(np.flatnonzero((out.points == [10, 20]).all(axis=1))[-1])
    assert copy >= mesh.n_points and copy in out.interpolating
    assert out.tension[list(out.interpolating).index(copy)] == 2.0
    assert out.interpolating[:2] == (13, 0)


def _side_move(nx, tip_x, move_x, h=10.0):
    """A grid with a slit y = 20 from the left border to x = tip_x; return meshes and a move."""
    mesh = grid_mesh(nx, 5, h)
    out = cut(mesh, [(0, 20), (tip_x, 20)])
    pts = out.points
    # the lower side: vertices below the slit plus the copies on it (to the right of the walk)
    lower = (pts[:, 1] > 20) | (np.arange(out.n_points) >= mesh.n_points)
    movers = np.flatnonzero(lower & (pts[:, 0] <= move_x))
    rng = np.random.default_rng(1)
    delta = np.zeros_like(pts)
    delta[movers] = rng.normal(0, 2.0, (movers.size, 2))
    return mesh, out, delta


def _upper_side(surf: Surface, mesh: ControlMesh) -> np.ndarray:
    """Finest vertices all of whose finest triangles descend from control faces above y = 20."""
    above = mesh.points[mesh.triangles].mean(axis=1)[:, 1] < 20
    face_above = above[surf.face_parent]
    n = surf.rest.shape[0]
    in_below = np.zeros(n, dtype=bool)
    in_below[surf.triangles[~face_above].ravel()] = True
    return ~in_below


def test_slit_keeps_the_two_sides_independent_after_subdivision():
    mesh, out, delta = _side_move(nx=12, tip_x=80, move_x=30)
    surf = Surface(out, levels=3)
    before = np.asarray(surf.evaluate(out.points))
    after = np.asarray(surf.evaluate(out.points + delta))
    moved = np.linalg.norm(after - before, axis=1) > 1e-12
    rest = surf.rest
    assert moved.any()
    upper = _upper_side(surf, out)
    assert upper.sum() > 0.3 * upper.size
    assert not moved[upper].any()  # nothing on the other side moves
    on_slit = np.flatnonzero((np.abs(rest[:, 1] - 20) < 1e-9) & (rest[:, 0] < 30))
    # finest vertices on the slit come in coincident pairs, one per side: exactly one moves
    keys = {}
    for i in on_slit.tolist():
        keys.setdefault(tuple(np.round(rest[i], 9)), []).append(i)
    pairs = [v for v in keys.values() if len(v) == 2]
    assert len(pairs) >= 8
    for a, b in pairs:
        assert moved[a] != moved[b]


def test_without_the_cut_the_same_move_reaches_the_other_side():
    mesh, out, delta = _side_move(nx=12, tip_x=80, move_x=30)
    moved_rows = np.flatnonzero(np.linalg.norm(delta, axis=1) > 0)
    orig_delta = np.zeros_like(mesh.points)
    orig_delta[moved_rows[moved_rows < mesh.n_points]] = delta[
        moved_rows[moved_rows < mesh.n_points]
    ]
    slit_rows = (np.abs(mesh.points[:, 1] - 20) < 1e-9) & (mesh.points[:, 0] <= 30)
    orig_delta[slit_rows] = 1.0
    surf = Surface(mesh, levels=2)
    moved = (
        np.linalg.norm(
            np.asarray(surf.evaluate(mesh.points + orig_delta))
            - np.asarray(surf.evaluate(mesh.points)),
            axis=1,
        )
        > 1e-12
    )
    assert moved[_upper_side(surf, mesh)].any()


def test_pinned_slit_sides_move_independently():
    mesh, out, delta = _side_move(nx=12, tip_x=80, move_x=30)
    is_b = np.zeros(out.n_points, dtype=bool)
    for loop in _boundary_loops_of(out.triangles, out.n_points):
        is_b[loop] = True
    tip = int(np.flatnonzero((out.points == [80, 20]).all(axis=1))[0])
    tagged = [int(v) for v in np.flatnonzero(is_b) if v != tip]
    out = set_interpolating(out, tagged)
    surf = Surface(out, levels=2)
    assert len(surf.ghost_owner) == 2 * len(tagged)
    moved = (
        np.linalg.norm(
            np.asarray(surf.evaluate(out.points + delta)) - np.asarray(surf.evaluate(out.points)),
            axis=1,
        )
        > 1e-12
    )
    assert moved.any() and not moved[_upper_side(surf, out)].any()


@pytest.mark.parametrize(
    "polyline, match",
    [
        ([(11, 21), (12, 22)], "opens nothing"),
        ([(-5, -5), (-1, -9)], "does not pass through the mesh"),
        ([(0, 20), (40, 20), (10, 20)], "twice"),
        ([(0, np.nan), (30, 20)], "not finite"),
        ([(0, 20)], "at least 2"),
    ],
)
def test_bad_cuts_raise_and_leave_the_mesh_unchanged(polyline, match):
    mesh = grid_mesh(6, 5)
    snap = snapshot(mesh)
    with pytest.raises(MeshError, match=match):
        cut(mesh, polyline)
    assert_same(mesh, snap)


# --------------------------------------------------------------------------------------------
# other edits


def test_remove_triangles_drops_isolated_vertices_and_keeps_tags_and_layers():
    mesh = grid_mesh(4, 4, interpolating=[15, 5], tension=[2.0, 3.0])
    mesh = set_layers(mesh, [0, 17], 4)
    corner = np.flatnonzero(np.isin(mesh.triangles, [15]).any(axis=1))  # corner (30, 30)
    out = remove_triangles(mesh, corner.tolist())
    assert out.n_points == mesh.n_points - 1
    assert out.interpolating == (5,)
    np.testing.assert_array_equal(out.tension, [3.0])
    assert out.n_triangles == mesh.n_triangles - corner.size
    kept = np.setdiff1d(np.arange(mesh.n_triangles), corner)
    np.testing.assert_array_equal(out.layers, mesh.layers[kept])
    assert out.layers[0] == 4


def test_remove_triangles_that_leave_a_bowtie_raises():
    mesh = grid_mesh(3, 3)  # faces of vertex 4 = (10, 10): remove two opposite ones' sides
    faces = np.flatnonzero(np.isin(mesh.triangles, [4]).any(axis=1))
    keep_two = [int(faces[0]), int(faces[3])]
    victims = [int(f) for f in faces if f not in keep_two]
    with pytest.raises(MeshError, match="vertex 4 .*bowtie"):
        remove_triangles(mesh, victims + [int(f) for f in range(8) if f not in faces])


def test_add_points_inside_and_on_an_edge():
    mesh = grid_mesh(4, 4, interpolating=[5])
    mesh = set_layers(mesh, list(range(mesh.n_triangles)), 2)
    out = add_points(mesh, [(14.0, 13.0), (20.0, 5.0)])
    assert out.n_points == mesh.n_points + 2
    np.testing.assert_array_equal(out.points[-2:], [[14, 13], [20, 5]])
    assert out.n_triangles == mesh.n_triangles + 2 + 2
    assert out.interpolating == (5,)
    assert set(out.layers.tolist()) == {2}
    np.testing.assert_array_equal(out.points[: mesh.n_points], mesh.points)


def test_add_points_is_locally_delaunay():
    mesh = grid_mesh(5, 5)
    out = add_points(mesh, [(21.0, 19.0)])
    p = out.points
    # every interior edge is locally Delaunay: opposite angles sum to at most pi
    from diffffd._authoring._shared import _Faces
    from diffffd._authoring.editing import _incircle

    faces = _Faces(out.triangles, out.layers)
    for (a, b), f in faces.side.items():
        g = faces.side.get((b, a))
        if g is None:
            continue
        t1, t2 = faces.tri[f], faces.tri[g]
        c = t1[(t1.index(a) + 2) % 3]
        d = t2[(t2.index(b) + 2) % 3]
        assert _incircle(p, a, b, c, d) <= 1e-6


def test_remove_interior_point_refills_its_hole():
    mesh = grid_mesh(5, 5, interpolating=[0, 12], tension=[1.0, 2.0])
    out = remove_points(mesh, [12])
    assert out.n_points == mesh.n_points - 1
    assert out.n_triangles == mesh.n_triangles - 2
    assert n_loops(out) == 1
    assert out.interpolating == (0,)
    holed = remove_points(mesh, [12], fill=False)
    assert n_loops(holed) == 2


def test_remove_border_point():
    mesh = grid_mesh(5, 5)
    out = remove_points(mesh, [2])  # middle of the top border
    assert out.n_points == mesh.n_points - 1 and n_loops(out) == 1
    corner = remove_points(mesh, [0])
    assert corner.n_points == mesh.n_points - 1


def test_move_points_and_inversion():
    mesh = grid_mesh(4, 4)
    out = move_points(mesh, [5], [(12.0, 11.0)])
    np.testing.assert_array_equal(out.points[5], [12, 11])
    with pytest.raises(MeshError, match="vertex 5 inverts"):
        move_points(mesh, [5], [(35.0, 35.0)])


def test_flip_edge_keeps_face_indices():
    mesh = grid_mesh(3, 3)
    a, b = 0, 4  # the diagonal of the first cell
    out = flip_edge(mesh, (a, b))
    assert out.n_triangles == mesh.n_triangles
    edges = {
        frozenset(e) for t in out.triangles for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))
    }
    assert frozenset((0, 4)) not in edges and frozenset((1, 3)) in edges
    back = flip_edge(out, (1, 3))
    assert {frozenset(t) for t in back.triangles.tolist()} == {
        frozenset(t) for t in mesh.triangles.tolist()
    }


def test_tag_and_layer_edits():
    mesh = grid_mesh(4, 4)
    m1 = set_interpolating(mesh, [5, 6], tension=[2.0, 3.0], normal=0.1)
    assert m1.interpolating == (5, 6)
    m2 = set_interpolating(m1, [6, 9], tension=4.0)
    assert m2.interpolating == (5, 6, 9)
    np.testing.assert_array_equal(m2.tension, [2.0, 4.0, 4.0])
    m3 = unset_interpolating(m2, [5])
    assert m3.interpolating == (6, 9)
    m4 = set_layers(m3, [0, 1], 3)
    assert m4.layers[:2].tolist() == [3, 3] and m4.interpolating == (6, 9)


# every editing function: invalid input raises MeshError and leaves its input unchanged
_BAD_EDITS = [
    (remove_triangles, ([99],), "triangle 99"),
    (remove_triangles, ([0, 0],), "more than once"),
    (remove_triangles, (list(range(18)),), "empty mesh"),
    (cut, ([(11, 11), (11.5, 11.5)],), "opens nothing"),
    (add_points, ([(500.0, 5.0)],), "outside every triangle"),
    (add_points, ([(10.0, 10.0)],), "coincides with vertex 5"),
    (add_points, ([(np.inf, 1.0)],), "not finite"),
    (remove_points, ([16],), "vertex 16"),
    (remove_points, (list(range(16)),), "no triangle"),
    (move_points, ([5], [(35.0, 35.0)]), "inverts"),
    (move_points, ([5, 6], [(1.0, 1.0)]), "one row per listed vertex"),
    (move_points, ([5], [(np.nan, 1.0)]), "not finite"),
    (flip_edge, ((0, 1),), "border"),
    (flip_edge, ((0, 15),), "not an edge"),
    (flip_edge, ((0, 99),), "does not exist"),
    (set_interpolating, ([99],), "vertex 99"),
    (set_interpolating, ([3],), None),  # valid control: must not raise
    (unset_interpolating, ([3],), "not interpolating"),
    (set_layers, ([0], 1.5), "integer"),
    (set_layers, ([-1], 1), "triangle -1"),
]


@pytest.mark.parametrize("fn, args, match", _BAD_EDITS, ids=lambda x: getattr(x, "__name__", None))
def test_invalid_edits_raise_and_leave_the_input_unchanged(fn, args, match):
    mesh = grid_mesh(4, 4, interpolating=[5], tension=[2.0])
    snap = snapshot(mesh)
    if match is None:
        assert isinstance(fn(mesh, *args), ControlMesh)
    else:
        with pytest.raises(MeshError, match=match):
            fn(mesh, *args)
    assert_same(mesh, snap)


def test_set_interpolating_rejects_bad_tension():
    mesh = grid_mesh(4, 4)
    with pytest.raises(MeshError, match="tension"):
        set_interpolating(mesh, [5], tension=-1.0)


def test_flip_needs_a_strictly_convex_quad_and_one_layer():
    pts = [(0.0, 0.0), (10.0, 0.0), (5.0, 5.0), (12.0, -1.0)]
    mesh = ControlMesh(pts, [(0, 1, 2), (1, 0, 3)])
    snap = snapshot(mesh)
    with pytest.raises(MeshError, match="not strictly convex"):
        flip_edge(mesh, (0, 1))
    assert_same(mesh, snap)
    ok = ControlMesh([(0.0, 0.0), (10.0, 0.0), (5.0, 5.0), (5.0, -5.0)], [(0, 1, 2), (1, 0, 3)])
    assert isinstance(flip_edge(ok, (1, 0)), ControlMesh)
    with pytest.raises(MeshError, match="different layers"):
        flip_edge(set_layers(ok, [1], 2), (0, 1))


@given(st.integers(0, 10_000), st.integers(1, 5))
def test_random_edit_sequences_keep_meshes_valid(seed, k):
    rng = np.random.default_rng(seed)
    mesh = mesh_from_points(rng.uniform(0, 100, (30, 2)))
    for _ in range(k):
        op = rng.integers(4)
        try:
            if op == 0:
                f = int(rng.integers(mesh.n_triangles))
                c = mesh.points[mesh.triangles[f]].mean(axis=0)
                mesh = add_points(mesh, [c])
            elif op == 1:
                mesh = remove_points(mesh, [int(rng.integers(mesh.n_points))])
            elif op == 2:
                mesh = set_interpolating(mesh, [int(rng.integers(mesh.n_points))])
            else:
                e = mesh.triangles[int(rng.integers(mesh.n_triangles))][:2]
                mesh = flip_edge(mesh, (int(e[0]), int(e[1])))
        except MeshError:
            pass  # a refused edit is fine; the mesh must stay the valid previous one
        assert isinstance(mesh, ControlMesh)
