"""Bilinear sampling and the pull warp: values, masks, gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.ndimage import map_coordinates
from scipy.spatial import Delaunay
from zoo import oriented

from diffffd._errors import ImageError
from diffffd._locate import locate_pixels
from diffffd._warp import PullWarp, sample_bilinear

jax.config.update("jax_enable_x64", True)


def smooth_image(h, w, c=None, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    chans = []
    for _ in range(c or 1):
        f = rng.uniform(1, 4, 2)
        ph = rng.uniform(0, 6, 2)
        chans.append(
            0.5 + 0.25 * np.sin(f[0] * 6 * xx + ph[0]) + 0.25 * np.cos(f[1] * 6 * yy + ph[1])
        )
    img = np.stack(chans, -1)
    return img[..., 0] if c is None else img


@pytest.fixture(scope="module")
def mesh():
    rng = np.random.default_rng(0)
    g = np.linspace(3.0, 27.0, 7)
    x, y = np.meshgrid(g, g)
    pts = np.stack([x.ravel(), y.ravel()], 1)
    pts[:, :] += rng.uniform(-1.0, 1.0, pts.shape)
    return pts, oriented(pts, Delaunay(pts).simplices)


@pytest.fixture(scope="module")
def warp(mesh):
    return PullWarp.build(*mesh, (32, 32))


# --- sample_bilinear ---------------------------------------------------------------------------


@pytest.mark.parametrize("channels", [None, 1, 3, 4])
def test_sample_matches_map_coordinates(channels):
    img = np.random.default_rng(1).random((9, 13) if channels is None else (9, 13, channels))
    rng = np.random.default_rng(2)
    xy = np.stack([rng.uniform(0, 12, 500), rng.uniform(0, 8, 500)], 1)
    xy[:20] = np.round(xy[:20])  # exact pixel centres too
    xy[20:25, 0] = 12.0  # the last column and row
    xy[25:30, 1] = 8.0
    val, valid = sample_bilinear(img, xy)
    assert bool(valid.all())
    cols = img[..., None] if channels is None else img
    ref = np.stack(
        [
            map_coordinates(cols[..., k], [xy[:, 1], xy[:, 0]], order=1)
            for k in range(cols.shape[2])
        ],
        -1,
    )
    ref = ref[..., 0] if channels is None else ref
    np.testing.assert_allclose(np.asarray(val), ref, atol=1e-12)


def test_sample_border_extension_and_fill():
    img = np.random.default_rng(3).random((6, 7, 3))
    xy = np.array(
        [[-0.5, 2.0], [-0.2, 2.5], [6.4, 0.0], [3.0, 5.5], [-0.51, 2.0], [3.0, 5.51], [np.nan, 1.0]]
    )
    val, valid = sample_bilinear(img, xy, fill=jnp.array([0.25, 0.5, 0.75]))
    np.testing.assert_array_equal(np.asarray(valid), [True, True, True, True, False, False, False])
    ref = np.stack(
        [
            map_coordinates(img[..., k], [xy[:4, 1], xy[:4, 0]], order=1, mode="nearest")
            for k in range(3)
        ],
        -1,
    )
    np.testing.assert_allclose(np.asarray(val[:4]), ref, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(val[4:]), np.tile([0.25, 0.5, 0.75], (3, 1)))


def test_sample_single_pixel_and_batch_shape():
    val, valid = sample_bilinear(np.full((1, 1), 0.3), np.zeros((2, 5, 2)) + 0.2)
    assert val.shape == (2, 5) and valid.shape == (2, 5)
    np.testing.assert_allclose(np.asarray(val), 0.3)


def test_sample_gradients():
    img = jnp.asarray(smooth_image(10, 12, 3))
    rng = np.random.default_rng(4)
    xy = jnp.asarray(np.stack([rng.uniform(0.1, 10.9, 40), rng.uniform(0.1, 8.9, 40)], 1))
    frac = np.abs(np.asarray(xy) - np.round(np.asarray(xy)))
    assert frac.min() > 1e-3  # away from the kinks at pixel centres

    def f(xy, img):
        return jnp.sum(sample_bilinear(img, xy)[0] ** 2)

    check_grads(f, (xy, img), order=1, modes=["fwd", "rev"], eps=1e-6)


def test_sample_gradients_finite_everywhere():
    img = jnp.asarray(smooth_image(8, 8, 3))
    xy = jnp.array(
        [[0.0, 0.0], [7.0, 7.0], [-0.5, 3.0], [7.5, 3.0], [3.0, 3.0], [-4.0, 2.0], [3.0, 1e9]]
        + [[jnp.nan, 2.0], [jnp.inf, 1.0]]
    )

    def f(xy, img):
        return jnp.sum(sample_bilinear(img, xy, fill=0.5)[0])

    gx, gi = jax.grad(f, argnums=(0, 1))(xy, img)
    assert np.all(np.isfinite(np.asarray(gx))) and np.all(np.isfinite(np.asarray(gi)))
    np.testing.assert_array_equal(np.asarray(gx[5:]), 0.0)


@pytest.mark.parametrize("shape", [(3, 4, 5, 6), (4,), (3, 4, 5), (0, 3)])
def test_sample_bad_image(shape):
    with pytest.raises(ImageError, match="image"):
        sample_bilinear(np.zeros(shape), np.zeros((2, 2)))


def test_sample_integer_image_rejected():
    with pytest.raises(ImageError, match="float"):
        sample_bilinear(np.zeros((3, 3), np.uint8), np.zeros((2, 2)))


def test_sample_bad_points():
    with pytest.raises(ImageError, match="xy"):
        sample_bilinear(np.zeros((3, 3)), np.zeros((2, 3)))


# --- PullWarp ----------------------------------------------------------------------------------


def test_warp_rows(mesh, warp):
    rest, tri = mesh
    loc = locate_pixels((32, 32), rest, tri)
    np.testing.assert_array_equal(warp.mask().ravel(), loc.inside)
    assert warp.n_pixels == int(loc.inside.sum()) > 300
    np.testing.assert_allclose(np.asarray(warp.weights).sum(1), 1.0, atol=1e-12)


def test_warp_identity_and_affine(mesh, warp):
    rest, _ = mesh
    np.testing.assert_allclose(
        np.asarray(warp.positions(jnp.asarray(rest))), np.asarray(warp.rest_positions()), atol=1e-9
    )
    a = np.array([[1.1, -0.3], [0.2, 0.9]])
    b = np.array([2.5, -1.25])
    moved = warp.positions(jnp.asarray(rest @ a.T + b))
    np.testing.assert_allclose(
        np.asarray(moved), np.asarray(warp.rest_positions()) @ a.T + b, atol=1e-9
    )


def test_warp_sample_identity_reproduces_source(mesh, warp):
    rest, _ = mesh
    img = smooth_image(32, 32, 3)
    vals, valid = warp.sample(img, jnp.asarray(rest))
    assert bool(valid.all())
    np.testing.assert_allclose(np.asarray(vals), np.asarray(warp.source(img)), atol=1e-9)
    back = warp.to_image(vals, fill=-1.0)
    m = warp.mask()
    np.testing.assert_allclose(np.asarray(back)[m], img[m], atol=1e-9)
    assert np.all(np.asarray(back)[~m] == -1.0)


def deformed(rest, shift=(0.37, 0.21), amount=0.4, seed=5):
    rng = np.random.default_rng(seed)
    return rest + np.asarray(shift) + rng.uniform(-amount, amount, rest.shape)


def test_pull_warp_loss_gradient(mesh, warp):
    """check_grads of a photometric loss w.r.t. deformed positions, away from sampling kinks."""
    rest, _ = mesh
    target = jnp.asarray(smooth_image(32, 32, 3, seed=7))
    source = warp.source(smooth_image(32, 32, 3, seed=8))
    pos = jnp.asarray(deformed(rest))
    pix = np.asarray(warp.positions(pos))
    assert np.abs(pix - np.round(pix)).min() > 1e-5  # no pixel on a bilinear kink

    def loss(pos):
        vals, valid = warp.sample(target, pos)
        return jnp.sum(jnp.where(valid[:, None], vals - source, 0.0) ** 2)

    check_grads(loss, (pos,), order=1, modes=["rev"], eps=1e-7)
    g = jax.grad(loss)(pos)
    assert float(jnp.abs(g).max()) > 0


def test_pull_warp_gradient_finite_at_border(mesh, warp):
    rest, _ = mesh
    target = jnp.asarray(smooth_image(32, 32))
    # Push the object half off the image and put pixels exactly on the border.
    pos = jnp.asarray(rest * 1.6 - np.array([4.0, 4.0]))

    def loss(pos):
        vals, _ = warp.sample(target, pos, fill=0.0)
        return jnp.sum(vals**2)

    g = jax.grad(loss)(pos)
    assert np.all(np.isfinite(np.asarray(g)))
    # A NaN vertex moves its pixels off the image (fill): still no NaN gradient anywhere.
    g = jax.grad(loss)(pos.at[3].set(jnp.nan))
    assert np.all(np.isfinite(np.asarray(g)))


def test_pull_warp_jit_does_not_retrace(mesh, warp):
    rest, _ = mesh
    traces = []

    @jax.jit
    def f(w, pos):
        traces.append(1)
        return w.positions(pos)

    f(warp, jnp.asarray(rest))
    f(warp, jnp.asarray(rest + 1.0))
    assert len(traces) == 1


def test_pull_warp_from_surface_like(mesh):
    rest, tri = mesh

    class Stub:  # only the documented attributes of diffffd.Surface
        pass

    s = Stub()
    s.rest, s.triangles, s.layers = rest, tri, np.zeros(len(tri), np.int64)
    w = PullWarp.from_surface(s, (32, 32, 3))
    assert w.shape == (32, 32)
    np.testing.assert_array_equal(
        np.asarray(w.pixels), np.asarray(PullWarp.build(rest, tri, (32, 32)).pixels)
    )


def test_pull_warp_bad_input(warp):
    with pytest.raises(ImageError, match="shape"):
        warp.source(np.zeros((31, 32)))
    with pytest.raises(ImageError, match="values"):
        warp.to_image(np.zeros(3))
