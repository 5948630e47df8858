"""Experiment: how much a GIF bands, and whether still regions shimmer, per dither mode.

    python experiments/gif_banding.py [--frames 8] [--size 192]

Frames: scikit-image's astronaut (``--size`` px, shifted 2 px a frame) beside a still smooth
colour gradient (a sky) of the same size; written as PNGs, then as a GIF by diffffd's writer
(one global palette, median cut refined by k-means) with ``dither`` ``False`` (nearest colour),
``"ordered"`` (the default: Bayer 8 x 8, decorrelated channels) and ``True`` (Floyd-Steinberg).
Reported per mode, in levels of 255, against the RGB frames: the mean error, the mean error of
the frames blurred by a Gaussian of 1.5 px (what the eye sees: banding), both on the sky alone,
and the sky's mean change from frame to frame (shimmer: 0 for a still region that stays still);
the GIF's writing time. Writes ``metrics.json`` under ``experiments/results/<name>/``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import machine, results_dir, write_json  # noqa: E402


def _frames(folder: Path, n: int, size: int) -> list[Path]:
    from PIL import Image
    from skimage import data
    from skimage.transform import resize

    face = resize(data.astronaut(), (size, size), anti_aliasing=True)
    yy, xx = np.mgrid[:size, :size] / (size - 1.0)
    sky = np.stack([0.2 + 0.5 * yy, 0.4 + 0.3 * xx, 0.9 - 0.4 * yy], -1)
    files = []
    for i in range(n):
        f = np.concatenate([np.roll(face, 2 * i, axis=1), sky], axis=1)
        files.append(folder / f"frame_{i:03d}.png")
        Image.fromarray(np.rint(f * 255).astype(np.uint8)).save(files[-1])
    return files


def _measure(files: list[Path], out: Path, dither, size: int) -> dict:
    from PIL import Image, ImageSequence
    from scipy.ndimage import gaussian_filter

    from diffffd._io.film import _write_gif

    rgb = [np.asarray(Image.open(p).convert("RGB"), np.float64) for p in files]
    t0 = time.perf_counter()
    _write_gif(out, files, 12.0, dither=dither, progress=False)
    seconds = time.perf_counter() - t0
    with Image.open(out) as im:
        gif = [np.asarray(f.convert("RGB"), np.float64) for f in ImageSequence.Iterator(im)]

    def err(a, b, blur):
        if blur:
            a, b = gaussian_filter(a, (1.5, 1.5, 0)), gaussian_filter(b, (1.5, 1.5, 0))
        return float(np.abs(a - b).mean())

    pairs = list(zip(gif, rgb, strict=True))
    return {
        "mean_error": float(np.mean([err(a, b, False) for a, b in pairs])),
        "blurred_error": float(np.mean([err(a, b, True) for a, b in pairs])),
        "sky_mean_error": float(np.mean([err(a[:, size:], b[:, size:], False) for a, b in pairs])),
        "sky_blurred_error": float(
            np.mean([err(a[:, size:], b[:, size:], True) for a, b in pairs])
        ),
        "sky_frame_to_frame": float(
            np.mean(
                [
                    np.abs(p[:, size:] - q[:, size:]).mean()
                    for p, q in zip(gif[:-1], gif[1:], strict=True)
                ]
            )
        ),
        "seconds": seconds,
    }


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--size", type=int, default=192)
    p.add_argument("--name", default="gif_banding")
    args = p.parse_args(argv)
    out = results_dir(args.name)
    write_json(out / "config.json", {**vars(args), "machine": machine()})
    files = _frames(out, args.frames, args.size)
    metrics = {
        name: _measure(files, out / f"{name}.gif", dither, args.size)
        for name, dither in (("nearest", False), ("ordered", "ordered"), ("floyd", True))
    }
    write_json(out / "metrics.json", metrics)
    print(f"{'dither':9s} {'mean':>6s} {'blurred':>8s} {'sky':>6s} {'sky blurred':>12s} "
          f"{'sky shimmer':>12s} {'seconds':>8s}  (levels of 255)")  # fmt: skip
    for name, m in metrics.items():
        print(
            f"{name:9s} {m['mean_error']:6.3f} {m['blurred_error']:8.3f} "
            f"{m['sky_mean_error']:6.3f} {m['sky_blurred_error']:12.3f} "
            f"{m['sky_frame_to_frame']:12.3f} {m['seconds']:8.2f}"
        )
    return metrics


if __name__ == "__main__":
    main()
