"""Benchmark: animation frames per second, diffffd versus scikit-image's piecewise affine warp.

    python experiments/bench_animation.py [--frames 48] [--points 150] [--levels 3]
        [--batch-sizes 1 4 8 16] [--repeat 3] [--peer-frames N]

A 512 x 512 RGB image (``skimage.data.astronaut()``) is deformed by a control mesh of about 150
points (a jittered grid, Delaunay-triangulated) at subdivision level 3, through ``--frames``
poses of a travelling wave. Measured in one process, on the same poses:

- **render**: :func:`diffffd.render_frames` (surface evaluation + push render, jitted once,
  one call per batch), frames delivered as NumPy arrays; per batch size and per batching mode
  (``vmap=True``: frames of a batch vectorized with ``jax.vmap``; ``vmap=False``: one after
  another in the same call, ``lax.map``, the CPU default), median of ``--repeat`` runs after a
  warm-up run (compilation reported separately);
- **render + GIF** / **render + MP4**: :func:`diffffd.write_animation` end to end (render,
  PNG frames with manifest, GIF with a global palette / H.264 MP4), median of ``--repeat``;
- **peer**: per frame, ``skimage.transform.PiecewiseAffineTransform.estimate`` on the same
  control points (deformed -> rest, the inverse map) and ``skimage.transform.warp`` (bilinear),
  for the same number of frames (``--peer-frames`` to time fewer and extrapolate).

Writes ``config.json`` and ``metrics.json`` to ``experiments/results/bench_animation/`` and prints
a table. The load average before and after is recorded: other processes on the machine make the
numbers noisy.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import jittered_grid_mesh, machine, results_dir, write_json  # noqa: E402

from diffffd import ControlMesh, PoseBatch, Surface  # noqa: E402
from diffffd._animate import RenderSettings, render_frames, use_vmap  # noqa: E402
from diffffd._io.film import FilmOptions, write_animation  # noqa: E402


def wave_poses(points: np.ndarray, n_frames: int, *, size: float, amplitude: float) -> PoseBatch:
    """A travelling wave: every control point moves on an ellipse whose phase follows x + y."""
    t = np.arange(n_frames) / n_frames
    phase = 2 * np.pi * (t[:, None] + (points[:, 0] + points[:, 1])[None] / size)
    d = amplitude * np.stack([np.cos(phase), 0.6 * np.sin(phase)], axis=-1)
    return PoseBatch(
        times=t,
        points=points[None] + d,
        tension=np.ones((n_frames, 0)),
        normal=np.zeros((n_frames, 0)),
    )


def _median_time(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--points", type=int, default=150)
    ap.add_argument("--levels", type=int, default=3)
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 4, 8, 16])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--peer-frames", type=int, default=None, help="peer frames to time")
    ap.add_argument("--no-mp4", action="store_true")
    args = ap.parse_args(argv)

    from skimage import data
    from skimage.transform import PiecewiseAffineTransform, warp

    image = data.astronaut().astype(np.float32) / 255.0
    size = image.shape[0]
    pts, tri = jittered_grid_mesh(args.points, size=float(size - 1), seed=0)
    mesh = ControlMesh(pts, tri)
    t0 = time.perf_counter()
    surface = Surface(mesh, levels=args.levels)
    build_s = time.perf_counter() - t0
    poses = wave_poses(pts, args.frames, size=float(size), amplitude=12.0)
    load_before = os.getloadavg()

    def run_render(batch: int, vmap: bool):
        look = RenderSettings(batch_size=batch, vmap=vmap)
        frames = render_frames(surface, image, poses, render=look, progress=False)
        for _ in frames:
            pass

    render = {}
    for vmap in (False, True):
        for b in args.batch_sizes:
            t0 = time.perf_counter()
            run_render(b, vmap)
            first = time.perf_counter() - t0
            steady = _median_time(lambda b=b, v=vmap: run_render(b, v), args.repeat)
            render[(b, vmap)] = {
                "seconds": steady,
                "fps": args.frames / steady,
                "first_run_s": first,
                "compile_s_estimate": max(0.0, first - steady),
            }
    default = use_vmap()
    best_b = max(args.batch_sizes, key=lambda b: render[(b, default)]["fps"])
    best = render[(best_b, default)]

    with tempfile.TemporaryDirectory() as tmp:
        outputs = {"gif": Path(tmp) / "out.gif"}
        if not args.no_mp4:
            outputs["mp4"] = Path(tmp) / "out.mp4"
        encoded = {}
        for kind, out in outputs.items():

            def write(out=out):
                write_animation(
                    out,
                    surface,
                    image,
                    poses,
                    render=RenderSettings(batch_size=best_b),
                    film=FilmOptions(fps=24),
                    progress=False,
                )

            write()  # warm (and checks it works)
            steady = _median_time(write, args.repeat)
            encoded[kind] = {
                "seconds": steady,
                "fps": args.frames / steady,
                "bytes": out.stat().st_size,
            }

    n_peer = args.frames if args.peer_frames is None else min(args.peer_frames, args.frames)
    t0 = time.perf_counter()
    for i in range(n_peer):
        # warp's inverse map: output (deformed) coordinates -> input (rest) coordinates
        if hasattr(PiecewiseAffineTransform, "from_estimate"):
            tform = PiecewiseAffineTransform.from_estimate(poses.points[i], pts)
        else:  # scikit-image < 0.26
            tform = PiecewiseAffineTransform()
            tform.estimate(poses.points[i], pts)
        warp(image, tform, order=1, output_shape=image.shape[:2])
    peer_s = (time.perf_counter() - t0) * args.frames / n_peer
    load_after = os.getloadavg()

    peer_fps = args.frames / peer_s
    metrics = {
        "surface": repr(surface),
        "build_s": build_s,
        "render": {f"batch={b},vmap={v}": r for (b, v), r in render.items()},
        "default_vmap": default,
        "best_batch_size": best_b,
        "render_fps": best["fps"],
        "encoded": encoded,
        "peer_fps": peer_fps,
        "peer_frames_timed": n_peer,
        "render_speedup_over_peer": best["fps"] / peer_fps,
        "gif_speedup_over_peer": encoded["gif"]["fps"] / peer_fps,
        "load_average_before": load_before,
        "load_average_after": load_after,
        "targets": {"render_fps>=20": best["fps"] >= 20,
                    "speedup>=10": best["fps"] / peer_fps >= 10},
    }  # fmt: skip
    config = {
        "frames": args.frames,
        "image": "skimage.data.astronaut() 512x512 RGB float32",
        "control_points": int(mesh.n_points),
        "control_triangles": int(mesh.n_triangles),
        "levels": args.levels,
        "finest_triangles": int(surface.triangles.shape[0]),
        "batch_sizes": args.batch_sizes,
        "repeat": args.repeat,
        "machine": machine(),
    }
    out = results_dir("bench_animation")
    write_json(out / "config.json", config)
    write_json(out / "metrics.json", metrics)

    print(f"{surface}; {args.frames} frames of {size}x{size} RGB; load {load_before[0]:.2f}")
    print(f"{'what':<28}{'s':>9}{'frames/s':>10}{'x peer':>9}")
    for (b, vmap), v in render.items():
        name = f"render, batch {b}, {'vmap' if vmap else 'map'}"
        print(f"{name:<28}{v['seconds']:>9.3f}{v['fps']:>10.1f}{v['fps'] / peer_fps:>9.1f}")
    for kind, v in encoded.items():
        name = f"render + {kind.upper()} (batch {best_b})"
        print(f"{name:<28}{v['seconds']:>9.3f}{v['fps']:>10.1f}{v['fps'] / peer_fps:>9.1f}")
    name = "skimage piecewise affine"
    print(f"{name:<28}{peer_s:>9.3f}{peer_fps:>10.2f}{1.0:>9.1f}")
    print(f"compile (estimate, batch {best_b}): {best['compile_s_estimate']:.2f} s; "
          f"load average {load_before[0]:.2f} -> {load_after[0]:.2f}")  # fmt: skip
    return metrics


if __name__ == "__main__":
    main()
