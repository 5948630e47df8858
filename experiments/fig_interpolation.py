"""Figures 4 and 5 of the paper: local interpolation (border and interior) and a tension sweep.

    python experiments/fig_interpolation.py [--levels 4]

Writes ``fig4_interpolation.png`` and ``fig5_tension.png`` (plus config.json / metrics.json)
to ``experiments/results/fig_interpolation/``. Figure 4: the same control mesh subdivided
without interpolation, with an interpolating border vertex, and with an interpolating interior
vertex; the limit border is drawn with its normals. Figure 5: only the tension at one border
vertex (the "nose tip") changes.
"""

from __future__ import annotations

import argparse
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
from _common import results_dir, write_json  # noqa: E402

from diffffd import ControlMesh, Surface  # noqa: E402


def example_mesh():
    """A small irregular blob: 7 border vertices, 3 interior ones."""
    pts = np.array(
        [
            [10, 40],
            [30, 8],
            [62, 4],
            [92, 22],
            [100, 58],
            [70, 86],
            [32, 82],  # border
            [40, 38],
            [68, 34],
            [58, 60],  # interior
        ],
        dtype=float,
    )
    tri = np.array(
        [
            [0, 1, 7],
            [1, 2, 7],
            [2, 8, 7],
            [2, 3, 8],
            [3, 4, 8],
            [4, 9, 8],
            [4, 5, 9],
            [5, 6, 9],
            [6, 7, 9],
            [6, 0, 7],
            [7, 8, 9],
        ]
    )
    return pts, tri


def draw(ax, surface, title, *, normals=True):
    rest = surface.rest
    ax.triplot(rest[:, 0], rest[:, 1], surface.triangles, color="0.85", lw=0.3)
    mesh = surface.mesh
    ext = surface.extended_points_numpy()
    ax.triplot(ext[:, 0], ext[:, 1], surface.layout.triangles, color="tab:blue", lw=0.8)
    ax.plot(*mesh.points.T, "o", color="tab:blue", ms=4)
    if surface.layout.n_ghost:
        g = ext[mesh.n_points :]
        ax.plot(*g.T, "s", color="tab:orange", ms=3.5, label="ghost points")
    if mesh.interpolating:
        ip = mesh.points[list(mesh.interpolating)]
        ax.plot(*ip.T, "*", color="tab:red", ms=11, label="interpolating")
    for loop in surface.boundary_loops:
        curve = rest[np.r_[loop, loop[:1]]]
        ax.plot(*curve.T, color="k", lw=1.4)
        if normals:
            tangent = np.roll(rest[loop], -1, 0) - np.roll(rest[loop], 1, 0)
            nrm = np.stack([tangent[:, 1], -tangent[:, 0]], 1)
            nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
            step = max(1, len(loop) // 48)
            for p, d in zip(rest[loop][::step], nrm[::step], strict=True):
                ax.plot([p[0], p[0] + 6 * d[0]], [p[1], p[1] + 6 * d[1]], color="tab:green", lw=0.7)
    ax.set_title(title, fontsize=10)
    ax.set_aspect("equal")
    ax.invert_yaxis()  # image convention: y down
    ax.set_xticks([])
    ax.set_yticks([])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--levels", type=int, default=4)
    args = parser.parse_args(argv)
    out = results_dir("fig_interpolation")
    pts, tri = example_mesh()
    cases = [
        ("no interpolation", ControlMesh(pts, tri)),
        ("interpolating border vertex 4", ControlMesh(pts, tri, interpolating=[4])),
        ("interpolating interior vertex 8", ControlMesh(pts, tri, interpolating=[8])),
    ]
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.6))
    metrics = {}
    for ax, (title, mesh) in zip(axes, cases, strict=True):
        s = Surface(mesh, levels=args.levels)
        draw(ax, s, title)
        if mesh.interpolating:
            v = mesh.interpolating[0]
            metrics[title] = {"interpolation_error_px": float(np.abs(s.rest[v] - pts[v]).max())}
        else:
            metrics[title] = {
                "distance_vertex4_to_limit_px": float(np.linalg.norm(s.rest[4] - pts[4]))
            }
    axes[1].legend(loc="lower left", fontsize=8)
    fig.suptitle(
        "Loop limit surface (grey), control mesh with ghosts (blue), border normals (green)"
    )
    fig.tight_layout()
    _save(fig, out / "fig4_interpolation.png")

    # Figure 5: tension sweep at border vertex 4 (with a small pose so it reads as a nose).
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8))
    tensions = [0.35, 0.6, 1.0, 2.0, 5.0]
    mesh = ControlMesh(pts, tri, interpolating=[4, 8])
    s = Surface(mesh, levels=args.levels)
    pose = pts.copy()
    pose[4] += [18, 4]
    colours = plt.cm.viridis(np.linspace(0, 1, len(tensions)))
    sweep = {}
    for t, c in zip(tensions, colours, strict=True):
        y = np.asarray(s.evaluate(pose, tension=np.array([t, 1.0])))
        for loop in s.boundary_loops:
            axes[0].plot(*y[np.r_[loop, loop[:1]]].T, color=c, lw=1.3, label=f"tension {t:g}")
        sweep[str(t)] = float(np.abs(y[4] - pose[4]).max())
    axes[0].plot(*pose.T, "o", color="tab:blue", ms=3)
    axes[0].plot(*pose[4], "*", color="tab:red", ms=12)
    axes[0].set_title("tension at border vertex 4 (the 'nose tip')", fontsize=10)
    axes[0].legend(fontsize=8, loc="lower left")
    for a, c in zip([-0.6, -0.3, 0.0, 0.3, 0.6], colours, strict=True):
        y = np.asarray(s.evaluate(pose, normal=np.array([a, 0.0])))
        for loop in s.boundary_loops:
            axes[1].plot(*y[np.r_[loop, loop[:1]]].T, color=c, lw=1.3, label=f"normal {a:+.1f} rad")
    axes[1].plot(*pose[4], "*", color="tab:red", ms=12)
    axes[1].set_title("normal (tangent angle) at the same vertex", fontsize=10)
    axes[1].legend(fontsize=8, loc="lower left")
    for ax in axes:
        ax.set_aspect("equal")
        ax.invert_yaxis()
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    _save(fig, out / "fig5_tension.png")
    metrics["tension_sweep_interpolation_error_px"] = sweep
    write_json(out / "config.json", {"levels": args.levels, "tensions": tensions})
    write_json(out / "metrics.json", metrics)
    print(f"wrote {out / 'fig4_interpolation.png'} and {out / 'fig5_tension.png'}")
    return 0


def _save(fig, path):
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.png")
    fig.savefig(tmp, dpi=130)
    plt.close(fig)
    os.replace(tmp, path)


if __name__ == "__main__":
    sys.exit(main())
