"""Benchmark: real photographs with ground-truth motion -- diffffd against optical flow and ITK.

    python experiments/bench_fit_real.py [--pairs motorcycle coffee chelsea] [--name ...]

Pairs (all ship with scikit-image, no download):

- ``motorcycle``: ``skimage.data.stereo_motorcycle`` -- a *real* stereo pair (Middlebury 2014)
  with its ground-truth disparity; the motion of a left-image pixel is ``(-disparity, 0)``
  (discontinuous at depth edges, occlusions). Gray, downscaled by ``--stereo-scale`` (4), the
  disparity with it; evaluated where the disparity is known.
- ``coffee``, ``chelsea``, ``astronaut``: a real photo (gray, ``--size`` px on the long side)
  warped by a known smooth displacement (Gaussian bumps, up to ``--max-disp`` px, as in
  ``bench_fit_image.py``), with an occluding patch (a piece of another photo, ``--patch`` px)
  pasted into the target. The motion is synthetic but known exactly; evaluated outside the
  patch.

Methods, all estimating the source -> target displacement on the source grid, timed in this
process: diffffd ``fit_image`` (regular control grid of ``--spacing`` px, Loop level
``--subdiv``, 3-level pyramid; L2 and Charbonnier penalties (scale ``--penalty-scale``), and
the recommended setting for occlusions, the redescending Cauchy penalty with
``penalty_scale="auto"`` (from the residuals' median, per level); cold = first call, including
first imports and per-surface host caches -- the default host solver compiles nothing; warm =
the later calls), scikit-image
``optical_flow_tvl1`` and ``optical_flow_ilk`` (defaults; reference = source, moving = target),
SimpleITK B-spline FFD (as in ``bench_fit_image.py``, same knot spacing). Metric: mean
end-point error (EPE, px) and wall time, the median of ``--repeats`` (5) calls of every method
after one untimed call (diffffd's cold call is timed on its own). Goal (issue 12), per pair: ``diffffd_cauchy_auto`` has the
lowest EPE of the methods run, in less time than TV-L1 (printed, and
``goal_lowest_error_faster_than_tvl1`` in the metrics). Writes ``config.json`` and ``metrics.json`` under
``experiments/results/<name>/``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import (  # noqa: E402
    itk_bspline_registration,
    machine,
    results_dir,
    timed,
    write_json,
)


def _gray(img):
    from skimage import color

    img = np.asarray(img, dtype=np.float64)
    if img.max() > 1.0:
        img = img / 255.0
    return color.rgb2gray(img) if img.ndim == 3 else img


def stereo_pair(scale: int):
    from skimage import data, transform

    a, b, disp = data.stereo_motorcycle()
    a, b = _gray(a), _gray(b)
    shape = (a.shape[0] // scale, a.shape[1] // scale)
    a = transform.resize(a, shape, anti_aliasing=True)
    b = transform.resize(b, shape, anti_aliasing=True)
    d = np.asarray(disp, np.float64)[scale // 2 :: scale, scale // 2 :: scale][
        : shape[0], : shape[1]
    ]
    valid = np.isfinite(d)
    flow = np.zeros((*shape, 2))
    flow[..., 0] = np.where(valid, -d / scale, 0.0)
    return a, b, flow, valid


def synthetic_pair(name: str, size: int, max_disp: float, patch: int, seed: int):
    from skimage import data, transform

    img = _gray(getattr(data, name)())
    h, w = img.shape
    f = size / max(h, w)
    img = transform.resize(img, (round(h * f), round(w * f)), anti_aliasing=True)
    h, w = img.shape
    rng = np.random.default_rng(seed)
    centres = rng.uniform(0.25, 0.75, (5, 2)) * [w, h]
    sigma = rng.uniform(min(h, w) / 8, min(h, w) / 5, 5)
    amp = rng.normal(size=(5, 2))

    def d(xy):
        g = np.exp(-((xy[:, None, :] - centres[None]) ** 2).sum(-1) / (2 * sigma**2))
        return g @ amp

    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    grid = np.stack([xx.ravel(), yy.ravel()], 1)
    amp *= max_disp / np.linalg.norm(d(grid), axis=1).max()
    tgt = transform.warp(img, lambda xy: xy + d(xy), order=3, mode="edge")
    phi = grid.copy()
    for _ in range(100):
        phi = grid - d(phi)
    flow = (phi - grid).reshape(h, w, 2)
    # The occluder: a piece of another photo, pasted into the target.
    other = _gray(data.rocket())
    y0, x0 = int(0.3 * h), int(0.55 * w)
    tgt = tgt.copy()
    tgt[y0 : y0 + patch, x0 : x0 + patch] = other[100 : 100 + patch, 200 : 200 + patch]
    valid = np.ones((h, w), bool)
    # Source pixels that land in the patch are not observable: leave them out.
    lands = (phi[:, 0] >= x0 - 1) & (phi[:, 0] <= x0 + patch) & (phi[:, 1] >= y0 - 1)
    lands &= phi[:, 1] <= y0 + patch
    valid &= ~lands.reshape(h, w)
    return img, tgt, flow, valid


def control_grid(h: int, w: int, spacing: float):
    nx = int(np.ceil((w - 1 + 2 * spacing) / spacing)) + 1
    ny = int(np.ceil((h - 1 + 2 * spacing) / spacing)) + 1
    xs, ys = -spacing + np.arange(nx) * spacing, -spacing + np.arange(ny) * spacing
    gx, gy = np.meshgrid(xs, ys)
    pts = np.stack([gx.ravel(), gy.ravel()], 1)
    tri = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            a = j * nx + i
            b, c, e = a + 1, a + nx, a + nx + 1
            tri += [[a, b, e], [a, e, c]] if (i + j) % 2 == 0 else [[a, b, c], [b, e, c]]
    return pts, np.asarray(tri)


def epe(est, flow, valid, margin):
    h, w = valid.shape
    m = valid.copy()
    m[:margin] = m[-margin:] = False
    m[:, :margin] = m[:, -margin:] = False
    return float(np.linalg.norm(est - flow, axis=-1)[m].mean())


def run_diffffd(src, tgt, args, penalty, penalty_scale=None):
    import diffffd

    pts, tri = control_grid(*src.shape, args.spacing)
    surface = diffffd.Surface(diffffd.ControlMesh(pts, tri), levels=args.subdiv)
    kw = dict(
        levels=3,
        max_steps=args.max_steps,
        penalty=penalty,
        penalty_scale=args.penalty_scale if penalty_scale is None else penalty_scale,
        smoothness=args.smoothness,
        pad=args.pad,
        progress=False,
    )
    t0 = time.perf_counter()
    r = diffffd.fit_image(surface, src, tgt, **kw)
    cold = time.perf_counter() - t0
    r, warm = timed(lambda: diffffd.fit_image(surface, src, tgt, **kw), repeat=args.repeats)
    field = r.field(src.shape)
    info = {"time_cold_s": cold, "time_s": warm, "message": r.message}
    info["steps_per_level"] = list(r.steps_per_level)
    return field.source_to_target, info


def run_tvl1(src, tgt, args):
    from skimage.registration import optical_flow_tvl1

    (v, u), t = timed(lambda: optical_flow_tvl1(src, tgt), repeat=args.repeats)
    return np.stack([u, v], -1), {"time_s": t}


def run_ilk(src, tgt, args):
    from skimage.registration import optical_flow_ilk

    (v, u), t = timed(lambda: optical_flow_ilk(src, tgt), repeat=args.repeats)
    return np.stack([u, v], -1), {"time_s": t}


def run_itk(src, tgt, args):
    import SimpleITK as sitk

    h, w = src.shape
    mesh = [max(1, round(w / args.spacing)), max(1, round(h / args.spacing))]
    (out, _), wall = timed(lambda: itk_bspline_registration(src, tgt, mesh), repeat=args.repeats)
    field = sitk.TransformToDisplacementField(
        out, sitk.sitkVectorFloat64, [w, h], [0.0, 0.0], [1.0, 1.0], [1, 0, 0, 1]
    )
    return sitk.GetArrayFromImage(field), {"time_s": wall}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--pairs", nargs="*", default=["motorcycle", "coffee", "chelsea"])
    p.add_argument("--stereo-scale", type=int, default=4)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--max-disp", type=float, default=6.0)
    p.add_argument("--patch", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--spacing", type=float, default=16.0)
    p.add_argument("--subdiv", type=int, default=2)
    p.add_argument("--max-steps", type=int, default=50)
    p.add_argument("--smoothness", type=float, default=1e-4)
    p.add_argument("--penalty-scale", type=float, default=0.05)
    p.add_argument("--margin", type=int, default=6)
    p.add_argument("--no-pad", dest="pad", action="store_false")
    p.add_argument("--no-itk", action="store_true")
    p.add_argument(
        "--repeats", type=int, default=5, help="timed calls per method; the median is reported"
    )
    p.add_argument("--name", default="bench_fit_real")
    args = p.parse_args(argv)

    metrics = {}
    for name in args.pairs:
        if name == "motorcycle":
            src, tgt, flow, valid = stereo_pair(args.stereo_scale)
            kind = "real stereo pair, ground-truth disparity"
        else:
            src, tgt, flow, valid = synthetic_pair(
                name, args.size, args.max_disp, args.patch, args.seed
            )
            kind = "real photo, known synthetic warp + occluding patch"
        row = {"kind": kind, "shape": list(src.shape), "valid_pixels": int(valid.sum())}
        row["identity"] = {"epe_px": epe(np.zeros_like(flow), flow, valid, args.margin)}
        runs = [
            ("diffffd_l2", run_diffffd, (src, tgt, args, "l2")),
            ("diffffd_charbonnier", run_diffffd, (src, tgt, args, "charbonnier")),
            ("diffffd_cauchy_auto", run_diffffd, (src, tgt, args, "cauchy", "auto")),
            ("tvl1", run_tvl1, (src, tgt, args)),
            ("ilk", run_ilk, (src, tgt, args)),
        ]
        if not args.no_itk:
            runs.append(("simpleitk", run_itk, (src, tgt, args)))
        for method, fn, fn_args in runs:
            est, info = fn(*fn_args)
            info["epe_px"] = epe(est, flow, valid, args.margin)
            row[method] = info
        metrics[name] = row

    # The issue-12 goal, per pair: the recommended setting has the lowest EPE of every method
    # run, in less time than TV-L1.
    for row in metrics.values():
        best = row["diffffd_cauchy_auto"]
        others = [v["epe_px"] for k, v in row.items() if isinstance(v, dict) and "time_s" in v]
        row["goal_lowest_error_faster_than_tvl1"] = bool(
            best["epe_px"] <= min(others) and best["time_s"] < row["tvl1"]["time_s"]
        )
    out = results_dir(args.name)
    write_json(out / "config.json", {**vars(args), "machine": machine()})
    write_json(out / "metrics.json", metrics)
    for name, row in metrics.items():
        print(
            f"{name} {row['shape']} ({row['kind']}); identity EPE {row['identity']['epe_px']:.3f}"
        )
        tv = row["tvl1"]
        for method, info in row.items():
            if not isinstance(info, dict) or "time_s" not in info:
                continue
            cold = f" (cold {info['time_cold_s']:.1f})" if "time_cold_s" in info else ""
            print(
                f"  {method:<20} EPE {info['epe_px']:7.3f} px  time {info['time_s']:6.2f} s{cold}"
                f"  EPE/TV-L1 {info['epe_px'] / tv['epe_px']:5.2f}  time/TV-L1 "
                f"{info['time_s'] / tv['time_s']:5.2f}"
            )
        met = "met" if row["goal_lowest_error_faster_than_tvl1"] else "not met"
        print(f"  goal (cauchy/auto: lowest EPE, less time than TV-L1): {met}")
    return metrics


if __name__ == "__main__":
    main()
