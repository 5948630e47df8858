"""Benchmark: what a user waits for -- fresh processes fitting a 256^2 pair, against SimpleITK.

    python experiments/bench_fit_cold.py [--size 256] [--no-pad] [--name bench_fit_cold]

Every timed run is a fresh Python process (``subprocess``), timed by the parent from spawn to
exit: it imports, builds the surface, loads the pair (saved once by the parent, so no child
pays for making it) and fits. Runs, in one invocation, on the pair of
``bench_fit_image.py`` (a scikit-image photo warped by a smooth displacement of up to 8 px):

- ``itk``: SimpleITK B-spline FFD (``bench_fit_image.run_itk``: mean squares, L-BFGS-B, 3-level
  pyramid, same knot spacing), in a fresh process;
- ``first``: ``diffffd.fit_image`` in a fresh process with an *empty* compilation cache (a
  temporary folder: the user's own cache is not touched);
- ``repeat``: the same in a second fresh process, now with a warm cache;
- ``warm``: a second ``fit_image`` inside the ``repeat`` process (what each further frame or
  image of the same size costs);
- ``landmarks_first`` / ``landmarks_repeat``: the first ``fit_landmarks`` call of a fresh
  process with tension and normal free (nonlinear), empty and warm cache.

The default fits (``"lm"``: host sparse normal equations) compile nothing; what a fresh process
still compiles here is the scoring (``surface.evaluate``, the pull warp), whose programs the
cache keeps. ``--no-pad`` only matters for the compiled solve (``linear_solver="cg"``).

Goals (issue 12): first <= 3x itk, repeat <= itk with lower error, warm <= itk / 2,
landmarks_first < 2 s. Writes ``config.json`` and ``metrics.json`` under
``experiments/results/<name>/``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from _common import machine, results_dir, write_json  # noqa: E402


def _child_image(args) -> dict:
    t0 = time.perf_counter()
    from bench_fit_image import control_grid, score

    import diffffd
    from diffffd._warp import PullWarp

    t_import = time.perf_counter() - t0
    z = np.load(args.pair)
    src, tgt, grid, phi, mask = (z[k] for k in ("src", "tgt", "grid", "phi", "mask"))
    pts, tri = control_grid(src.shape[0], args.spacing)
    surface = diffffd.Surface(diffffd.ControlMesh(pts, tri), levels=args.subdiv)
    kw = dict(levels=args.levels, max_steps=args.max_steps, pad=args.pad, progress=False)
    t1 = time.perf_counter()
    r = diffffd.fit_image(surface, src, tgt, **kw)
    t_fit = time.perf_counter() - t1
    t2 = time.perf_counter()
    r = diffffd.fit_image(surface, src, tgt, **kw)
    t_warm = time.perf_counter() - t2
    finest = np.asarray(surface.evaluate(r.points))
    warp = PullWarp.from_surface(surface, src.shape)
    est = grid.copy()
    est[np.asarray(warp.pixels)] = np.asarray(warp.positions(finest))
    out = score(src, tgt, grid, phi, est, mask)
    out.update(
        import_s=t_import,
        first_fit_s=t_fit,
        warm_fit_s=t_warm,
        steps_per_level=list(r.steps_per_level),
        message=r.message,
        success=bool(r.success),
    )
    return out


def _child_itk(args) -> dict:
    t0 = time.perf_counter()
    import bench_fit_image as bfi

    z = np.load(args.pair)
    src, tgt, grid, phi, mask = (z[k] for k in ("src", "tgt", "grid", "phi", "mask"))
    ns = argparse.Namespace(
        size=src.shape[0], spacing=args.spacing, itk_iterations=100, itk_gradient_tolerance=1e-5
    )
    out = bfi.run_itk(ns, src, tgt, grid, phi, mask)
    out["in_process_s"] = time.perf_counter() - t0
    return out


def _child_landmarks(args) -> dict:
    t0 = time.perf_counter()
    from _common import jittered_grid_mesh

    import diffffd

    t_import = time.perf_counter() - t0
    pts, tri = jittered_grid_mesh(100, size=256.0, seed=0)
    inner = np.flatnonzero((pts > 40).all(1) & (pts < 216).all(1))[::4][:8]
    mesh = diffffd.ControlMesh(pts, tri, interpolating=inner.tolist())
    surface = diffffd.Surface(mesh, levels=2)
    rng = np.random.default_rng(1)
    src = np.concatenate([pts[inner], rng.uniform(30, 226, (40, 2))])
    dst = src + np.stack([4 * np.sin(src[:, 1] / 40), 3 * np.cos(src[:, 0] / 50)], 1)
    t1 = time.perf_counter()
    r = diffffd.fit_landmarks(surface, src, dst, fit_tension=True, fit_normal=True)
    t_fit = time.perf_counter() - t1
    return {
        "import_s": t_import,
        "first_fit_s": t_fit,
        "message": r.message,
        "success": bool(r.success),
        "landmark_rms_px": float(r.residuals["landmarks"] / np.sqrt(len(src))),
    }


def _spawn(kind: str, args, cache: str | None) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "DIFFFFD_"))}
    if cache is None:
        env["DIFFFFD_NO_COMPILE_CACHE"] = "1"
    else:
        env["DIFFFFD_CACHE_DIR"] = cache
    cmd = [sys.executable, os.path.abspath(__file__), "--child", kind, "--pair", args.pair]
    cmd += ["--spacing", str(args.spacing), "--subdiv", str(args.subdiv)]
    cmd += ["--levels", str(args.levels), "--max-steps", str(args.max_steps)]
    cmd += [] if args.pad else ["--no-pad"]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1200)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"child {kind} failed:\n{p.stderr}")
    out = json.loads(p.stdout.strip().splitlines()[-1])
    out["process_wall_s"] = wall
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--image", default="camera")
    p.add_argument("--max-disp", type=float, default=8.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--spacing", type=float, default=32.0)
    p.add_argument("--subdiv", type=int, default=2)
    p.add_argument("--levels", type=int, default=3)
    p.add_argument("--max-steps", type=int, default=100)
    p.add_argument("--no-pad", dest="pad", action="store_false", help="one program per level")
    p.add_argument("--name", default="bench_fit_cold")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    p.add_argument("--pair", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        fn = {"image": _child_image, "itk": _child_itk, "landmarks": _child_landmarks}
        print(json.dumps(fn[args.child](args), default=float))
        return {}

    import bench_fit_image as bfi

    out = results_dir(args.name)
    src, tgt, grid, phi = bfi.make_pair(args)
    m = 8
    mask = (grid.min(1) >= m) & (grid.max(1) <= args.size - 1 - m)
    args.pair = str(out / "pair.npz")
    np.savez(args.pair, src=src, tgt=tgt, grid=grid, phi=phi, mask=mask)
    image_cache = tempfile.mkdtemp(prefix="diffffd-bench-cache-")
    lm_cache = tempfile.mkdtemp(prefix="diffffd-bench-cache-")
    metrics = {
        "itk": _spawn("itk", args, None),
        "first": _spawn("image", args, image_cache),
        "repeat": _spawn("image", args, image_cache),
        "landmarks_first": _spawn("landmarks", args, lm_cache),
        "landmarks_repeat": _spawn("landmarks", args, lm_cache),
    }
    itk = metrics["itk"]["process_wall_s"]
    itk_fit = metrics["itk"]["time_s"]
    first, rep = metrics["first"], metrics["repeat"]
    warm = min(first["warm_fit_s"], rep["warm_fit_s"])
    lm = metrics["landmarks_first"]
    metrics["ratios"] = {
        "first_over_itk_process": first["process_wall_s"] / itk,
        "repeat_over_itk_process": rep["process_wall_s"] / itk,
        "warm_fit_over_itk_registration": warm / itk_fit,
        "error_diffffd_over_itk": rep["mean_error_px"] / metrics["itk"]["mean_error_px"],
    }
    metrics["goals"] = {
        "first_run_at_most_3x_itk": first["process_wall_s"] <= 3 * itk,
        "repeat_run_no_slower_than_itk": rep["process_wall_s"] <= itk,
        "repeat_run_lower_error": rep["mean_error_px"] < metrics["itk"]["mean_error_px"],
        "warm_fit_at_most_half_itk": warm <= 0.5 * itk_fit,
        "first_fit_landmarks_under_2s": lm["first_fit_s"] < 2.0,
    }
    write_json(out / "config.json", {**vars(args), "machine": machine()})
    write_json(out / "metrics.json", metrics)
    print(f"{args.image} {args.size}^2, pad={args.pad}; process wall = spawn to exit")
    print(f"{'run':<18} {'wall s':>8} {'in-process fit s':>17} {'mean err px':>12}")
    print(
        f"{'SimpleITK':<18} {itk:>8.2f} {itk_fit:>17.2f} {itk and metrics['itk']['mean_error_px']:>12.4f}"
    )
    for key in ("first", "repeat"):
        r = metrics[key]
        print(
            f"{'diffffd ' + key:<18} {r['process_wall_s']:>8.2f} {r['first_fit_s']:>17.2f} "
            f"{r['mean_error_px']:>12.4f}"
        )
    print(f"{'diffffd warm':<18} {'':>8} {warm:>17.2f}")
    for key in ("landmarks_first", "landmarks_repeat"):
        r = metrics[key]
        print(f"{key:<18} {r['process_wall_s']:>8.2f} {r['first_fit_s']:>17.2f}")
    for k, v in metrics["ratios"].items():
        print(f"  {k}: {v:.2f}")
    for k, v in metrics["goals"].items():
        print(f"  goal {k}: {'met' if v else 'NOT met'}")
    return metrics


if __name__ == "__main__":
    main()
