"""Benchmark: what a topology edit costs an interactive editor (issue 10, part 4).

    python experiments/bench_edits.py [--sizes 100 1000] [--levels 3] [--edits 4]
                                      [--big 10000 --big-levels 4] [--no-peer]

For each mesh size (random points through ``mesh_from_points``, 256 x 256 RGB image): after
each edit (add, remove and move a point, tag a vertex, cut, flip an edge) the time of a new
``Surface``, its first ``evaluate`` and its first ``render`` of the same-size image, wall
clock and process CPU time, and how many compilations the jitted evaluate and render needed
(trace counts). The peer, measured in the same run: the same work without size buckets
(``evaluate_map`` of the unpadded map under a fresh ``jax.jit``, ``render_mesh`` with an
unpadded ``Renderer``), i.e. a compile for every new topology, as before issue 10. Then the
host build of ``Surface`` for ``--big`` points at ``--big-levels``. Writes ``config.json``
and ``metrics.json`` to ``experiments/results/bench_edits/``; prints a table.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import machine, results_dir, write_json  # noqa: E402

import diffffd  # noqa: E402
from diffffd import Surface, evaluate_map, mesh_from_points, render, render_mesh  # noqa: E402
from diffffd._render import _render_jit  # noqa: E402
from diffffd._surface import _evaluate  # noqa: E402


def _edits(mesh, rng):
    """One mesh per edit kind, each a small change of ``mesh``."""
    pts = mesh.points
    lo, hi = pts.min(0), pts.max(0)
    centre = 0.5 * (lo + hi)
    # an interior vertex near the centre, and an edge out of it
    d = np.linalg.norm(pts - centre, axis=1)
    v = int(np.argmin(d))
    nbrs = sorted({int(w) for t in mesh.triangles for w in t if v in t} - {v})
    out = {}
    out["add"] = diffffd.add_points(mesh, centre + rng.uniform(-2, 2, (1, 2)))
    out["remove"] = diffffd.remove_points(mesh, [v])
    step = 0.2 * np.min(np.linalg.norm(pts[nbrs] - pts[v], axis=1))
    out["move"] = diffffd.move_points(mesh, [v], pts[[v]] + step)
    out["tag"] = diffffd.set_interpolating(mesh, [v])
    w = (hi - lo) * 0.15
    out["cut"] = diffffd.cut(mesh, np.array([centre - w, centre + [w[0], -w[1]]]))
    for u in nbrs:
        try:
            out["flip"] = diffffd.flip_edge(mesh, (v, u))
            break
        except diffffd.MeshError:
            continue
    return out


def _timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def _ours(mesh, image, levels):
    s = Surface(mesh, levels=levels)
    y = s.evaluate(mesh.points)
    render(s, y, image).block_until_ready()


def _peer(mesh, image, levels):
    s = Surface(mesh, levels=levels)
    f = jax.jit(evaluate_map)  # a fresh cache per topology: unpadded shapes compile each time
    y = f(s.surface_map(), mesh.points, mesh.tension, mesh.normal)
    render_mesh(y, image, s.rest, s.triangles, s.layers).block_until_ready()


def run_size(n_points, levels, n_edits, peer, seed=0):
    rng = np.random.default_rng(seed)
    image = rng.uniform(0, 1, (256, 256, 3)).astype(np.float32)
    mesh = mesh_from_points(rng.uniform(8, 248, (n_points, 2)))
    _ours(mesh, image, levels)  # warm: the compile of the first topology
    rows = []
    for i in range(n_edits):
        for kind, edited in _edits(mesh, np.random.default_rng(seed + i)).items():
            ev, rd = _evaluate._cache_size(), _render_jit._cache_size()
            try:
                _, wall, cpu = _timed(lambda e=edited: _ours(e, image, levels))
            except diffffd.MeshError as exc:  # e.g. an edit whose rest surface folds
                rows.append({"edit": kind, "refused": str(exc)})
                continue
            rows.append(
                {
                    "edit": kind,
                    "wall_s": wall,
                    "cpu_s": cpu,
                    "compiles": (_evaluate._cache_size() - ev) + (_render_jit._cache_size() - rd),
                    "n_points": edited.n_points,
                }
            )
        mesh = diffffd.add_points(mesh, rng.uniform(100, 156, (1, 2)))  # next round: new net
    refused = [r for r in rows if "refused" in r]
    rows = [r for r in rows if "refused" not in r]
    walls = np.array([r["wall_s"] for r in rows])
    out = {
        "n_points": n_points,
        "levels": levels,
        "edits": rows,
        "median_wall_s": float(np.median(walls)),
        "p90_wall_s": float(np.percentile(walls, 90)),
        "median_cpu_s": float(np.median([r["cpu_s"] for r in rows])),
        "recompiled_edits": int(sum(r["compiles"] > 0 for r in rows)),
        "n_edits": len(rows),
        "refused": refused,
    }
    if peer:
        peer_rows = []
        for kind, edited in list(_edits(mesh, np.random.default_rng(seed)).items())[:2]:
            _, wall, cpu = _timed(lambda e=edited: _peer(e, image, levels))
            peer_rows.append({"edit": kind, "wall_s": wall, "cpu_s": cpu})
        out["peer_median_wall_s"] = float(np.median([r["wall_s"] for r in peer_rows]))
        out["peer_edits"] = peer_rows
        out["speedup_vs_peer"] = out["peer_median_wall_s"] / out["median_wall_s"]
    return out


def run_big(n_points, levels, seed=0):
    rng = np.random.default_rng(seed)
    mesh = mesh_from_points(rng.uniform(0, 2048, (n_points, 2)))
    _, wall, cpu = _timed(lambda: Surface(mesh, levels=levels))
    return {"n_points": mesh.n_points, "levels": levels, "build_wall_s": wall, "build_cpu_s": cpu}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 1000])
    ap.add_argument("--levels", type=int, default=3)
    ap.add_argument("--edits", type=int, default=3, help="rounds of the six edits per size")
    ap.add_argument("--big", type=int, default=10000)
    ap.add_argument("--big-levels", type=int, default=4)
    ap.add_argument("--no-peer", action="store_true")
    args = ap.parse_args(argv)
    out_dir = results_dir("bench_edits")
    config = vars(args) | {"machine": machine(), "load_average": os.getloadavg()}
    write_json(out_dir / "config.json", config)
    metrics = {"sizes": [], "big": None}
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print("points  level  edits  median wall  p90 wall  median cpu  recompiled  peer   ratio")
    for n in args.sizes:
        r = run_size(n, args.levels, args.edits, not args.no_peer)
        metrics["sizes"].append(r)
        peer = r.get("peer_median_wall_s", float("nan"))
        print(
            f"{n:6d}  {args.levels:5d}  {r['n_edits']:5d}  {1e3 * r['median_wall_s']:8.0f} ms"
            f"  {1e3 * r['p90_wall_s']:5.0f} ms  {1e3 * r['median_cpu_s']:7.0f} ms"
            f"  {r['recompiled_edits']:6d}/{r['n_edits']:<3d}  {peer:5.2f} s"
            f"  {r.get('speedup_vs_peer', float('nan')):5.1f}x"
        )
        write_json(out_dir / "metrics.json", metrics)
    if args.big:
        b = run_big(args.big, args.big_levels)
        metrics["big"] = b
        print(
            f"host build of Surface, {b['n_points']} points at level {b['levels']}: "
            f"{b['build_wall_s']:.2f} s wall, {b['build_cpu_s']:.2f} s cpu"
        )
    write_json(out_dir / "metrics.json", metrics)
    return metrics


if __name__ == "__main__":
    main()
