"""Benchmark: image registration with ``diffffd.fit_image`` versus SimpleITK B-spline FFD.

    python experiments/bench_fit_image.py [--size 256] [--image camera] [--max-disp 8]
    /usr/bin/time -v python experiments/bench_fit_image.py --size 1024 --no-itk --repeats 0 \
        --name bench_fit_image_1024          # peak memory (max RSS) of one 1024^2 fit

The source is a scikit-image test picture (gray, resized to ``size``^2). The target is the
source warped by a smooth displacement that diffffd did not produce: a sum of Gaussian bumps,
scaled to ``--max-disp`` pixels at most, applied with ``skimage.transform.warp`` (cubic). The
true map ``phi`` (source pixel -> target position, ``target(phi(p)) = source(p)``) is the
inverse of ``y -> y + d(y)``, computed by fixed-point iteration.

Both tools estimate ``phi`` on the source pixel grid:

- diffffd: a regular control grid of ``--spacing`` px reaching one spacing past the image,
  Loop surface at ``--subdiv`` levels, ``fit_image`` with a ``--levels`` Gaussian pyramid.
- SimpleITK: ``BSplineTransformInitializer`` with the same knot spacing (mesh size
  ``size / spacing``), mean squares, L-BFGS-B, 3-level pyramid (shrink 4/2/1, smoothing 2/1/0
  px), linear interpolation, every pixel sampled; fixed = source, moving = target, so the
  ITK transform is ``phi``.

Metrics over the source pixels at least ``--margin`` px from the image border: mean and max
displacement error (px), PSNR (dB) of the target resampled at the estimated ``phi`` against the
source, wall time. diffffd's time is given cold (first fit in the process: first imports and
per-surface host caches; the default host solver compiles nothing, ``--linear-solver cg``
compiles the matrix-free solve) and warm (median of ``--repeats`` further fits
with the same shapes, what a second frame or a batch of images costs). Writes ``config.json``
and ``metrics.json`` under ``experiments/results/<name>/``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import itk_bspline_registration, machine, results_dir, write_json  # noqa: E402


def test_image(name: str, size: int) -> np.ndarray:
    from skimage import color, data, transform

    if name == "camera":
        img = data.camera() / 255.0
    elif name == "astronaut":
        img = color.rgb2gray(data.astronaut())
    else:
        raise SystemExit(f"unknown --image {name!r} (camera, astronaut)")
    return transform.resize(img, (size, size), anti_aliasing=True)


def gaussian_displacement(size: int, max_disp: float, *, bumps: int = 5, seed: int = 0):
    """``d(xy) -> (P, 2)``: a sum of Gaussian bumps with max |d| = ``max_disp`` on the grid."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(0.25 * size, 0.75 * size, (bumps, 2))
    sigma = rng.uniform(size / 8, size / 5, bumps)
    amp = rng.normal(size=(bumps, 2))

    def d(xy):
        g = np.exp(-((xy[:, None, :] - centres[None]) ** 2).sum(-1) / (2 * sigma**2))
        return g @ amp

    yy, xx = np.mgrid[0:size, 0:size].astype(float)
    grid = np.stack([xx.ravel(), yy.ravel()], 1)
    amp *= max_disp / np.linalg.norm(d(grid), axis=1).max()
    return d, grid


def make_pair(args):
    from skimage import transform

    src = test_image(args.image, args.size)
    d, grid = gaussian_displacement(args.size, args.max_disp, seed=args.seed)
    tgt = transform.warp(src, lambda xy: xy + d(xy), order=3, mode="edge")
    phi = grid.copy()
    for _ in range(200):  # phi = p - d(phi): a contraction for |grad d| < 1
        phi = grid - d(phi)
    return src, tgt, grid, phi


def control_grid(size: int, spacing: float):
    n = int(np.ceil((size - 1 + 2 * spacing) / spacing)) + 1
    xs = -spacing + np.arange(n) * spacing
    gx, gy = np.meshgrid(xs, xs)
    pts = np.stack([gx.ravel(), gy.ravel()], 1)
    tri = []
    for j in range(n - 1):
        for i in range(n - 1):
            a = j * n + i
            b, c, e = a + 1, a + n, a + n + 1
            tri += [[a, b, e], [a, e, c]] if (i + j) % 2 == 0 else [[a, b, c], [b, e, c]]
    return pts, np.asarray(tri)


def score(src, tgt, grid, phi, estimate, mask):
    from diffffd._warp import sample_bilinear

    err = np.linalg.norm(estimate - phi, axis=1)[mask]
    vals, _ = sample_bilinear(tgt, estimate)
    res = np.asarray(vals, dtype=np.float64) - src.ravel()
    mse = float(np.mean(res[mask] ** 2))
    return {
        "mean_error_px": float(err.mean()),
        "max_error_px": float(err.max()),
        "psnr_db": float(10 * np.log10(1.0 / mse)),
    }


def run_diffffd(args, src, tgt, grid, phi, mask):
    import jax

    from diffffd import ControlMesh, Surface, fit_image
    from diffffd._warp import PullWarp

    pts, tri = control_grid(args.size, args.spacing)
    surface = Surface(ControlMesh(pts, tri), levels=args.subdiv)
    kw = dict(levels=args.levels, solver=args.solver, max_steps=args.max_steps, progress=False)
    kw["penalty"] = args.penalty
    if args.penalty_scale is not None:
        kw["penalty_scale"] = "auto" if args.penalty_scale == "auto" else float(args.penalty_scale)
    for name in ("atol", "rtol", "cg_steps", "linear_solver", "smoothness", "rigidity", "foldover"):
        if getattr(args, name) is not None:
            kw[name] = getattr(args, name)
    t0 = time.perf_counter()
    r = fit_image(surface, src, tgt, **kw)
    cold = time.perf_counter() - t0
    warm = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        r = fit_image(surface, src, tgt, **kw)
        warm.append(time.perf_counter() - t0)
    finest = np.asarray(surface.evaluate(r.points))
    warp = PullWarp.from_surface(surface, src.shape)
    est = grid.copy()
    est[np.asarray(warp.pixels)] = np.asarray(warp.positions(finest))
    covered = np.zeros(len(grid), bool)
    covered[np.asarray(warp.pixels)] = True
    out = score(src, tgt, grid, phi, est, mask & covered)
    out.update(
        time_cold_s=cold,
        time_warm_s=float(np.median(warm)) if warm else None,
        success=bool(r.success),
        message=r.message,
        steps=[h["steps"] for h in r.history],
        control_points=int(pts.shape[0]),
        parameters=int(2 * pts.shape[0]),
        finest_vertices=int(surface.n_vertices),
        dtype=str(np.asarray(jax.numpy.zeros(())).dtype),
        object_covers_mask=bool(covered[mask].all()),
    )
    return out


def run_itk(args, src, tgt, grid, phi, mask):
    import SimpleITK as sitk

    mesh_size = max(1, int(round(args.size / args.spacing)))

    t0 = time.perf_counter()
    out, reg = itk_bspline_registration(
        src, tgt, [mesh_size, mesh_size], iterations=args.itk_iterations,
        gradient_tolerance=args.itk_gradient_tolerance,
    )  # fmt: skip
    wall = time.perf_counter() - t0
    # Physical point of index (i, j) is (x, y) = (j, i): the pixel-centre convention of diffffd.
    field = sitk.TransformToDisplacementField(
        out, sitk.sitkVectorFloat64, [args.size, args.size], [0.0, 0.0], [1.0, 1.0], [1, 0, 0, 1]
    )
    est = grid + sitk.GetArrayFromImage(field).reshape(-1, 2)
    res = score(src, tgt, grid, phi, est, mask)
    res.update(
        time_s=wall,
        stop=reg.GetOptimizerStopConditionDescription(),
        mesh_size=mesh_size,
        parameters=int(len(out.GetParameters())),
        threads=int(sitk.ProcessObject.GetGlobalDefaultNumberOfThreads()),
    )
    return res


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--image", default="camera")
    p.add_argument("--max-disp", type=float, default=8.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--spacing", type=float, default=32.0, help="control / knot spacing, px")
    p.add_argument("--subdiv", type=int, default=2, help="Loop subdivision levels")
    p.add_argument("--levels", type=int, default=3, help="pyramid levels")
    p.add_argument("--solver", default="lm", choices=["lm", "gn", "bfgs"])
    p.add_argument("--max-steps", type=int, default=100)
    p.add_argument("--atol", type=float, default=None, help="fit_image atol (default: its own)")
    p.add_argument("--rtol", type=float, default=None)
    p.add_argument("--cg-steps", dest="cg_steps", type=int, default=None)
    p.add_argument(
        "--linear-solver",
        dest="linear_solver",
        default=None,
        choices=["auto", "qr", "cg"],
        help="cg: the compiled matrix-free solve (default: host sparse normal equations)",
    )
    p.add_argument("--penalty", default="l2", choices=["l2", "charbonnier", "huber", "cauchy"])
    p.add_argument("--penalty-scale", dest="penalty_scale", default=None, help="a number or auto")
    p.add_argument("--smoothness", type=float, default=None)
    p.add_argument("--rigidity", type=float, default=None)
    p.add_argument("--foldover", type=float, default=None)
    p.add_argument("--repeats", type=int, default=3, help="warm diffffd repeats")
    p.add_argument("--margin", type=int, default=8)
    p.add_argument("--no-itk", action="store_true")
    p.add_argument("--itk-iterations", type=int, default=100)
    p.add_argument("--itk-gradient-tolerance", type=float, default=1e-5)
    p.add_argument("--name", default="bench_fit_image")
    p.add_argument(
        "--jax-cache",
        default=None,
        metavar="DIR",
        help="JAX persistent compilation cache folder (a second process then skips compiling)",
    )
    args = p.parse_args(argv)
    if args.jax_cache:
        import jax

        jax.config.update("jax_compilation_cache_dir", args.jax_cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

    src, tgt, grid, phi = make_pair(args)
    m = args.margin
    mask = (grid.min(1) >= m) & (grid.max(1) <= args.size - 1 - m)
    metrics = {"diffffd": run_diffffd(args, src, tgt, grid, phi, mask)}
    if not args.no_itk:
        metrics["simpleitk"] = run_itk(args, src, tgt, grid, phi, mask)
    metrics["identity"] = score(src, tgt, grid, phi, grid, mask)

    out = results_dir(args.name)
    write_json(out / "config.json", {**vars(args), "machine": machine()})
    write_json(out / "metrics.json", metrics)

    print(f"{args.image} {args.size}^2, max displacement {args.max_disp} px, margin {m} px")
    print(f"{'method':<10} {'mean err px':>11} {'max err px':>10} {'PSNR dB':>8} {'time s':>16}")
    d = metrics["diffffd"]
    warm = f"{d['time_warm_s']:.2f}" if d["time_warm_s"] is not None else "-"
    rows = [("identity", metrics["identity"], "-")]
    rows.append(("diffffd", d, f"{warm} (cold {d['time_cold_s']:.1f})"))
    if "simpleitk" in metrics:
        rows.append(("SimpleITK", metrics["simpleitk"], f"{metrics['simpleitk']['time_s']:.2f}"))
    for name, r, t in rows:
        print(
            f"{name:<10} {r['mean_error_px']:>11.4f} {r['max_error_px']:>10.3f} "
            f"{r['psnr_db']:>8.2f} {t:>16}"
        )
    if "simpleitk" in metrics:
        s = metrics["simpleitk"]
        print(
            f"ratios diffffd/ITK: error {d['mean_error_px'] / s['mean_error_px']:.2f}, "
            f"warm time {(d['time_warm_s'] or np.nan) / s['time_s']:.2f}, "
            f"cold time {d['time_cold_s'] / s['time_s']:.2f}"
        )
    print(f"diffffd: {d['message']}; steps per level {d['steps']}")
    return metrics


if __name__ == "__main__":
    main()
