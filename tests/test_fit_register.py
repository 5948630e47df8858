"""diffffd.register (diffffd/_fit/register.py) and its initial estimates (diffffd/_fit/flow.py).

Small synthetic pairs with known motion (the oracle is the warp itself): the default fits a
smooth and an occluded pair; refinement adds control points where the warp is; slits keep two
independently moving halves apart; the optional OpenCV initializer's absence falls back to
the search (and ``initial="dis"`` says what to install); ``diffffd fit`` without ``--mesh``.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
import warnings

import numpy as np
import pytest

import diffffd
from diffffd._errors import FitError
from diffffd._fit import flow as flow_module
from diffffd._fit.register import (
    RegisterSettings,
    _edge_faces,
    _motion_cuts,
    grid_mesh,
    register,
    slit_mesh,
)


def _texture(h, w, seed=0):
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    t = gaussian_filter(rng.random((h, w)), 1.5)
    return (t - t.min()) / (t.max() - t.min())


def _warped(image, disp):
    """``target(p + disp(p)) = image(p)`` for a smooth ``disp``: the target is sampled at the
    inverse map (fixed-point iterations), so the true source -> target flow is ``disp``."""
    from scipy.ndimage import map_coordinates

    h, w = image.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    px, py = xx.copy(), yy.copy()
    for _ in range(50):
        d = disp(px, py)
        px, py = xx - d[0], yy - d[1]
    return map_coordinates(image, [py, px], order=3, mode="nearest")


def _epe(result, truth, mask):
    d = result.field().source_to_target
    return float(np.linalg.norm(d - truth, axis=-1)[mask].mean())


@pytest.fixture(scope="module")
def smooth_pair():
    h = w = 64
    src = _texture(h, w)

    def disp(x, y):
        return np.stack([2.0 + 1.0 * np.sin(y / 20.0), 1.0 * np.cos(x / 25.0)])

    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    return src, _warped(src, disp), np.moveaxis(disp(xx, yy), 0, -1)


def _inner(h, w, m=6):
    mask = np.zeros((h, w), bool)
    mask[m:-m, m:-m] = True
    return mask


def test_register_fits_a_smooth_pair_and_carries_its_mesh(smooth_pair, tmp_path):
    src, tgt, truth = smooth_pair
    r = register(src, tgt)
    assert r.success, r.message
    assert _epe(r, truth, _inner(*src.shape)) < 0.15
    fitted = r.mesh()  # no mesh kept by the caller
    assert fitted.n_points == r.surface.mesh.n_points
    diffffd.save_mesh(tmp_path / "m.json", fitted)
    assert diffffd.load_mesh(tmp_path / "m.json").n_points == fitted.n_points
    assert r.report()["success"] and "initial flow" in r.history[-1]["message"]


def test_register_fits_an_occluded_pair(smooth_pair):
    src, tgt, truth = smooth_pair
    tgt = tgt.copy()
    tgt[20:34, 30:44] = 1.0 - _texture(14, 14, seed=3)  # an occluder pasted into the target
    h, w = src.shape
    yy, xx = np.mgrid[0:h, 0:w]
    qx, qy = xx + truth[..., 0], yy + truth[..., 1]
    seen = ~((qx > 18) & (qx < 46) & (qy > 18) & (qy < 36)) & _inner(h, w)
    r = register(src, tgt)
    assert _epe(r, truth, seen) < 0.25


def test_refinement_adds_points_where_the_warp_is():
    h, w = 48, 96
    src = _texture(h, w, seed=1)

    def disp(x, y):  # a ripple finer than the grid on the left half only
        amp = 1.5 * np.exp(-(((x - 24.0) / 12.0) ** 2))
        return np.stack([amp * np.sin(y / 3.0), 0.0 * y])

    tgt = _warped(src, disp)
    settings = RegisterSettings(spacing=12.0, refine_rounds=1, slits=False, refine_residual=0.0)
    r = register(src, tgt, settings=settings)
    base = grid_mesh((h, w), 12.0).n_points
    new = r.surface.mesh.points[base:]
    assert len(new) > 0
    assert np.all(new[:, 0] < 48.0), new[new[:, 0] >= 48.0]
    # where the estimate leaves the images agreeing (below refine_residual), no refinement
    agree = dataclasses.replace(settings, refine_residual=1.0)
    r = register(src, tgt, settings=agree)
    assert r.surface.mesh.n_points == base and "no refinement" in r.history[-1]["message"]


@pytest.mark.parametrize(
    "initial",
    [
        pytest.param("dis", marks=pytest.mark.skipif(
            importlib.util.find_spec("cv2") is None, reason="OpenCV (the flow extra) not installed")),
        "search",
    ],
)  # fmt: skip
def test_slits_keep_two_independently_moving_halves_apart(initial):
    h, w = 64, 64
    src = _texture(h, w, seed=2)

    def disp(x, y):
        return np.stack([np.where(y < 32, 4.0, -4.0), 0.0 * y])

    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    tgt = np.where(yy < 32, _warped(src, lambda x, y: np.stack([4.0 + 0 * x, 0 * y])),
                   _warped(src, lambda x, y: np.stack([-4.0 + 0 * x, 0 * y])))  # fmt: skip
    truth = np.moveaxis(disp(xx, yy), 0, -1)
    r = register(src, tgt, settings=RegisterSettings(initial=initial))
    assert r.surface.mesh.n_points > grid_mesh((h, w), 6.0).n_points  # slit (copies)
    far = _inner(h, w, 10) & (np.abs(yy - 31.5) > 6)  # away from the boundary
    near = _inner(h, w, 10) & (np.abs(yy - 31.5) > 2) & (np.abs(yy - 31.5) <= 6)
    assert _epe(r, truth, far) < 0.3
    smooth = register(src, tgt, settings=RegisterSettings(initial=initial, slits=False))
    # beside the boundary the slit mesh keeps each half's own motion; the smooth one blends
    assert _epe(r, truth, near) < 0.75 * _epe(smooth, truth, near)


def test_motion_cuts_follow_a_boundary_of_low_confidence_but_not_an_occluder():
    # two halves moving apart; beside the boundary every other pixel's confidence is 0 (the
    # estimate's window straddles both motions); in the top right, an occluder's garbage flow
    h, w = 48, 64
    yy, xx = np.mgrid[0:h, 0:w]
    flow = np.zeros((h, w, 2))
    flow[..., 0] = np.where(yy < 24, 4.0, -4.0)
    conf = np.ones((h, w))
    conf[(np.abs(yy - 23.5) < 6) & ((xx + yy) % 2 == 0)] = 0.0
    occ = (xx >= 40) & (yy < 16)
    flow[occ] = 10.0 * np.random.default_rng(0).standard_normal((int(occ.sum()), 2))
    conf[occ] = 0.0
    m = grid_mesh((h, w), 8.0)
    assert np.isclose(m.points[:, 1], 23.5).any()  # a grid row on the boundary
    cuts = _motion_cuts(m, flow_module.Flow(flow, conf, "search", ""), 3.0)
    on_row = np.isclose(m.points[:, 1], 23.5)
    assert len(cuts) == int(on_row.sum()) - 1  # the whole row, border to border
    assert np.all(on_row[cuts])  # and nothing around the occluder


def test_slit_mesh_splits_vertices_along_a_cut_row():
    m = grid_mesh((10, 10), 5.0)
    edges, _ = _edge_faces(m.triangles)
    y = np.unique(m.points[:, 1])[1]  # the second row of grid points
    on = np.all(np.isclose(m.points[edges][:, :, 1], y), axis=1)
    assert on.sum() >= 2
    cut, origin = slit_mesh(m, edges[on])
    row = np.isclose(m.points[:, 1], y)
    # the cut runs border to border: every vertex of the row gets exactly one copy
    assert cut.n_points == m.n_points + int(row.sum())
    assert np.allclose(cut.points, m.points[origin])
    assert np.all(row[origin[m.n_points :]])


def test_search_flow_finds_a_known_shift():
    src = _texture(64, 64, seed=4)
    tgt = _warped(src, lambda x, y: np.stack([5.0 + 0 * x, -3.0 + 0 * y]))
    f = flow_module.search_flow(src, tgt)
    inner = _inner(64, 64, 10)
    assert np.allclose(np.median(f.flow[inner], axis=0), [5.0, -3.0], atol=0.25)
    assert f.confidence[inner].mean() > 0.5


def test_without_opencv_register_falls_back_to_the_search(smooth_pair, monkeypatch):
    src, tgt, truth = smooth_pair
    monkeypatch.setitem(sys.modules, "cv2", None)  # import cv2 raises ImportError
    assert not flow_module.has_opencv()
    r = register(src, tgt, settings=RegisterSettings(refine_rounds=0))
    assert "search" in r.history[-1]["message"] and "pip install" in r.history[-1]["message"]
    assert _epe(r, truth, _inner(*src.shape)) < 0.2
    with pytest.raises(FitError, match="pip install"):
        register(src, tgt, settings=RegisterSettings(initial="dis"))


def test_with_opencv_register_uses_dis(smooth_pair):
    pytest.importorskip("cv2")
    src, tgt, _ = smooth_pair
    r = register(src, tgt, settings=RegisterSettings(refine_rounds=0, slits=False))
    assert "DIS" in r.history[-1]["message"]


@pytest.mark.parametrize(
    "settings, match",
    [
        (dict(initial="raft"), "initial"),
        (dict(spacing=1.0), "spacing"),
        (dict(refine_fraction=0.0), "refine_fraction"),
        (dict(levels=0), "levels"),
    ],
)
def test_bad_settings_name_the_field(settings, match):
    with pytest.raises(FitError, match=match):
        RegisterSettings(**settings)


def test_register_rejects_images_of_two_sizes():
    with pytest.raises(FitError, match="one size"):
        register(np.zeros((20, 20)), np.zeros((20, 24)))


def test_cli_fit_without_mesh(smooth_pair, tmp_path):
    from skimage import io

    from diffffd._cli import main

    src, tgt, truth = smooth_pair
    io.imsave(tmp_path / "a.png", (src * 255).astype(np.uint8), check_contrast=False)
    io.imsave(tmp_path / "b.png", (tgt * 255).astype(np.uint8), check_contrast=False)
    out, field = tmp_path / "fitted.json", tmp_path / "field.npz"
    args = ["fit", "--source", str(tmp_path / "a.png"), "--target", str(tmp_path / "b.png")]
    assert main([*args, "-o", str(out), "--field", str(field), "--no-progress"]) == 0
    scene = diffffd.load_scene(out)
    d = np.load(field)["source_to_target"]
    assert np.linalg.norm(d - truth, axis=-1)[_inner(*src.shape)].mean() < 0.2
    assert scene.mesh.n_points > 4 and len(scene.poses) == 2
    bad = [*args, "-o", str(tmp_path / "x.json"), "--landmarks", str(tmp_path / "p.csv")]
    assert main(bad) == 2 and not (tmp_path / "x.json").exists()


def test_host_path_imports_no_jax(tmp_path):
    """A fresh process registers, writes the field, report and mesh, and runs ``diffffd fit``
    without ``--mesh``, and never imports JAX (the default host solver needs NumPy/SciPy)."""
    import subprocess
    from pathlib import Path

    root = Path(diffffd.__file__).resolve().parents[1]
    code = f"""
import dataclasses
import sys
import warnings
import numpy as np
from diffffd._fit.register import register
from diffffd._io.images import write_image
yy, xx = np.mgrid[0:40, 0:40]
a = 0.5 + 0.4 * np.sin(xx / 3.0) * np.cos(yy / 4.0)
b = 0.5 + 0.4 * np.sin((xx - 1.5) / 3.0) * np.cos(yy / 4.0)
r = register(a, b)
r.field().save({str(tmp_path / "f.npz")!r}); r.report(); r.mesh()
assert r.success, r.message
write_image({str(tmp_path / "a.png")!r}, a); write_image({str(tmp_path / "b.png")!r}, b)
from diffffd._cli import main
args = ["fit", "--source", {str(tmp_path / "a.png")!r}, "--target", {str(tmp_path / "b.png")!r}]
assert main(args + ["-o", {str(tmp_path / "out.json")!r}, "--no-progress"]) == 0
print(sorted(m for m in sys.modules if m.split(".")[0] in ("jax", "jaxlib", "optimistix")))
"""
    env = {**__import__("os").environ, "PYTHONPATH": str(root)}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout[-2000:]
    assert (tmp_path / "out.warped.png").exists() and (tmp_path / "f.npz").exists()


def test_the_host_warped_picture_matches_the_render(smooth_pair):
    """``diffffd fit`` without ``--mesh`` writes its warped picture on the host (the field's
    inverse map); it matches the push render of the same fit away from the border."""
    from diffffd._commands.fit import _warped_on_host

    src, tgt, _ = smooth_pair
    r = register(src, tgt, settings=RegisterSettings(refine_rounds=0))
    host = _warped_on_host(r.field(), src)
    drawn = np.asarray(diffffd.render(r.surface, r.surface.evaluate(r.points), src))
    inner = _inner(*src.shape, 8)
    assert np.abs(host - drawn)[inner].max() < 1e-3


@pytest.mark.parametrize("n", [16, 24, 32])
def test_small_pictures_register_without_the_coverage_warning(n):
    """The made grid's margin scales with the picture: under 48 px it used to trip the image
    fit's "mostly off the image" check (``success: false``)."""
    yy, xx = np.mgrid[0:n, 0:n]
    a = 0.5 + 0.4 * np.sin(xx / 3.0) * np.cos(yy / 4.0)
    b = 0.5 + 0.4 * np.sin((xx - 1.0) / 3.0) * np.cos(yy / 4.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", diffffd.FitWarning)
        r = register(a, b)
    assert r.success and not r.warnings, r.message
    assert abs(float(np.median(r.field().source_to_target[4:-4, 4:-4, 0])) - 1.0) < 0.1


def test_slit_mesh_gives_one_vertex_per_fan_for_random_cuts():
    """Against a plain oracle: every vertex gets one copy per fan of its faces (faces joined
    across uncut edges through it). Random cuts used to hit a key collision in the old
    union-find (a fan's root corner read as a face), which left corner indices as vertices."""
    rng = np.random.default_rng(0)
    m = grid_mesh((79, 64), 6.9)
    tri = np.asarray(m.triangles)
    edges, faces = _edge_faces(tri)
    cuts = edges[rng.choice(len(edges), 36, replace=False)]
    cut, origin = slit_mesh(m, cuts)
    cutset = {tuple(e) for e in cuts}
    fans = 0
    for v in range(m.n_points):  # flood fill each vertex's faces across its uncut edges
        own = [int(f) for f in np.flatnonzero((tri == v).any(axis=1))]
        left = set(own)
        while left:
            fans += 1
            stack = [left.pop()]
            while stack:
                f = stack.pop()
                for (a, b), (f0, f1) in zip(edges, faces, strict=True):
                    if v in (a, b) and (a, b) not in cutset and f in (f0, f1):
                        g = int(f1 if f == f0 else f0)
                        if g in left:
                            left.remove(g)
                            stack.append(g)
    assert cut.n_points == fans
    assert np.allclose(cut.points, m.points[origin])
    assert np.array_equal(origin[np.asarray(cut.triangles)], tri)  # same faces, copied corners


def test_median5_is_scipys_median_filter():
    from scipy.ndimage import median_filter

    rng = np.random.default_rng(0)
    for a in (rng.standard_normal((23, 31)).astype(np.float32).astype(float), rng.random((9, 7))):
        want = median_filter(a, 5, mode="nearest")  # float32 values (the OpenCV path) or not
        np.testing.assert_array_equal(flow_module.median5(a), want)
