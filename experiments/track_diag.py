"""Tracks only (no peers, no keys): diffffd.track on bench_track films with TrackSettings
overrides; worst / mean frame error, textured / other pixels' worst frame.

    python experiments/track_diag.py --pictures camera --seeds 1 --set smoothness=1e-5
"""

from __future__ import annotations

import argparse
import ast
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import jittered_grid_mesh  # noqa: E402
from _films import FilmSpec, make_film, true_positions  # noqa: E402
from bench_track import _pixels, _textured, _track_positions  # noqa: E402


def _map(reference, result, e, xy, t, spec, verts, w, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    q = _track_positions(result, verts, w)[t]
    d = q - true_positions(spec, t, xy)
    fig, ax = plt.subplots(1, 3, figsize=(15, 5))
    ax[0].imshow(reference, cmap="gray")
    p = result.points[0]
    ax[0].triplot(p[:, 0], p[:, 1], result.surface.mesh.triangles, lw=0.3)
    ij = xy.astype(int)
    for k in range(2):
        im = np.full(reference.shape, np.nan)
        im[ij[:, 1], ij[:, 0]] = d[:, k]
        h = ax[k + 1].imshow(im, cmap="RdBu", vmin=-2, vmax=2)
        ax[k + 1].set_title(f"{'xy'[k]} error, frame {t}")
        plt.colorbar(h, ax=ax[k + 1])
    fig.savefig(path, dpi=60)


def main(argv=None) -> dict:
    import diffffd

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--pictures", nargs="+", default=["camera"])
    p.add_argument("--seeds", type=int, nargs="+")
    p.add_argument("--set", nargs="*", default=[], help="TrackSettings field=value")
    p.add_argument("--per-frame", action="store_true")
    p.add_argument("--map", nargs=2, metavar=("FRAME", "PNG"), help="error map of a frame")
    args = p.parse_args(argv)
    seeds = args.seeds if args.seeds is not None else list(range(len(args.pictures)))
    kw = {}
    for s in args.set:
        k, v = s.split("=", 1)
        kw[k] = ast.literal_eval(v)
    settings = diffffd.TrackSettings(**kw)
    out = {}
    for name, seed in zip(args.pictures, seeds, strict=True):
        spec = FilmSpec(picture=name, size=256, frames=args.frames, seed=seed)
        frames, _ = make_film(spec)
        pts, tri = jittered_grid_mesh(144, size=256 - 32, seed=seed)
        surface = diffffd.Surface(diffffd.ControlMesh(pts + 16, tri), levels=2)
        _, verts, w, xy = _pixels(surface, (256, 256))
        t0 = time.perf_counter()
        result = diffffd.track(surface, frames, settings=settings, progress=False)
        secs = (time.perf_counter() - t0) / (spec.frames - 1)
        tex = _textured(frames[0], xy)
        e = [np.linalg.norm(q - true_positions(spec, t, xy), axis=1)
             for t, q in enumerate(_track_positions(result, verts, w))]  # fmt: skip
        m = np.array([v.mean() for v in e])
        et = np.array([v[tex].mean() for v in e])
        ef = np.array([v[~tex].mean() for v in e])
        out[name] = dict(worst=m.max(), at=int(m.argmax()), mean=m.mean(), tex=et.max(),
                         flat=ef.max(), secs=secs, failed=result.failed)  # fmt: skip
        print(
            f"{name} seed {seed} {kw}: worst {m.max():.3f} (frame {m.argmax()}) mean "
            f"{m.mean():.3f} textured {et.max():.3f} other {ef.max():.3f} "
            f"{secs:.3f} s/frame failed {result.failed}",
            flush=True,
        )
        if args.map:
            _map(frames[0], result, e, xy, int(args.map[0]), spec, verts, w, args.map[1])
        if args.per_frame:
            print(" ".join(f"{v:.2f}" for v in m))
    return out


if __name__ == "__main__":
    main()
