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


@pytest.mark.parametrize("penalty", ["charbonnier", "huber"])
def test_robust_residual_is_the_square_root_of_the_penalty(penalty):
    r = jnp.asarray(np.random.default_rng(0).normal(scale=0.2, size=(50, 2)))
    s = 0.1
    t = np.linalg.norm(np.asarray(r), axis=1)
    if penalty == "charbonnier":
        rho = 2 * s**2 * (np.sqrt(1 + t**2 / s**2) - 1)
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
        fit_image(surface, src, tgt, penalty="cauchy", progress=False)
    with pytest.raises(FitError, match="pixel_weights"):
        fit_image(surface, src, tgt, pixel_weights=-np.ones((H, W)), progress=False)
