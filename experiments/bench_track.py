"""Tracking films with known motion: diffffd.track against OpenCV DeepFlow and DIS (run from
the reference to each frame) and chained per-frame fit_image.

Each film (experiments/_films.py) is a real picture under a smooth time-varying deformation
with a moving occluder, noise and a brightness/contrast drift. For every frame the error is
the mean end-point error (px) over the reference's pixels inside the mesh of where each
method puts them against where they truly are (occluded pixels included); per method and
film: the worst frame, the mean over frames, the time per frame; for diffffd also the
keys ``--keys auto`` keeps at the 0.25 px tolerance and the largest playback error.

    python experiments/bench_track.py --frames 40 --pictures astronaut camera coffee
    python experiments/bench_track.py --frames 40 --no-chained --without-hold  # hold vs none

Films are seeded by their place in ``--pictures`` (camera alone is another film than camera
second); ``--seeds`` names the seeds instead, so one film of the 3-film run can be rerun alone:
``--pictures coffee --seeds 2`` is the coffee film of the first command.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import jittered_grid_mesh, machine, results_dir, write_json  # noqa: E402
from _films import FilmSpec, make_film, true_positions  # noqa: E402


def _pixels(surface, shape):
    from diffffd._warp import pixel_rows

    pix, verts, w = pixel_rows(np.asarray(surface.rest), surface.triangles, shape)
    xy = np.stack([pix % shape[1], pix // shape[1]], 1).astype(np.float64)
    return pix, verts, w, xy


def _pose_positions(result_limit, pose, verts, w):
    fin = result_limit(*pose)
    return np.einsum("pk,pkd->pd", w, fin[verts])


def _track_positions(result, verts, w):
    return [
        _pose_positions(result.limit, (result.points[t], result.tension[t], result.normal[t]),
                        verts, w)
        for t in range(result.n_frames)
    ]  # fmt: skip


def _textured(reference, xy, factor=4.0):
    """``(P,)`` bool: reference pixels with texture in every direction, the smaller eigenvalue
    of the structure tensor (Sobel gradient, 3 px window) above ``factor`` times what the
    reference's noise alone gives (the median over a noise image of its level)."""
    from scipy import ndimage

    from diffffd._track.hold import noise_level

    def lmin(img):
        gx, gy = ndimage.sobel(img, 1) / 8, ndimage.sobel(img, 0) / 8
        jxx, jyy, jxy = (ndimage.gaussian_filter(a, 3.0) for a in (gx * gx, gy * gy, gx * gy))
        half = (jxx + jyy) / 2
        return half - np.sqrt(np.maximum(half**2 - (jxx * jyy - jxy**2), 0))

    ref = np.asarray(reference, np.float64)
    sigma = noise_level(ref[:, :, None])
    floor = float(np.median(lmin(np.random.default_rng(0).normal(0, sigma, ref.shape))))
    ij = xy.astype(int)
    return lmin(ref)[ij[:, 1], ij[:, 0]] > factor * floor


def _split(spec, positions, xy, textured):
    """Worst frame of the mean error over the textured pixels and over the others."""
    e = [np.linalg.norm(q - true_positions(spec, t, xy), axis=1) for t, q in enumerate(positions)]
    return {"textured_worst": max(float(v[textured].mean()) for v in e),
            "flat_worst": max(float(v[~textured].mean()) for v in e)}  # fmt: skip


def _errors(spec, positions, xy, occluded_ref):
    """Per-frame mean EPE over all pixels, and over the pixels occluded in that frame."""
    out, occ = [], []
    for t, q in enumerate(positions):
        truth = true_positions(spec, t, xy)
        e = np.linalg.norm(q - truth, axis=1)
        out.append(float(e.mean()))
        m = occluded_ref[t]
        occ.append(float(e[m].mean()) if m.any() else float("nan"))
    return np.array(out), np.array(occ)


def _flow_method(name, frames, xy):
    import cv2

    cv2.setNumThreads(1)
    if name == "deepflow":
        make = cv2.optflow.createOptFlow_DeepFlow
    else:

        def make():
            o = cv2.DISOpticalFlow_create(cv2.DISOpticalFlow_PRESET_MEDIUM)
            o.setFinestScale(0)
            return o

    flow = make()
    u8 = [(np.clip(f, 0, 1) * 255).round().astype(np.uint8) for f in frames]
    ij = xy.astype(int)
    positions, secs = [xy.copy()], []
    for t in range(1, len(frames)):
        t0 = time.perf_counter()
        fl = flow.calc(u8[0], u8[t], None)
        secs.append(time.perf_counter() - t0)
        positions.append(xy + fl[ij[:, 1], ij[:, 0]])
    return positions, float(np.median(secs)), float(np.mean(secs))


def _chained(surface, frames, verts, w, limit):
    import diffffd

    ref = frames[0]
    pose = (np.asarray(surface.mesh.points), surface.mesh.tension, surface.mesh.normal)
    positions = [_pose_positions(limit, pose, verts, w)]
    secs = []
    for t in range(1, len(frames)):
        t0 = time.perf_counter()
        r = diffffd.fit_image(surface, ref, frames[t], points0=pose[0], progress=False)
        secs.append(time.perf_counter() - t0)
        pose = (r.points, r.tension, r.normal)
        positions.append(_pose_positions(limit, pose, verts, w))
    return positions, float(np.median(secs)), float(np.mean(secs))


def run_film(spec: FilmSpec, args) -> dict:
    import diffffd

    frames, occluded = make_film(spec)
    n = spec.size
    pts, tri = jittered_grid_mesh(args.points, size=n - 2 * args.margin, seed=spec.seed)
    mesh = diffffd.ControlMesh(pts + args.margin, tri)
    surface = diffffd.Surface(mesh, levels=args.levels)
    pix, verts, w, xy = _pixels(surface, (n, n))
    # Which reference pixels are hidden in frame t: their true position falls in the disc.
    occ_ref = []
    for t in range(spec.frames):
        q = np.rint(true_positions(spec, t, xy)).astype(int).clip(0, n - 1)
        occ_ref.append(occluded[t][q[:, 1], q[:, 0]])
    out = {"spec": spec.__dict__, "pixels": int(pix.size), "control_points": mesh.n_points}

    settings = diffffd.TrackSettings()
    t0 = time.perf_counter()
    result = diffffd.track(surface, frames, settings=settings, progress=False)
    total = time.perf_counter() - t0
    tracked = _track_positions(result, verts, w)
    err, occ = _errors(spec, tracked, xy, occ_ref)
    textured = _textured(frames[0], xy)
    out["textured_fraction"] = float(textured.mean())
    if args.without_hold:  # the track as it was before the hold, same run (warm caches)
        loose = diffffd.TrackSettings(hold=False)
        t0 = time.perf_counter()
        other = diffffd.track(surface, frames, settings=loose, progress=False)
        secs = (time.perf_counter() - t0) / (spec.frames - 1)
        e2, o2 = _errors(spec, _track_positions(other, verts, w), xy, occ_ref)
        out["diffffd_without_hold"] = {
            "per_frame": e2.tolist(), "occluded": o2.tolist(), "worst": float(e2.max()),
            "mean": float(e2.mean()), "seconds_per_frame": secs, "failed": list(other.failed),
        }  # fmt: skip
    t0 = time.perf_counter()
    chosen = result.keys(keys="auto", tolerance=args.tolerance)
    keys, key_err = chosen.frames, chosen.errors
    key_secs = time.perf_counter() - t0
    out["diffffd"] = {
        "per_frame": err.tolist(),
        "occluded": occ.tolist(),
        "worst": float(err.max()),
        "mean": float(err.mean()),
        "seconds_per_frame": total / (spec.frames - 1),
        "failed": list(result.failed),
        "confidence_min": float(result.confidence.min()),
        "keys": keys.tolist(),
        "keys_kept": int(keys.size),
        "key_fraction": keys.size / spec.frames,
        "max_key_error": float(key_err.max()),
        "key_seconds": key_secs,
        **_split(spec, tracked, xy, textured),
    }
    methods = [("deepflow", None), ("dis", None)]
    if not args.no_chained:
        methods.append(("chained_fit_image", None))
    for name, _ in methods:
        if name == "chained_fit_image":
            pos, med, mean = _chained(surface, frames, verts, w, result.limit)
        else:
            pos, med, mean = _flow_method(name, frames, xy)
        err, occ = _errors(spec, pos, xy, occ_ref)
        out[name] = {
            "per_frame": err.tolist(),
            "occluded": occ.tolist(),
            "worst": float(err.max()),
            "mean": float(err.mean()),
            "seconds_per_frame": mean,
            "median_seconds": med,
            **_split(spec, pos, xy, textured),
        }
    return out


def _figure(films: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(films), figsize=(4.2 * len(films), 3.2), squeeze=False)
    for ax, (name, film) in zip(axes[0], films.items(), strict=True):
        for method, style in (("diffffd", "-"), ("diffffd_without_hold", "-"),
                              ("deepflow", "--"), ("dis", ":"),
                              ("chained_fit_image", "-.")):  # fmt: skip
            if method in film:
                ax.plot(film[method]["per_frame"], style, label=method)
        ax.set_title(name)
        ax.set_xlabel("frame")
        ax.set_ylabel("mean end-point error (px)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--pictures", nargs="+", default=["astronaut", "camera", "coffee"])
    p.add_argument("--points", type=int, default=144, help="control points of the grid mesh")
    p.add_argument("--levels", type=int, default=2, help="subdivision levels")
    p.add_argument("--margin", type=int, default=16, help="mesh margin inside the frame (px)")
    p.add_argument("--tolerance", type=float, default=0.25, help="key tolerance (px)")
    p.add_argument("--seeds", type=int, nargs="+", help="film seeds (default: 0, 1, 2, ...)")
    p.add_argument("--no-chained", action="store_true", help="skip chained fit_image")
    p.add_argument("--without-hold", action="store_true",
                   help="also track with TrackSettings(hold=False)")  # fmt: skip
    args = p.parse_args(argv)
    seeds = args.seeds if args.seeds is not None else list(range(len(args.pictures)))
    if len(seeds) != len(args.pictures):
        p.error(f"--seeds has {len(seeds)} values for {len(args.pictures)} --pictures")
    out_dir = results_dir("bench_track")
    write_json(out_dir / "config.json", {**vars(args), "machine": machine()})
    films = {}
    for i, name in enumerate(args.pictures):
        spec = FilmSpec(picture=name, size=args.size, frames=args.frames, seed=seeds[i])
        films[name] = run_film(spec, args)
        write_json(out_dir / "metrics.json", {"films": films})
    rows = ["| film | method | worst frame (px) | mean (px) | s/frame | vs DeepFlow time |",
            "|---|---|---|---|---|---|"]  # fmt: skip
    for name, film in films.items():
        base = film["deepflow"]["seconds_per_frame"]
        for method in ("diffffd", "diffffd_without_hold", "deepflow", "dis", "chained_fit_image"):
            if method in film:
                m = film[method]
                rows.append(
                    f"| {name} | {method} | {m['worst']:.3f} | {m['mean']:.3f} | "
                    f"{m['seconds_per_frame']:.3f} | {m['seconds_per_frame'] / base:.2f}x |"
                )
        d, df = film["diffffd"], film["deepflow"]
        rows.append(
            f"| {name} | textured pixels ({film['textured_fraction']:.2f}) / the others, "
            f"worst frame | diffffd {d['textured_worst']:.3f} / {d['flat_worst']:.3f} | "
            f"DeepFlow {df['textured_worst']:.3f} / {df['flat_worst']:.3f} | | |"
        )
        rows.append(
            f"| {name} | keys auto | {d['keys_kept']} of {args.frames} "
            f"({d['key_fraction']:.2f}) | max playback error {d['max_key_error']:.3f} px | "
            f"failed {d['failed']} | |"
        )
    print("\n".join(rows))
    _figure(films, out_dir / "error_over_time.png")
    write_json(out_dir / "metrics.json", {"films": films, "table": rows})
    return films


if __name__ == "__main__":
    main()
