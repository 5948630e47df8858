"""Displacement fields of fits for other tools: skimage.transform.warp, SimpleITK, .npz
(docs/method.md §Pull warp)."""

import numpy as np
import pytest
import zoo
from scipy.ndimage import gaussian_filter
from skimage.transform import warp

from diffffd import ControlMesh, Surface, displacement_field, fit_landmarks, render
from diffffd._warp import PullWarp

H, W = 40, 44


@pytest.fixture(scope="module")
def fitted():
    """A smooth landmark fit (linear: no compilation) and a textured source image."""
    pts, tri = zoo.grid(6, 6, h=10.0)
    surface = Surface(ControlMesh(pts - 4.0, tri), levels=2)
    rng = np.random.default_rng(0)
    src_pts = rng.uniform(6, 36, (12, 2))
    tgt_pts = src_pts + np.stack([1.5 * np.sin(src_pts[:, 1] / 9), np.cos(src_pts[:, 0] / 11)], 1)
    r = fit_landmarks(surface, src_pts, tgt_pts, smoothness=1e-2)
    img = gaussian_filter(rng.random((H, W)), 1.5)
    return surface, r, (img - img.min()) / (img.max() - img.min())


def _lands_on_source(field):
    """Target pixels whose source position is on the source image, half a pixel inside (where
    every resampler agrees: no border rule is involved)."""
    yy, xx = np.mgrid[0:H, 0:W].astype(float)
    back = np.stack([xx, yy], -1) + field.target_to_source
    return (back >= 0.5).all(-1) & (back[..., 0] <= W - 1.5) & (back[..., 1] <= H - 1.5)


def test_warping_the_source_with_the_field_gives_the_fitted_render(fitted):
    surface, r, src = fitted
    field = r.field((H, W))
    assert field.source_to_target.shape == (H, W, 2) and field.target_to_source.shape == (H, W, 2)
    warped = warp(src, field.inverse_map, output_shape=(H, W), order=1)
    rendered = np.asarray(render(surface, surface.evaluate(r.points), src, shape=(H, W)))
    inside = field.target_valid & _lands_on_source(field)
    assert inside.sum() > 0.7 * H * W
    np.testing.assert_allclose(warped[inside], rendered[inside], atol=1e-9)


def test_the_two_directions_are_inverse_to_each_other(fitted):
    surface, r, _ = fitted
    field = r.field((H, W), target_shape=(H + 4, W))
    # Forward field = the pull warp's deformed pixel positions minus the pixel centres.
    pw = PullWarp.from_surface(surface, (H, W))
    pos = np.asarray(pw.positions(surface.evaluate(r.points)))
    rest = np.asarray(pw.rest_positions())
    got = field.source_to_target.reshape(-1, 2)[np.asarray(pw.pixels)]
    np.testing.assert_allclose(got, pos - rest, atol=1e-9)
    # phi^-1(phi(p)) = p, away from the border (interpolation of a smooth map).
    back = field.inverse_map(pos)
    inner = (rest > 6).all(1) & (rest[:, 0] < W - 7) & (rest[:, 1] < H - 7)
    assert np.abs(back - rest)[inner].max() < 0.05
    assert field.target_valid.shape == (H + 4, W)


def test_simpleitk_reads_the_exported_transform(fitted):
    sitk = pytest.importorskip("SimpleITK")
    surface, r, src = fitted
    field = r.field((H, W))
    moving = sitk.GetImageFromArray(src)
    out = sitk.Resample(moving, moving, field.to_sitk(), sitk.sitkLinear, 0.0, sitk.sitkFloat64)
    warped = warp(src, field.inverse_map, output_shape=(H, W), order=1)
    inside = field.target_valid & _lands_on_source(field)
    np.testing.assert_allclose(sitk.GetArrayFromImage(out)[inside], warped[inside], atol=1e-6)


def test_the_field_file_holds_both_directions(fitted, tmp_path):
    surface, r, _ = fitted
    field = displacement_field(surface, r.points, shape=(H, W))
    field.save(tmp_path / "f.npz")
    with np.load(tmp_path / "f.npz") as z:
        np.testing.assert_array_equal(z["target_to_source"], field.target_to_source)
        np.testing.assert_array_equal(z["source_valid"], field.source_valid)
        assert "phi(p) - p" in str(z["convention"])
    with pytest.raises(ValueError, match="shape"):
        fit_landmarks(surface, [[10.0, 10.0]], [[11.0, 10.0]]).field()
