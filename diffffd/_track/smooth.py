"""Temporal smoothing of a tracked film's control points (docs/method.md §Tracking).

Each frame's registration carries a little noise of its own (image noise, the solver's
tolerance) and, where the picture says nothing (an occluder over the mesh's border), a
control point can jump. After every frame is tracked, each control point's trajectory
``p_t`` is smoothed on its own by robust penalised least squares:

    minimise  sum_t c_t w_t ||q_t - p_t||^2  +  lam * sum_t ||(D3 q)_t||^2

with ``D3`` the third difference ``q_{t+2} - 3 q_{t+1} + 3 q_t - q_{t-1}``, ``c_t`` the
frame's confidence (a failed frame counts ``1e-3``), ``w_t`` Cauchy weights
``1 / (1 + (r_t / s)^2)`` of the distance ``r_t`` to the current solution (``s`` =
``outlier`` px; a few reweighting rounds started from a running median over five frames, so
a jump is replaced by its neighbours' course instead of being spread over them), and the
reference frame held at the rest pose. ``lam`` in frames^6 (the smoothing passes motions slower
than about ``lam^(-1/6)`` radians per frame). The third difference is zero on
any course of constant acceleration, so the smoothing keeps such a course exactly, at the
ends of the film too: a second-difference penalty there is a natural spline's end condition
(no acceleration at the last frame) and bends a motion that still accelerates when the film
ends (on the benchmark's camera film it moved the well-textured pixels of the last frame by
0.29 px on average, against 0.10 px with third differences). Each trajectory is a banded
``F x F`` system (SciPy's ``solveh_banded``): microseconds per control point.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Float

__all__ = ["difference_bands", "smooth_trajectories"]


ORDER = 3  # the order of the differences penalised


def difference_bands(n: int, order: int = ORDER) -> np.ndarray:
    """Upper banded form (``order + 1`` rows, the main diagonal last) of ``D^T D``, ``D`` the
    ``(n - order, n)`` matrix of ``order``-th differences (SciPy's ``solveh_banded`` layout).

    Examples:
        >>> difference_bands(4, 2)  # D2 = [[1, -2, 1, 0], [0, 1, -2, 1]]
        array([[ 0.,  0.,  1.,  1.],
               [ 0., -2., -4., -2.],
               [ 1.,  5.,  5.,  1.]])
    """
    stencil = np.array([1.0])
    for _ in range(order):
        stencil = np.convolve(stencil, [1.0, -1.0])
    D = np.zeros((n - order, n))
    for i in range(n - order):
        D[i, i : i + order + 1] = stencil[::-1]
    H = D.T @ D
    ab = np.zeros((order + 1, n))
    for k in range(order + 1):
        ab[order - k, k:] = np.diagonal(H, k)
    return ab


def smooth_trajectories(
    points: Float[np.ndarray, "F n 2"],
    confidence: Float[np.ndarray, " F"],
    *,
    reference: int,
    strength: float,
    outlier: float = 0.5,
    rounds: int = 4,
) -> Float[np.ndarray, "F n 2"]:
    """Robustly smoothed control point trajectories (see the module docstring).

    Examples:
        >>> import numpy as np
        >>> t = np.arange(12.0)
        >>> line = np.stack([t, 2 * t], axis=1)[:, None, :]  # one point moving straight
        >>> noisy = line.copy(); noisy[6, 0] += 5.0  # one frame jumps
        >>> out = smooth_trajectories(noisy, np.ones(12), reference=0, strength=4.0)
        >>> bool(np.abs(out - line).max() < 0.05)  # a straight course is kept, the jump gone
        True
    """
    from scipy.linalg import solveh_banded

    F = points.shape[0]
    if F <= ORDER or strength <= 0:
        return points.copy()
    bands = strength * difference_bands(F)
    base = np.asarray(confidence, np.float64).clip(1e-3, 1.0)
    pin = np.zeros(F)
    pin[reference] = 1e8  # the reference frame is the rest pose
    flat = points.reshape(F, -1)  # (F, 2n): coordinates side by side
    # Start from a running median over 5 frames: a jump stands out against it from the first
    # round (a plain least-squares start would spread it over its neighbours).
    from scipy.ndimage import median_filter

    out = median_filter(flat, size=(min(5, F), 1), mode="nearest")
    for _ in range(rounds):
        r = np.linalg.norm((out - flat).reshape(F, -1, 2), axis=2)  # (F, n)
        w = base[:, None] / (1.0 + (r / outlier) ** 2) + pin[:, None]
        for j in range(flat.shape[1]):
            wj = w[:, j // 2]
            ab = bands.copy()
            ab[ORDER] += wj
            out[:, j] = solveh_banded(ab, wj * flat[:, j])
    return out.reshape(points.shape)
