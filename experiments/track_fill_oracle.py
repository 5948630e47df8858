"""How well can a smooth continuation of the textured parts place the rest of a film's mesh?

An oracle bound for diffffd.track on the bench_track films: for frame t, the control points
are fitted by least squares to the true positions of every object pixel (the best pose the
mesh can take, "oracle"); the points the reference's texture holds (the track's own texture
confidence, c >= 1/2, diffffd/_track/hold.py) keep it, and the others are replaced by a
continuation of their displacement from the held ones, minimising one of

- ``harmonic``: the membrane energy of the control graph (what the track's hold uses);
- ``bending``: ``||L u||^2`` with the fits' affine-precise Laplacian (the fits' smoothness);
- ``biharmonic``: ``||K u||^2`` with the control graph's Laplacian ``K``.

The mean end-point error over the mesh's pixels (bench_track's measure; also over the pixels
without texture) is what such a regulariser gives where the data say nothing, with the
textured parts exact. No image is registered: this measures the films' motion against the
priors, not the tracker.

    python experiments/track_fill_oracle.py --pictures camera --seeds 1 --frames-at 9 15 21 27
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import jittered_grid_mesh, machine, results_dir, write_json  # noqa: E402
from _films import FilmSpec, make_film, true_positions  # noqa: E402
from bench_track import _pixels, _textured  # noqa: E402


def _continuation(Q: sp.spmatrix, u: np.ndarray, held: np.ndarray) -> np.ndarray:
    """``u`` (flattened ``(2n,)``) with the unheld entries minimising ``u^T Q u``."""
    f = ~held
    Qff = (Q[f][:, f] + 1e-9 * sp.identity(int(f.sum()))).tocsc()
    out = u.copy()
    out[f] = spla.spsolve(Qff, -(Q[f][:, held] @ u[held]))
    return out


def run_film(spec: FilmSpec, args) -> dict:
    import diffffd
    from diffffd._fit.linear_maps import laplacian_matrix
    from diffffd._fit.sparse import point_map
    from diffffd._track.core import _Warp
    from diffffd._track.hold import _dirichlet_matrix

    frames, _ = make_film(spec)
    n = spec.size
    pts, tri = jittered_grid_mesh(args.points, size=n - 2 * args.margin, seed=spec.seed)
    mesh = diffffd.ControlMesh(pts + args.margin, tri)
    surface = diffffd.Surface(mesh, levels=args.levels)
    _, verts, w, xy = _pixels(surface, (n, n))
    M = point_map(surface, np.asarray(mesh.tension, float), np.asarray(mesh.normal, float))
    P = xy.shape[0]
    rows = sp.csr_matrix(
        (w.ravel(), (np.repeat(np.arange(P), 3), verts.ravel())), shape=(P, surface.n_vertices)
    )
    A = (sp.kron(rows, sp.identity(2), format="csr") @ M).tocsr()  # (2P, 2n): pose -> pixels
    solve = spla.factorized((A.T @ A).tocsc())
    warp = _Warp(surface, frames[0].astype(np.float64)[:, :, None], diffffd.TrackSettings())
    held = np.repeat(warp.control_confidence >= 0.5, 2)
    L = laplacian_matrix(mesh.triangles, mesh.n_points, mesh.points)
    L2 = sp.kron(L, sp.identity(2), format="csr")
    K2 = sp.kron(_dirichlet_matrix(np.asarray(tri), mesh.n_points), sp.identity(2), format="csr")
    priors = {"harmonic": K2, "bending": (L2.T @ L2).tocsr(), "biharmonic": (K2.T @ K2).tocsr()}
    flat = ~_textured(frames[0], xy)
    x0 = np.asarray(mesh.points, np.float64).reshape(-1)
    out = {"held": int(held.sum() // 2), "control_points": mesh.n_points, "frames": {}}
    for t in args.frames_at:
        truth = true_positions(spec, t, xy)
        oracle = solve(A.T @ truth.reshape(-1))
        row = {}
        for name, x in [("oracle", oracle)] + [
            (k, x0 + _continuation(Q, oracle - x0, held)) for k, Q in priors.items()
        ]:
            e = np.linalg.norm((A @ x).reshape(-1, 2) - truth, axis=1)
            row[name] = {"mean": float(e.mean()), "flat": float(e[flat].mean())}
        out["frames"][str(t)] = row
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--pictures", nargs="+", default=["astronaut", "camera", "coffee"])
    p.add_argument("--seeds", type=int, nargs="+", help="film seeds (default: 0, 1, 2, ...)")
    p.add_argument("--frames-at", type=int, nargs="+", default=[9, 15, 21, 27, 33])
    p.add_argument("--points", type=int, default=144)
    p.add_argument("--levels", type=int, default=2)
    p.add_argument("--margin", type=int, default=16)
    args = p.parse_args(argv)
    seeds = args.seeds if args.seeds is not None else list(range(len(args.pictures)))
    if len(seeds) != len(args.pictures):
        p.error(f"--seeds has {len(seeds)} values for {len(args.pictures)} --pictures")
    out_dir = results_dir("track_fill_oracle")
    write_json(out_dir / "config.json", {**vars(args), "machine": machine()})
    films = {}
    for i, name in enumerate(args.pictures):
        spec = FilmSpec(picture=name, size=args.size, frames=args.frames, seed=seeds[i])
        films[name] = run_film(spec, args)
        write_json(out_dir / "metrics.json", {"films": films})
    print("| film | frame | held points | oracle | harmonic | bending | biharmonic |")
    print("|---|---|---|---|---|---|---|")
    for name, film in films.items():
        for t, row in film["frames"].items():
            cells = " | ".join(
                f"{row[k]['mean']:.3f} ({row[k]['flat']:.2f})"
                for k in ("oracle", "harmonic", "bending", "biharmonic")
            )
            print(f"| {name} | {t} | {film['held']} of {film['control_points']} | {cells} |")
    return films


if __name__ == "__main__":
    main()
