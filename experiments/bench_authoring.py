"""Benchmark: time to build a control mesh from a 1024 x 1024 mask (``mesh_from_image``).

    python experiments/bench_authoring.py [--points 200 2000] [--size 1024] [--repeat 3]

For each target number of control points, with the border pinned (the default) and fitted
(``pin_border=False``): the wall time of ``mesh_from_image`` (median of ``--repeat`` runs),
which includes building the ``Surface`` that checks the ghost points and measures the border;
the time of one ``Surface(mesh, levels)`` build of the result, measured alone in the same
process (so ``total - surface`` is the authoring itself); the mesh size; and the border error.
The target is < 1 s for 2 000 control points. Writes ``config.json`` and ``metrics.json`` to
``experiments/results/bench_authoring/``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import machine, results_dir, timeit, write_json  # noqa: E402

from diffffd import Surface, mesh_from_image  # noqa: E402


def horse_mask(size: int) -> np.ndarray:
    """scikit-image's bundled horse silhouette, resized (nearest) to ``size x size``."""
    from skimage import data
    from skimage.transform import resize

    return resize(~data.horse(), (size, size), order=0) > 0.5


def run_case(mask: np.ndarray, n_points: int, *, pin_border: bool, levels: int, repeat: int):
    mesh, report = mesh_from_image(mask, n_points=n_points, pin_border=pin_border, levels=levels)
    total = timeit(
        lambda: mesh_from_image(mask, n_points=n_points, pin_border=pin_border, levels=levels),
        repeat=repeat,
    )
    t0 = time.perf_counter()
    Surface(mesh, levels=levels)
    surface_s = time.perf_counter() - t0
    return {
        "target_points": n_points,
        "pin_border": pin_border,
        "levels": levels,
        "n_points": mesh.n_points,
        "n_triangles": mesh.n_triangles,
        "pinned": report.pinned,
        "unpinned": len(report.unpinned),
        "peeled": report.n_peeled,
        "total_s": total,
        "surface_build_s": surface_s,
        "authoring_s": max(total - surface_s, 0.0),
        "border_error_max_px": report.border_error_max,
        "border_error_mean_px": report.border_error_mean,
        "outline_error_max_px": report.outline_error_max,
    }


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, nargs="+", default=[200, 2000])
    ap.add_argument("--size", type=int, default=1024, help="mask side in pixels")
    ap.add_argument("--levels", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    out = results_dir("bench_authoring")
    config = {
        "points": args.points,
        "size": args.size,
        "levels": args.levels,
        "repeat": args.repeat,
        "mask": "skimage.data.horse, inverted, nearest-resized",
        "machine": machine(),
    }
    write_json(out / "config.json", config)
    mask = horse_mask(args.size)
    rows = []
    for n in args.points:
        for pin in (True, False):
            rows.append(run_case(mask, n, pin_border=pin, levels=args.levels, repeat=args.repeat))
    write_json(out / "metrics.json", {"cases": rows, "target_s_at_2000": 1.0})

    head = (
        f"{'target':>6} {'pin':>5} {'points':>6} {'tris':>6} {'total s':>8} {'surface s':>9} "
        f"{'author s':>8} {'err max':>8} {'err mean':>8}"
    )
    print(f"mesh_from_image on a {args.size}x{args.size} mask, levels={args.levels}")
    print(head)
    for r in rows:
        print(
            f"{r['target_points']:>6} {str(r['pin_border']):>5} {r['n_points']:>6} "
            f"{r['n_triangles']:>6} {r['total_s']:>8.3f} {r['surface_build_s']:>9.3f} "
            f"{r['authoring_s']:>8.3f} {r['border_error_max_px']:>8.3f} "
            f"{r['border_error_mean_px']:>8.3f}"
        )
    print(f"wrote {out / 'config.json'} and {out / 'metrics.json'}")
    return {"config": config, "cases": rows}


if __name__ == "__main__":
    main()
