"""diffffd._track.smooth: the robust temporal smoothing of tracked control point trajectories
(host only, tiny arrays)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from diffffd._track.smooth import difference_bands, smooth_trajectories


def _dense(bands: np.ndarray) -> np.ndarray:
    """The symmetric matrix of SciPy's upper banded layout (main diagonal last)."""
    order, n = bands.shape[0] - 1, bands.shape[1]
    H = np.zeros((n, n))
    for k in range(order + 1):
        H += np.diag(bands[order - k, k:], k) + (np.diag(bands[order - k, k:], -k) if k else 0)
    return H


def test_difference_bands_are_dt_d_of_the_plain_difference_matrix():
    # The oracle: D built by differencing the identity's rows order times (np.diff).
    for order in (1, 2, 3):
        for n in (order + 1, 7, 12):
            D = np.diff(np.eye(n), n=order, axis=0)
            np.testing.assert_allclose(_dense(difference_bands(n, order)), D.T @ D, atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(
    st.lists(st.floats(-3, 3), min_size=6, max_size=6),
    st.integers(8, 30),
    st.integers(0, 7),
    st.floats(0.1, 100.0),
)
def test_a_course_of_constant_acceleration_is_kept_to_the_last_frame(coef, F, ref, strength):
    # The third-difference penalty is zero on any quadratic course, so nothing bends it, at
    # the film's ends included (a second-difference penalty would straighten the ends).
    t = np.arange(F, dtype=np.float64) - min(ref, F - 1)
    a = np.reshape(coef, (3, 2))
    course = (a[0] + a[1] * t[:, None] + 0.05 * a[2] * t[:, None] ** 2)[:, None, :]
    out = smooth_trajectories(
        course, np.ones(F), reference=min(ref, F - 1), strength=strength, outlier=1e9
    )
    np.testing.assert_allclose(out, course, atol=1e-6 * (1 + np.abs(course).max()))


def test_the_ends_of_an_accelerating_course_are_not_bent_where_second_differences_would():
    # A point accelerating until the last frame (0.1 px/frame^2): the second-difference
    # smoother of the same strength pulls the last frame back; the default keeps it.
    F = 40
    t = np.arange(F, dtype=np.float64)
    course = np.stack([0.05 * t**2, 0.0 * t], axis=1)[:, None, :]
    out = smooth_trajectories(course, np.ones(F), reference=0, strength=12.0)
    assert abs(out[-1, 0, 0] - course[-1, 0, 0]) < 1e-6
    # The second-difference smoother, solved densely: the same energy with D2.
    D = np.diff(np.eye(F), n=2, axis=0)
    w = np.ones(F)
    w[0] = 1e8
    q = np.linalg.solve(np.diag(w) + 12.0 * D.T @ D, w * course[:, 0, 0])
    assert course[-1, 0, 0] - q[-1] > 0.2  # what the order-2 penalty did to it: 0.24 px


def test_a_jump_is_replaced_by_the_neighbours_course():
    F = 20
    t = np.arange(F, dtype=np.float64)
    course = np.stack([0.3 * t, 0.01 * t**2], axis=1)[:, None, :]
    noisy = course.copy()
    noisy[9, 0] += 6.0
    out = smooth_trajectories(noisy, np.ones(F), reference=0, strength=12.0)
    assert np.abs(out - course).max() < 0.05
    np.testing.assert_allclose(out[0], course[0], atol=1e-6)  # the reference: the rest pose


def test_no_smoothing_returns_a_copy():
    pts = np.random.default_rng(0).normal(size=(3, 4, 2))
    out = smooth_trajectories(pts, np.ones(3), reference=0, strength=5.0)  # F <= order
    np.testing.assert_array_equal(out, pts)
    assert out is not pts
    np.testing.assert_array_equal(
        smooth_trajectories(pts, np.ones(3), reference=0, strength=0.0), pts
    )
