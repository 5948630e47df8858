"""Benchmark: landmark fitting with ``diffffd.fit_landmarks`` versus scikit-image transforms.

    python experiments/bench_fit_landmarks.py [--points 1000] [--landmarks 100] [--levels 2]

A jittered-grid control mesh of about ``--points`` control points on a 512 px square is fitted
to ``--landmarks`` source landmarks (uniform on the rest surface) moved by a known smooth warp
(an affine part plus a sum of Gaussian bumps, up to ``--max-disp`` px). The same landmark pairs
give scikit-image's ``ThinPlateSplineTransform`` and ``PiecewiseAffineTransform``. All three
are scored at ``--held-out`` other points of the rest surface: mean / max / RMS error against
the true warp, in pixels, over the points inside the landmarks' convex hull (where the
piecewise-affine map is defined) and, for diffffd and TPS, over every held-out point.

Timing: diffffd's fit (``fit_landmarks`` with positions free, quadratic terms: one sparse
linear solve, no JIT) is the median over ``--repeats`` fresh landmark sets after a first call
(which builds the per-surface caches: limit stencil CSR, ghost map, Laplacian); scikit-image's
``estimate`` likewise. A smoothness sweep shows the accuracy / interpolation trade-off.
Writes ``config.json`` and ``metrics.json`` under ``experiments/results/bench_fit_landmarks/``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import jittered_grid_mesh, machine, results_dir, write_json  # noqa: E402

SIZE = 512.0


def smooth_warp(max_disp: float, *, seed: int = 0):
    """``f(xy) -> (P, 2)``: a mild affine map plus Gaussian bumps (max bump |d| = max_disp)."""
    rng = np.random.default_rng(seed)
    A = np.eye(2) + rng.normal(scale=0.03, size=(2, 2))
    t = rng.normal(scale=3.0, size=2)
    centres = rng.uniform(0.2 * SIZE, 0.8 * SIZE, (6, 2))
    sigma = rng.uniform(SIZE / 10, SIZE / 5, 6)
    amp = rng.normal(size=(6, 2))
    grid = np.stack(np.meshgrid(np.linspace(0, SIZE, 64), np.linspace(0, SIZE, 64)), -1)
    grid = grid.reshape(-1, 2)

    def bumps(xy):
        g = np.exp(-((xy[:, None, :] - centres[None]) ** 2).sum(-1) / (2 * sigma**2))
        return g @ amp

    amp *= max_disp / np.linalg.norm(bumps(grid), axis=1).max()
    c = SIZE / 2
    return lambda xy: (xy - c) @ A.T + c + t + bumps(xy)


def sample_on_surface(surface, n: int, rng) -> np.ndarray:
    """``n`` uniform points inside the rest limit surface (rejection sampling)."""
    from diffffd._locate import locate_points

    out = []
    while sum(len(o) for o in out) < n:
        p = rng.uniform(0, SIZE, (4 * n, 2))
        inside = locate_points(p, surface.rest, surface.triangles).inside
        out.append(p[inside])
    return np.concatenate(out)[:n]


def diffffd_positions(surface, result, points):
    from diffffd._locate import locate_points

    loc = locate_points(points, surface.rest, surface.triangles)
    finest = np.asarray(surface.evaluate(result.points), dtype=np.float64)
    corners = finest[surface.triangles[loc.triangle]]
    return np.einsum("pk,pkd->pd", loc.barycentric, corners)


def errors(pred, true, mask=None):
    e = np.linalg.norm(pred - true, axis=1)
    if mask is not None:
        e = e[mask]
    return {
        "mean_px": float(e.mean()),
        "max_px": float(e.max()),
        "rms_px": float(np.sqrt(np.mean(e**2))),
    }


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--points", type=int, default=1000)
    p.add_argument("--landmarks", type=int, default=100)
    p.add_argument("--held-out", type=int, default=5000)
    p.add_argument("--levels", type=int, default=2)
    p.add_argument("--max-disp", type=float, default=12.0)
    p.add_argument("--smoothness", type=float, default=1e-4, help="fit_landmarks smoothness")
    p.add_argument("--sweep", type=float, nargs="*", default=[0.0, 1e-6, 1e-4, 1e-2, 1.0])
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    from scipy.spatial import Delaunay
    from skimage.transform import PiecewiseAffineTransform, ThinPlateSplineTransform

    from diffffd import ControlMesh, Surface, fit_landmarks

    pts, tri = jittered_grid_mesh(args.points, size=SIZE, seed=args.seed)
    t0 = time.perf_counter()
    surface = Surface(ControlMesh(pts, tri), levels=args.levels)
    build_s = time.perf_counter() - t0
    warp = smooth_warp(args.max_disp, seed=args.seed)
    rng = np.random.default_rng(args.seed + 1)
    src = sample_on_surface(surface, args.landmarks, rng)
    dst = warp(src)
    held = sample_on_surface(surface, args.held_out, rng)
    true = warp(held)
    in_hull = Delaunay(src).find_simplex(held) >= 0

    t0 = time.perf_counter()
    r = fit_landmarks(surface, src, dst, smoothness=args.smoothness)
    first_s = time.perf_counter() - t0
    pred = diffffd_positions(surface, r, held)

    tps = ThinPlateSplineTransform.from_estimate(src, dst)
    pat = PiecewiseAffineTransform.from_estimate(src, dst)
    metrics = {
        "diffffd": {
            "hull": errors(pred, true, in_hull),
            "all": errors(pred, true),
            "landmark_rms_px": float(r.residuals["landmarks"] / np.sqrt(len(src))),
            "success": bool(r.success),
            "message": r.message,
        },
        "tps": {"hull": errors(tps(held), true, in_hull), "all": errors(tps(held), true)},
        "piecewise_affine": {"hull": errors(pat(held), true, in_hull)},
        "identity": {"hull": errors(held, true, in_hull), "all": errors(held, true)},
    }

    # Timing on fresh landmark sets (the surface caches are warm after the first call).
    sets = []
    for _ in range(args.repeats):
        s = sample_on_surface(surface, args.landmarks, rng)
        sets.append((s, warp(s)))
    times = {"diffffd": [], "tps": [], "piecewise_affine": []}
    for s, d in sets:
        t0 = time.perf_counter()
        fit_landmarks(surface, s, d, smoothness=args.smoothness)
        times["diffffd"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ThinPlateSplineTransform.from_estimate(s, d)
        times["tps"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        PiecewiseAffineTransform.from_estimate(s, d)
        times["piecewise_affine"].append(time.perf_counter() - t0)
    for k, v in times.items():
        metrics[k]["fit_ms"] = 1e3 * float(np.median(v))
    metrics["diffffd"]["first_fit_ms"] = 1e3 * first_s

    sweep = []
    for w in args.sweep:
        rw = fit_landmarks(surface, src, dst, smoothness=w)
        pw = diffffd_positions(surface, rw, held)
        sweep.append(
            {
                "smoothness": w,
                "hull_mean_px": errors(pw, true, in_hull)["mean_px"],
                "all_mean_px": errors(pw, true)["mean_px"],
                "landmark_rms_px": float(rw.residuals["landmarks"] / np.sqrt(len(src))),
            }
        )
    metrics["smoothness_sweep"] = sweep

    out = results_dir("bench_fit_landmarks")
    config = {
        **vars(args),
        "control_points": int(pts.shape[0]),
        "finest_vertices": int(surface.n_vertices),
        "surface_build_s": build_s,
        "held_out_in_hull": int(in_hull.sum()),
        "machine": machine(),
    }
    write_json(out / "config.json", config)
    write_json(out / "metrics.json", metrics)

    print(
        f"{pts.shape[0]} control points, levels {args.levels} ({surface.n_vertices} finest "
        f"vertices), {len(src)} landmarks, {len(held)} held-out points ({in_hull.sum()} in hull)"
    )
    print(f"{'method':<18} {'hull mean':>9} {'hull max':>9} {'all mean':>9} {'fit ms':>8}")
    for name in ("identity", "diffffd", "tps", "piecewise_affine"):
        m = metrics[name]
        allm = f"{m['all']['mean_px']:.3f}" if "all" in m else "-"
        ms = f"{m['fit_ms']:.1f}" if "fit_ms" in m else "-"
        print(
            f"{name:<18} {m['hull']['mean_px']:>9.3f} {m['hull']['max_px']:>9.3f} {allm:>9} {ms:>8}"
        )
    d, t = metrics["diffffd"], metrics["tps"]
    print(
        f"ratios diffffd/TPS: hull error {d['hull']['mean_px'] / t['hull']['mean_px']:.2f}, "
        f"fit time {d['fit_ms'] / t['fit_ms']:.2f}; first diffffd call {d['first_fit_ms']:.0f} ms"
    )
    print("smoothness sweep (hull mean px / all mean px / landmark rms px):")
    for row in sweep:
        print(
            f"  {row['smoothness']:<8g} {row['hull_mean_px']:.3f} / {row['all_mean_px']:.3f} / "
            f"{row['landmark_rms_px']:.2e}"
        )
    return metrics


if __name__ == "__main__":
    main()
