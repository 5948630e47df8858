"""Shared helpers of the experiment scripts (not part of the library)."""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import numpy as np
from scipy.spatial import Delaunay

RESULTS = Path(__file__).resolve().parent / "results"


def results_dir(name: str) -> Path:
    out = RESULTS / name
    out.mkdir(parents=True, exist_ok=True)
    return out


def write_json(path: Path, data) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=2, default=float) + "\n")
    os.replace(tmp, path)


def machine() -> dict:
    import jax

    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "jax_backend": jax.default_backend(),
    }


def jittered_grid_mesh(n_points: int, *, size: float = 512.0, seed: int = 0):
    """About ``n_points`` control points on a jittered square grid, Delaunay-triangulated.

    Border points stay on the square's sides so the hull has no slivers.
    """
    side = max(3, int(round(np.sqrt(n_points))))
    h = size / (side - 1)
    xs, ys = np.meshgrid(np.arange(side) * h, np.arange(side) * h)
    pts = np.stack([xs.ravel(), ys.ravel()], 1)
    rng = np.random.default_rng(seed)
    border = (
        (xs.ravel() == 0)
        | (ys.ravel() == 0)
        | np.isclose(xs.ravel(), size)
        | np.isclose(ys.ravel(), size)
    )
    jitter = rng.uniform(-0.3 * h, 0.3 * h, pts.shape)
    jitter[border] = 0.0
    pts = pts + jitter
    return pts, Delaunay(pts).simplices


def timed(fn, *, repeat: int = 7, number: int = 1):
    """``(result, median wall seconds)``: ``fn()`` once untimed (its result is returned), then
    the median over ``repeat`` timings of ``number`` calls (fn must block until its result is
    ready)."""
    out = fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t0) / number)
    return out, float(np.median(times))


def timeit(fn, *, repeat: int = 7, number: int = 1) -> float:
    """Median wall time of ``fn()`` in seconds (:func:`timed` without the result)."""
    return timed(fn, repeat=repeat, number=number)[1]


def itk_bspline_registration(
    source, target, mesh_size, *, iterations: int = 100, gradient_tolerance: float = 1e-5
):
    """SimpleITK B-spline FFD of ``target`` (moving) onto ``source`` (fixed), the peer of the
    image benchmarks: cubic B-spline knots ``mesh_size = [nx, ny]``, mean squares over every
    pixel, linear interpolation, L-BFGS-B, a 3-level pyramid (shrink 4, 2, 1; smoothing 2, 1,
    0 px). Returns ``(transform, registration method)``."""
    import SimpleITK as sitk

    fixed = sitk.GetImageFromArray(np.asarray(source, np.float32))
    moving = sitk.GetImageFromArray(np.asarray(target, np.float32))
    tx = sitk.BSplineTransformInitializer(fixed, list(mesh_size), 3)
    reg = sitk.ImageRegistrationMethod()
    reg.SetMetricAsMeanSquares()
    reg.SetMetricSamplingStrategy(reg.NONE)
    reg.SetInterpolator(sitk.sitkLinear)
    reg.SetOptimizerAsLBFGSB(
        gradientConvergenceTolerance=gradient_tolerance,
        numberOfIterations=iterations,
        maximumNumberOfCorrections=5,
        maximumNumberOfFunctionEvaluations=1000,
        costFunctionConvergenceFactor=1e7,
    )
    reg.SetShrinkFactorsPerLevel([4, 2, 1])
    reg.SetSmoothingSigmasPerLevel([2, 1, 0])
    reg.SmoothingSigmasAreSpecifiedInPhysicalUnitsOff()
    reg.SetInitialTransform(tx, inPlace=True)
    return reg.Execute(fixed, moving), reg
