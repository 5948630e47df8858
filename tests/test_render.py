"""Push render (docs/method.md §Push render): identity, affine, coverage, layers, alpha, antialias.

Invariants (docs/method.md §Invariants): identity-render, affine-render, slit-independence,
crack-free-coverage, gradients, no-retrace.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.ndimage import binary_erosion
from scipy.spatial import Delaunay
from skimage.transform import AffineTransform, warp
from zoo import oriented

import diffffd._render as render_module
from diffffd._errors import DiffffdError, ImageError
from diffffd._render import Renderer, render, render_mesh

jax.config.update("jax_enable_x64", True)

H = W = 48


def smooth_image(h, w, c=3, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    chans = []
    for _ in range(c):
        f = rng.uniform(1, 3, 2)
        ph = rng.uniform(0, 6, 2)
        chans.append(
            0.5 + 0.25 * np.sin(f[0] * 6 * xx + ph[0]) + 0.25 * np.cos(f[1] * 6 * yy + ph[1])
        )
    return np.stack(chans, -1)


def assert_same_render(a, b):
    """Two renders of one z-buffer by two compiled programs: equal up to their rounding (the
    tests compile XLA's CPU code unoptimized and with the elemental emitter, tests/conftest.py,
    where the last bit of a bilinear sample can differ between programs that fuse it
    differently; 1e-14 is far below any change of the covering triangle or of its sample)."""
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-14)


def psnr(a, b):
    mse = np.mean((np.asarray(a) - np.asarray(b)) ** 2)
    return np.inf if mse == 0 else 10 * np.log10(1.0 / mse)


@pytest.fixture(scope="module")
def mesh():
    """Delaunay mesh of a jittered grid covering [4, 44]^2 inside a 48 x 48 image."""
    rng = np.random.default_rng(0)
    g = np.linspace(4.0, 44.0, 9)
    x, y = np.meshgrid(g, g)
    pts = np.stack([x.ravel(), y.ravel()], 1)
    inner = (pts > 4.0).all(1) & (pts < 44.0).all(1)
    pts[inner] += rng.uniform(-1.5, 1.5, (inner.sum(), 2))
    return pts, oriented(pts, Delaunay(pts).simplices)


@pytest.fixture(scope="module")
def renderer(mesh):
    return Renderer.build(*mesh, shape=(H, W))


@pytest.fixture(scope="module")
def image():
    return jnp.asarray(smooth_image(H, W))


def object_mask(mesh, positions, shape=(H, W)):
    from diffffd._locate import locate_pixels

    return locate_pixels(shape, np.asarray(positions), mesh[1]).inside.reshape(shape)


# --- invariants identity-render, affine-render (docs/method.md) ---------------------------------


def test_identity_reproduces_image(mesh, renderer, image):
    rest, _ = mesh
    out = renderer(jnp.asarray(rest), image)
    inside = object_mask(mesh, rest)
    assert inside.sum() > 1500
    assert psnr(np.asarray(out)[inside], np.asarray(image)[inside]) > 40
    np.testing.assert_allclose(np.asarray(out)[inside], np.asarray(image)[inside], atol=1e-9)
    np.testing.assert_array_equal(np.asarray(out)[~inside], 0.0)  # black background


def test_affine_matches_skimage_warp(mesh, renderer, image):
    rest, _ = mesh
    a = np.array([[0.9, -0.25], [0.3, 1.05]])
    b = np.array([3.3, -4.1])
    moved = rest @ a.T + b
    out = np.asarray(renderer(jnp.asarray(moved), image))
    m = np.eye(3)
    m[:2, :2], m[:2, 2] = a, b
    ref = warp(np.array(image), AffineTransform(matrix=m).inverse, order=1, mode="edge")
    inside = binary_erosion(object_mask(mesh, moved), iterations=2)
    assert inside.sum() > 1000
    np.testing.assert_allclose(out[inside], ref[inside], atol=1e-9)


def test_slit_sides_are_independent():
    """Two parts touching along a slit: moving one leaves the other's pixels unchanged."""
    x, y = np.meshgrid(np.linspace(2.0, 30.0, 8), np.linspace(2.0, 16.0, 5))
    top = np.stack([x.ravel(), y.ravel()], 1)
    bottom = top + np.array([0.0, 14.0])  # shares the line y = 16 with the top part
    rest = np.concatenate([top, bottom])
    t = oriented(top, Delaunay(top).simplices)
    tri = np.concatenate([t, t + len(top)])
    img = jnp.asarray(smooth_image(32, 32, seed=3))
    r = Renderer.build(rest, tri, shape=(32, 32))
    base = np.asarray(r(jnp.asarray(rest), img))
    moved = rest.copy()
    moved[len(top) :] += np.array([1.7, 3.2]) + 0.1 * np.sin(moved[len(top) :])
    out = np.asarray(r(jnp.asarray(moved), img))
    top_pixels = object_mask((rest, t), top, (32, 32))
    top_pixels[16] = False  # the slit row itself is shared (drawn by the higher triangle)
    np.testing.assert_array_equal(out[top_pixels], base[top_pixels])
    assert np.abs(out - base).max() > 0.05


# --- coverage ----------------------------------------------------------------------------------


def grid_mesh(n, lo, hi):
    x, y = np.meshgrid(np.linspace(lo, hi, n + 1), np.linspace(lo, hi, n + 1))
    pts = np.stack([x.ravel(), y.ravel()], 1)
    tri = []
    for j in range(n):
        for i in range(n):
            a = j * (n + 1) + i
            b, c, d = a + 1, a + n + 1, a + n + 2
            tri += [[a, b, d], [a, d, c]] if (i + j) % 2 else [[a, b, c], [b, d, c]]
    return pts, oriented(pts, np.array(tri))


def test_every_pixel_covered_exactly_once():
    # Border on half-integer lines (no pixel centre on it); interior vertices on integers and,
    # after the deformation, on quarter pixels: many centres lie exactly on edges and vertices.
    rest, tri = grid_mesh(12, -0.5, 35.5)
    border = (np.abs(rest - 17.5) == 18.0).any(1)
    rest[~border] = np.round(rest[~border])
    r = Renderer.build(rest, tri, shape=(36, 36))
    count = np.asarray(r.coverage_count(jnp.asarray(rest)))
    np.testing.assert_array_equal(count, 1)

    moved = rest.copy()
    wob = 1.2 * np.sin(rest[:, ::-1] / 5.0)
    moved[~border] = np.round((rest[~border] + wob[~border]) * 4) / 4
    count = np.asarray(r.coverage_count(jnp.asarray(moved)))
    np.testing.assert_array_equal(count, 1)
    # And in float64 as well as float32.
    count32 = np.asarray(r.coverage_count(jnp.asarray(moved, jnp.float32)))
    np.testing.assert_array_equal(count32, 1)


def test_coverage_of_random_deformation_matches_locate(monkeypatch, mesh, renderer):

    rest, tri = mesh
    rng = np.random.default_rng(9)
    moved = rest + rng.uniform(-0.4, 0.4, rest.shape)
    count = np.asarray(renderer.coverage_count(jnp.asarray(moved)))
    inside = object_mask(mesh, moved)
    assert count.max() == 1
    np.testing.assert_array_equal(count == 1, inside)
    # The first pass in several pieces (a loop) gives the same coverage.
    monkeypatch.setattr(render_module, "_FIRST_PASS_PIXELS", 10 * 3 * 3)
    pieces = Renderer.build(rest, tri, shape=(H, W), tile=3)  # new static config: retraced
    np.testing.assert_array_equal(np.asarray(pieces.coverage_count(jnp.asarray(moved))), count)


@pytest.mark.parametrize("capacity", [1, 40, 100_000])
def test_rasterizer_capacity_changes_nothing(mesh, renderer, capacity):
    """Blocks past the planned dense pass (a pose stretched beyond the rest: the extra dense
    passes, then the loop), or a pass far larger than needed, give the same z-buffer."""
    rest, tri = mesh
    moved = jnp.asarray(rest + np.random.default_rng(4).uniform(-0.4, 0.4, rest.shape))
    img = jnp.asarray(smooth_image(H, W))
    planned = dataclasses.replace(renderer, tiles=(3,) * 4)
    other = dataclasses.replace(planned, capacities=(capacity,) * 4)
    np.testing.assert_array_equal(
        np.asarray(other.coverage_count(moved)), np.asarray(planned.coverage_count(moved))
    )
    for k in (1, 2):
        assert_same_render(other(moved, img, antialias=k), planned(moved, img, antialias=k))


def test_large_triangles_use_extra_blocks():
    rest = np.array([[-5.0, -3.0], [70.0, 2.0], [10.0, 60.0], [66.0, 62.0]])
    tri = np.array([[0, 1, 2], [1, 3, 2]])
    img = jnp.asarray(smooth_image(64, 64))
    expected = object_mask((rest, tri), rest, (64, 64))
    for tile in (2, 16):  # 1000 and 16 blocks per triangle
        r = Renderer.build(rest, tri, shape=(64, 64), tile=tile)
        count = np.asarray(r.coverage_count(jnp.asarray(rest)))
        np.testing.assert_array_equal(count, expected)
    out = np.asarray(r(jnp.asarray(rest), img))
    np.testing.assert_allclose(out[expected], np.asarray(img)[expected], atol=1e-9)


def test_a_diverged_pose_renders_nan_and_is_refused_as_a_frame(monkeypatch):
    """Past the block budget (lowered here; int32 block numbers in use) the render is NaN
    and the coverage -1 everywhere, a film refuses the frame; a pose within it is drawn."""
    from diffffd._io.film import _to_uint8

    monkeypatch.setattr(render_module, "_MAX_BLOCKS", 200.0)
    rest = np.array([[-5.0, -3.0], [70.0, 2.0], [10.0, 60.0], [66.0, 62.0]])
    tri = np.array([[0, 1, 2], [1, 3, 2]])
    img = jnp.asarray(smooth_image(64, 64))
    r = Renderer.build(rest, tri, shape=(61, 67), tile=2)  # a new shape: compiled afresh
    out = np.asarray(r(jnp.asarray(rest), img))  # ~1000 blocks per triangle
    assert np.isnan(out).all()
    assert (np.asarray(r.coverage_count(jnp.asarray(rest))) == -1).all()
    with pytest.raises(ImageError, match="NaN"):
        _to_uint8(out)
    small = np.asarray(r(jnp.asarray(0.2 * rest + 20.0), img))  # ~60 blocks
    assert np.isfinite(small).all() and (small > 0).any()


# --- layers, folds -----------------------------------------------------------------------------


def two_squares(offset=8.0):
    sq = np.array([[4.0, 4.0], [20.0, 4.0], [20.0, 20.0], [4.0, 20.0]])
    rest = np.concatenate([sq, sq + np.array([offset, 0.0])])
    tri = np.array([[0, 2, 1], [0, 3, 2], [4, 6, 5], [4, 7, 6]])
    return rest, oriented(rest, tri)


def test_layer_order_and_ties():
    rest, tri = two_squares()
    img = np.zeros((32, 32, 3))
    img[:, :16, 0] = 1.0  # red where the first square's texture is, green for the second
    img[:, 16:, 1] = 1.0
    # Render both squares at the same place: the overlap shows the top one.
    pos = rest.copy()
    pos[4:] -= np.array([8.0, 0.0])
    pix = (12, 10)  # inside both; texture x = 10 (red) for square 0, 18 (green) for square 1
    for layers, top in (([0, 0, 1, 1], "green"), ([1, 1, 0, 0], "red"), ([0, 0, 0, 0], "green")):
        out = np.asarray(render_mesh(pos, img, rest, tri, np.array(layers)))
        colour = out[pix]
        expected = [0.0, 1.0, 0.0] if top == "green" else [1.0, 0.0, 0.0]
        np.testing.assert_allclose(colour, expected, err_msg=f"layers={layers}")
    # Equal layers: the higher triangle index is on top, whatever the geometry.
    swapped = tri[[2, 3, 0, 1]]
    out = np.asarray(render_mesh(pos, img, rest, swapped))
    np.testing.assert_allclose(out[pix], [1.0, 0.0, 0.0])


def test_folded_triangles_are_drawn():
    rest = np.array([[2.0, 2.0], [14.0, 2.0], [2.0, 14.0]])
    tri = np.array([[0, 1, 2]])
    img = np.ones((16, 16))
    flipped = rest[:, ::-1].copy()  # mirror: negative signed area
    r = Renderer.build(rest, tri, shape=(16, 16))
    a = np.asarray(r(jnp.asarray(rest), img))
    b = np.asarray(r(jnp.asarray(flipped), img))
    np.testing.assert_array_equal(a.T, b)
    assert a.sum() > 50


def test_degenerate_positions_draw_nothing_and_nonfinite_are_refused(mesh, renderer, image):
    rest, _ = mesh
    flat = np.zeros_like(rest)
    flat[:, 0] = rest[:, 0]  # everything on the line y = 0
    assert np.asarray(renderer.coverage_count(jnp.asarray(flat))).sum() <= W
    bad = rest.copy()
    bad[:, :] = np.nan
    # NaN positions are refused (issue 13: no silent blank picture).
    with pytest.raises(ValueError, match="`positions` has NaN or infinite values"):
        renderer(jnp.asarray(bad), image)


# --- channels, alpha, background ---------------------------------------------------------------


@pytest.mark.parametrize("channels", [None, 4])  # (H, W, 3) is the identity test above
def test_channel_layouts(mesh, renderer, channels):
    rest, _ = mesh
    img = smooth_image(H, W, 1 if channels is None else channels)
    img = img[..., 0] if channels is None else img
    out = np.asarray(renderer(jnp.asarray(rest), img))
    assert out.shape == img.shape
    inside = object_mask(mesh, rest)
    np.testing.assert_allclose(out[inside], img[inside], atol=1e-9)
    if channels == 4:
        np.testing.assert_array_equal(out[~inside], 0.0)  # transparent outside


def test_background_colour(mesh, renderer, image):
    rest, _ = mesh
    out = np.asarray(renderer(jnp.asarray(rest), image, background=[0.1, 0.2, 0.3]))
    inside = object_mask(mesh, rest)
    np.testing.assert_allclose(out[~inside], np.tile([0.1, 0.2, 0.3], ((~inside).sum(), 1)))
    out = np.asarray(renderer(jnp.asarray(rest), image, background=1.0))
    np.testing.assert_array_equal(out[~inside], 1.0)


@pytest.mark.parametrize("antialias", [False, 2])
def test_background_image_is_a_backdrop(mesh, renderer, image, antialias):
    rest, _ = mesh
    pos = jnp.asarray(rest) * 0.8 + 3.0  # shrink the object: more backdrop shows
    backdrop = jnp.asarray(smooth_image(H, W, seed=9))
    plain = np.asarray(renderer(pos, image, background=0.0, antialias=antialias))
    over = np.asarray(renderer(pos, image, background=backdrop, antialias=antialias))
    alpha = np.asarray(renderer(pos, jnp.ones((H, W)), background=0.0, antialias=antialias))
    expected = plain + (1 - alpha[..., None]) * np.asarray(backdrop)
    np.testing.assert_allclose(over, expected, atol=1e-6)
    with pytest.raises(ValueError, match=r"background image must have the output's shape"):
        renderer(pos, image, background=jnp.zeros((H + 1, W, 3)))


@pytest.mark.parametrize("channels", [1, 4])
def test_background_image_banded_and_with_alpha(monkeypatch, small, channels):
    module = render_module
    rest, tri, pos = small
    r = Renderer.build(rest, tri, shape=(15, 16))
    img = jnp.asarray(smooth_image(16, 16, channels, seed=6))
    bg = jnp.asarray(smooth_image(15, 16, channels, seed=2)).reshape(15, 16, channels)
    whole = jax.jit(lambda p: module._render(r, p, img, bg, 2))(jnp.asarray(pos))
    monkeypatch.setattr(module, "_SHADE_SAMPLES", 4 * 16 * 4)  # bands of 4 rows
    banded = jax.jit(lambda p: module._render(r, p, img, bg, 2))(jnp.asarray(pos))
    np.testing.assert_allclose(np.asarray(banded), np.asarray(whole), atol=1e-12)


def test_rgba_no_dark_halo():
    """Bilinear sampling across an alpha edge keeps the colour (premultiplied alpha)."""
    img = np.zeros((16, 16, 4))
    img[:, :8] = [1.0, 0.5, 0.0, 1.0]  # opaque orange; transparent black on the right
    rest = np.array([[-0.5, -0.5], [15.5, -0.5], [15.5, 15.5], [-0.5, 15.5]])
    tri = oriented(rest, np.array([[0, 1, 2], [0, 2, 3]]))
    pos = rest + np.array([0.5, 0.0])  # samples half-way between pixels
    out = np.asarray(render_mesh(pos, img, rest, tri))
    edge = out[:, 8]  # texture x = 7.5: half opaque
    np.testing.assert_allclose(edge[:, 3], 0.5)
    np.testing.assert_allclose(edge[:, :3], np.tile([1.0, 0.5, 0.0], (16, 1)), atol=1e-12)
    over = np.asarray(render_mesh(pos, img, rest, tri, background=[1.0, 1.0, 1.0, 1.0]))
    np.testing.assert_allclose(over[:, 8], np.tile([1.0, 0.75, 0.5, 1.0], (16, 1)), atol=1e-12)


def test_texture_outside_source_is_transparent():
    img = np.ones((8, 8, 3))
    rest = np.array([[-4.0, -4.0], [12.0, -4.0], [12.0, 12.0], [-4.0, 12.0]])
    tri = oriented(rest, np.array([[0, 1, 2], [0, 2, 3]]))
    out = np.asarray(render_mesh(rest, img, rest, tri, shape=(16, 16), background=0.25))
    np.testing.assert_array_equal(out[:8, :8], 1.0)
    np.testing.assert_array_equal(out[9:, :], 0.25)


# --- antialiasing ------------------------------------------------------------------------------


def test_antialias_coverage_on_silhouette():
    img = np.ones((16, 16, 4))
    rest = np.array([[2.0, 2.0], [10.0, 2.0], [10.0, 12.0], [2.0, 12.0]])  # edges on centres
    tri = oriented(rest, np.array([[0, 1, 2], [0, 2, 3]]))
    r = Renderer.build(rest, tri, shape=(16, 16))
    hard = np.asarray(r(jnp.asarray(rest), img))
    soft = np.asarray(r(jnp.asarray(rest), img, antialias=4))
    assert set(np.unique(hard[..., 3])) == {0.0, 1.0}
    np.testing.assert_allclose(soft[5, 10, 3], 0.5)  # right edge through the pixel centre
    np.testing.assert_allclose(soft[2, 2, 3], 0.25)  # corner
    np.testing.assert_allclose(soft[5:9, 3:9, 3], 1.0)
    np.testing.assert_allclose(soft[..., :3][soft[..., 3] > 0], 1.0)  # colour unchanged


@pytest.mark.parametrize("channels, k", [(4, 2)])
def test_banded_shading_equals_one_band(monkeypatch, small, channels, k):
    module = render_module
    rest, tri, pos = small
    r = Renderer.build(rest, tri, shape=(15, 16))
    img = jnp.asarray(smooth_image(16, 16, channels, seed=6))
    bg = jnp.full((channels,), 0.5)
    whole = jax.jit(lambda p: module._render(r, p, img, bg, k))(jnp.asarray(pos))
    monkeypatch.setattr(module, "_SHADE_SAMPLES", 4 * 16 * k * k)  # bands of 4 rows
    banded = jax.jit(lambda p: module._render(r, p, img, bg, k))(jnp.asarray(pos))
    np.testing.assert_allclose(np.asarray(banded), np.asarray(whole), atol=1e-12)


def test_antialias_argument():
    from diffffd._render import _samples

    assert (_samples(False), _samples(True), _samples(5)) == (1, 3, 5)


def test_antialias_interior_unchanged_for_linear_texture(mesh, renderer):
    rest, _ = mesh
    yy, xx = np.mgrid[0:H, 0:W]
    img = np.stack([xx / W, yy / H, 0.5 + 0 * xx], -1)
    soft = np.asarray(renderer(jnp.asarray(rest), img, antialias=3))
    inside = binary_erosion(object_mask(mesh, rest), iterations=2)
    np.testing.assert_allclose(soft[inside], img[inside], atol=1e-9)


# --- gradients, batching, jit ------------------------------------------------------------------


@pytest.fixture(scope="module")
def small():
    rng = np.random.default_rng(11)
    g = np.linspace(1.3, 14.2, 4)
    x, y = np.meshgrid(g, g)
    rest = np.stack([x.ravel(), y.ravel()], 1) + rng.uniform(-0.5, 0.5, (16, 2))
    tri = oriented(rest, Delaunay(rest).simplices)
    pos = rest + np.array([0.31, -0.17]) + rng.uniform(-0.3, 0.3, rest.shape)
    return rest, tri, pos


def min_edge_distance(pos, tri, shape):
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]]
    p = np.stack([xx.ravel(), yy.ravel()], 1).astype(float)
    d = np.inf
    for k in range(3):
        a, b = pos[tri[:, k]], pos[tri[:, (k + 1) % 3]]
        ab = b - a
        t = np.clip(np.einsum("pmd,md->pm", p[:, None] - a[None], ab) / (ab**2).sum(1), 0, 1)
        q = a[None] + t[..., None] * ab[None]
        d = min(d, np.sqrt(((p[:, None] - q) ** 2).sum(-1)).min())
    return d


def test_render_gradient_matches_finite_differences(small):
    rest, tri, pos = small
    assert min_edge_distance(pos, tri, (16, 16)) > 1e-4  # no centre near an edge
    img = jnp.asarray(smooth_image(16, 16, seed=4))
    r = Renderer.build(rest, tri, shape=(16, 16))
    weights = jnp.asarray(np.random.default_rng(5).random((16, 16, 3)))

    def loss(p, im):
        return jnp.sum(weights * r(p, im, background=0.5))

    # (check_grads compares reverse mode with finite differences along random directions, so
    # a zero gradient would fail it: the loss depends on both arguments.)
    check_grads(loss, (jnp.asarray(pos), img), order=1, modes=["rev"], eps=1e-7)


def test_render_gradient_finite_with_bad_triangles(small):
    rest, tri, pos = small
    rgba = np.concatenate([smooth_image(16, 16, seed=4), np.zeros((16, 16, 1))], -1)
    rgba[:8, :, 3] = 1.0  # half opaque, half fully transparent (un-premultiply of 0 / 0)
    r = Renderer.build(rest, tri, shape=(16, 16))
    p = jnp.asarray(pos)
    p = p.at[0].set(p[1])  # degenerate triangles around vertex 0
    g = jax.grad(lambda p: jnp.sum(r(p, jnp.asarray(rgba), antialias=2)))(p)
    assert np.all(np.isfinite(np.asarray(g)))
    assert float(jnp.abs(g).max()) > 0


def test_vmap_over_poses(mesh, renderer, image):
    rest, _ = mesh
    poses = jnp.stack([jnp.asarray(rest), jnp.asarray(rest * 0.9 + 2.0)])
    batch = jax.vmap(lambda p: renderer(p, image))(poses)
    for i in range(2):
        assert_same_render(batch[i], renderer(poses[i], image))


def test_new_positions_do_not_recompile(mesh, renderer, image):
    from diffffd._render import _render_jit

    rest, _ = mesh
    renderer(jnp.asarray(rest), image)
    before = _render_jit._cache_size()
    renderer(jnp.asarray(rest + 0.5), image)
    renderer(jnp.asarray(rest - 0.25), image * 0.5, background=0.3)
    assert _render_jit._cache_size() == before


def test_render_surface_wrapper(mesh, image):
    rest, tri = mesh

    class Stub:  # the documented attributes of diffffd.Surface only
        pass

    s = Stub()
    s.rest, s.triangles, s.layers = rest, tri, np.zeros(len(tri), np.int64)
    out = render(s, jnp.asarray(rest), image, shape=(40, 50))
    assert out.shape == (40, 50, 3)
    r = Renderer.from_surface(s, shape=(40, 50))
    assert_same_render(r(jnp.asarray(rest), image), out)


def test_bad_input(mesh, renderer, image):
    rest, tri = mesh
    with pytest.raises(ImageError, match="image"):
        renderer(jnp.asarray(rest), np.zeros((3, 4, 5, 6)))
    with pytest.raises(DiffffdError, match="positions"):
        renderer(jnp.asarray(rest[:-1]), image)
    with pytest.raises(DiffffdError, match="background"):
        renderer(jnp.asarray(rest), image, background=[0.0, 1.0])
    with pytest.raises(DiffffdError, match="antialias"):
        renderer(jnp.asarray(rest), image, antialias=0)
    with pytest.raises(DiffffdError, match="layers"):
        Renderer.build(rest, tri, np.zeros(3, int), shape=(8, 8))
    with pytest.raises(DiffffdError, match="outside"):
        Renderer.build(rest, tri + 1000, shape=(8, 8))
    with pytest.raises(ImageError, match="shape"):
        Renderer.build(rest, tri, shape=(0, 8))
    with pytest.raises(DiffffdError, match="not finite"):
        Renderer.build(np.where(rest > 40, np.nan, rest), tri, shape=(8, 8))
