"""Experiment: how often a tag is refused on ordinary nets, with and without border caps.

    python experiments/tag_refusals.py [--nets 20] [--points 40] [--levels 3]

Nets: ``mesh_from_points`` of ``--points`` uniform random points in a 100 px square (seeds
0..``--nets``-1). Every vertex of every net is tagged alone (``set_interpolating``) and its
``Surface`` built; a ``GhostError`` is a refusal (docs/method.md §Rest spread and folds). Runs
``max_cap_angle`` 180 (border caps kept, the builder before caps were peeled) and the default
(150), and reports the refusal rate, the refusals by kind (interior / border vertex) and the
share of the nets' area kept. Writes ``metrics.json`` under ``experiments/results/<name>/``.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import machine, results_dir, write_json  # noqa: E402


def _border_vertices(tri: np.ndarray) -> set[int]:
    e = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    edges, counts = np.unique(e, axis=0, return_counts=True)
    return set(edges[counts == 1].ravel().tolist())


def _area(mesh) -> float:
    p = mesh.points[mesh.triangles]
    a, b = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    return float(0.5 * np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum())


def run(nets: int, points: int, levels: int, max_cap_angle: float) -> dict:
    import diffffd

    out = {"vertices": 0, "refused_interior": 0, "refused_border": 0, "area": 0.0}
    for seed in range(nets):
        pts = np.random.default_rng(seed).uniform(0, 100, (points, 2))
        mesh = diffffd.mesh_from_points(pts, cleanup=diffffd.Cleanup(max_cap_angle=max_cap_angle))
        border = _border_vertices(mesh.triangles)
        out["area"] += _area(mesh)
        for v in range(mesh.n_points):
            out["vertices"] += 1
            try:
                diffffd.Surface(diffffd.set_interpolating(mesh, [v]), levels=levels)
            except diffffd.GhostError:
                out["refused_border" if v in border else "refused_interior"] += 1
    out["refused"] = out["refused_interior"] + out["refused_border"]
    out["refused_share"] = out["refused"] / out["vertices"]
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--nets", type=int, default=20)
    p.add_argument("--points", type=int, default=40)
    p.add_argument("--levels", type=int, default=3)
    p.add_argument("--name", default="tag_refusals")
    args = p.parse_args(argv)
    metrics = {
        "caps_kept": run(args.nets, args.points, args.levels, 180.0),
        "default": run(args.nets, args.points, args.levels, 150.0),
    }
    metrics["default"]["area_kept"] = metrics["default"]["area"] / metrics["caps_kept"]["area"]
    write_json(results_dir(args.name) / "metrics.json", {**metrics, "machine": machine()})
    for name, m in metrics.items():
        print(
            f"{name:<10} refused {m['refused']} of {m['vertices']} tags "
            f"({100 * m['refused_share']:.1f} %: {m['refused_interior']} interior, "
            f"{m['refused_border']} border)"
            + (f"; area kept {m['area_kept']:.4f}" if "area_kept" in m else "")
        )
    return metrics


if __name__ == "__main__":
    main()
