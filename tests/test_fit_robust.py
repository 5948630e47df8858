"""Robust photometric penalties against occlusions (docs/method.md §Fitting energies)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import zoo
from jax.test_util import check_grads
from scipy.ndimage import gaussian_filter, map_coordinates

from diffffd import ControlMesh, FitError, Surface, fit_image
from diffffd._fit.residuals import robust_residual
from diffffd._warp import PullWarp

H = W = 40


@pytest.mark.parametrize("penalty", ["charbonnier", "huber", "cauchy"])
def test_robust_residual_is_the_square_root_of_the_penalty(penalty):
    r = jnp.asarray(np.random.default_rng(0).normal(scale=0.2, size=(50, 2)))
    s = 0.1
    t = np.linalg.norm(np.asarray(r), axis=1)
    if penalty == "charbonnier":
        rho = 2 * s**2 * (np.sqrt(1 + t**2 / s**2) - 1)
    elif penalty == "cauchy":
        rho = s**2 * np.log1p(t**2 / s**2)
    else:
        rho = np.where(t <= s, t**2, 2 * s * t - s**2)
    got = np.sum(np.asarray(robust_residual(r, penalty, s)) ** 2, axis=1)
    np.testing.assert_allclose(got, rho, rtol=1e-12)
    assert np.array_equal(np.asarray(robust_residual(r, "l2", s)), np.asarray(r))
    # Smooth enough for Gauss-Newton, finite gradients at 0 (huber: away from its kink).
    f = jax.jit(lambda x: robust_residual(x, penalty, s))
    check_grads(f, (r,), order=1, modes=["fwd", "rev"], eps=1e-7)
    g = jax.jacfwd(f)(jnp.zeros((1, 2)))
    assert np.all(np.isfinite(np.asarray(g)))


def _shift(p):
    return np.stack([1.5 + 0.0 * p[..., 0], -1.0 + 0.0 * p[..., 1]], -1)


def test_a_robust_penalty_sees_through_an_occluding_patch():
    rng = np.random.default_rng(5)
    src = gaussian_filter(rng.random((H, W)), 2.0)
    src = (src - src.min()) / (src.max() - src.min())
    yy, xx = np.mgrid[0:H, 0:W].astype(float)
    p = np.stack([xx, yy], -1)
    q = p - _shift(p)  # target(p + d) = source(p)
    tgt = map_coordinates(src, [q[..., 1], q[..., 0]], order=3, mode="nearest")
    tgt[8:20, 22:34] = 1.0  # an occluder that is not in the source
    pts, tri = zoo.grid(5, 5, h=11.0)
    surface = Surface(ControlMesh(pts - 4.0, tri), levels=1)
    errors = {}
    for penalty in ("l2", "charbonnier"):
        r = fit_image(
            surface,
            src,
            tgt,
            levels=1,
            penalty=penalty,
            penalty_scale=0.05,
            smoothness=1e-3,
            max_steps=60,
            pad=True,
            progress=False,
        )
        pw = PullWarp.from_surface(surface, (H, W))
        pos = np.asarray(pw.positions(surface.evaluate(r.points)))
        rest = np.asarray(pw.rest_positions())
        err = np.linalg.norm(pos - rest - _shift(rest), axis=1)
        inner = (rest > 4).all(1) & (rest < H - 5).all(1)
        errors[penalty] = float(err[inner].mean())
    assert errors["charbonnier"] < 0.5 * errors["l2"], errors
    assert errors["charbonnier"] < 0.5, errors
    with pytest.raises(FitError, match="penalty"):
        fit_image(surface, src, tgt, penalty="tukey", progress=False)
    with pytest.raises(FitError, match="penalty_scale"):
        fit_image(surface, src, tgt, penalty_scale="mad", progress=False)
    with pytest.raises(FitError, match="host solver"):
        fit_image(surface, src, tgt, penalty_scale="auto", linear_solver="cg", progress=False)
    with pytest.raises(FitError, match="pixel_weights"):
        fit_image(surface, src, tgt, pixel_weights=-np.ones((H, W)), progress=False)


def test_a_redescending_penalty_with_an_estimated_scale_ignores_a_textured_occluder():
    # A textured occluder (a piece of another image) pulls a convex penalty with a bounded but
    # consistent force; the redescending Cauchy penalty, its scale estimated from the residuals
    # (penalty_scale="auto", from the median residual), lets such pixels stop pulling.
    n = 64
    rng = np.random.default_rng(7)
    src = gaussian_filter(rng.random((n, n)), 1.5)
    src = (src - src.min()) / (src.max() - src.min())
    other = gaussian_filter(rng.random((n, n)), 1.5)
    other = (other - other.min()) / (other.max() - other.min())
    yy, xx = np.mgrid[0:n, 0:n].astype(float)
    p = np.stack([xx, yy], -1)
    q = p - _shift(p)
    tgt = map_coordinates(src, [q[..., 1], q[..., 0]], order=3, mode="nearest")
    tgt[20:36, 30:46] = other[20:36, 30:46]
    pts, tri = zoo.grid(6, 6, h=14.0)
    surface = Surface(ControlMesh(pts - 3.0, tri), levels=1)
    pw = PullWarp.from_surface(surface, (n, n))
    rest = np.asarray(pw.rest_positions())
    inner = (rest > 4).all(1) & (rest < n - 5).all(1)
    errors = {}
    for penalty, scale in (("charbonnier", 0.05), ("cauchy", "auto")):
        r = fit_image(
            surface, src, tgt, levels=2, penalty=penalty, penalty_scale=scale,
            smoothness=1e-4, max_steps=60, progress=False,
        )  # fmt: skip
        pos = np.asarray(pw.positions(surface.evaluate(r.points)))
        err = np.linalg.norm(pos - rest - _shift(rest), axis=1)
        errors[penalty] = float(err[inner].mean())
    assert errors["cauchy"] < 0.6 * errors["charbonnier"], errors  # 0.038 against 0.076 px


def test_a_slit_lets_the_fit_follow_discontinuous_motion():
    """Two halves that move apart (left down, right up): a mesh cut between them fits both."""
    from diffffd import cut

    rng = np.random.default_rng(6)
    src = gaussian_filter(rng.random((H, W)), 2.0)
    src = (src - src.min()) / (src.max() - src.min())
    yy, xx = np.mgrid[0:H, 0:W].astype(float)
    left = xx < 20.5
    dy = np.where(left, 1.5, -1.5)
    # target(x, y + dy) = source(x, y), halves apart; sampled with cubic splines.
    tgt = map_coordinates(src, [yy - dy, xx], order=3, mode="nearest")
    pts, tri = zoo.grid(5, 5, h=11.0)
    whole = ControlMesh(pts - 4.0, tri)
    slit = cut(whole, [[20.5, -10.0], [20.5, 50.0]])
    errors = {}
    for name, mesh in (("whole", whole), ("slit", slit)):
        s = Surface(mesh, levels=2)
        r = fit_image(s, src, tgt, levels=1, smoothness=1e-4, max_steps=60, progress=False)
        pw = PullWarp.from_surface(s, (H, W))
        pos = np.asarray(pw.positions(s.evaluate(r.points)))
        rest = np.asarray(pw.rest_positions())
        want = np.where(rest[:, 0] < 20.5, 1.5, -1.5)
        err = np.hypot(pos[:, 0] - rest[:, 0], pos[:, 1] - rest[:, 1] - want)
        keep = (np.abs(rest[:, 0] - 20.5) > 3) & (rest > 4).all(1) & (rest < H - 5).all(1)
        errors[name] = float(err[keep].mean())
    assert errors["slit"] < 0.5 * errors["whole"], errors
    assert errors["slit"] < 0.3, errors
