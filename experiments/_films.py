"""Synthetic films with known motion for the tracking benchmark (not part of the library).

A real picture (scikit-image's bundled photographs) is deformed by a smooth, time-varying map:
frame ``t`` at pixel ``y`` shows the reference at ``psi_t(y) = y + d_t(y)``; the true position
in frame ``t`` of a reference point ``x`` is ``phi_t(x) = psi_t^{-1}(x)`` (fixed-point
iterations). On top: a moving occluder (a flat disc, in front), Gaussian noise, and a slow
brightness/contrast drift.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.ndimage import map_coordinates


@dataclasses.dataclass(frozen=True)
class FilmSpec:
    picture: str = "astronaut"
    size: int = 256
    frames: int = 40
    amplitude: float = 5.0  # px of the local deformation
    shift: float = 6.0  # px of the global translation
    occluder: float = 0.09  # radius of the disc, a fraction of the size (0: none)
    noise: float = 0.01
    drift: float = 0.15  # contrast lost by the last frame (brightness gained: a third of it)
    seed: int = 0


def picture(name: str, size: int) -> np.ndarray:
    from skimage import data
    from skimage.color import rgb2gray
    from skimage.transform import resize

    img = getattr(data, name)()
    img = img.astype(np.float64) / (255.0 if img.dtype == np.uint8 else 1.0)
    if img.ndim == 3:
        img = rgb2gray(img[:, :, :3])
    h, w = img.shape
    s = min(h, w)
    img = img[(h - s) // 2 : (h - s) // 2 + s, (w - s) // 2 : (w - s) // 2 + s]
    return np.clip(resize(img, (size, size), anti_aliasing=True), 0, 1)


def _displacement(spec: FilmSpec, t: float, xy: np.ndarray) -> np.ndarray:
    """``d_t`` at points ``xy (P, 2)``: frame pixel -> reference pixel offset."""
    rng = np.random.default_rng(spec.seed)
    phases = rng.uniform(0, 2 * np.pi, 6)
    lam = spec.size / rng.uniform(1.2, 2.0, 2)
    u = t / max(spec.frames - 1, 1)
    s = np.sin(np.pi * u) * spec.amplitude
    x, y = xy[:, 0], xy[:, 1]
    dx = s * np.sin(2 * np.pi * y / lam[0] + phases[0] + 2.0 * u) + spec.shift * (
        np.sin(np.pi * u * 1.3 + phases[2]) - np.sin(phases[2])
    )
    dy = s * np.cos(2 * np.pi * x / lam[1] + phases[1] - 1.5 * u) + spec.shift * 0.6 * (
        np.cos(np.pi * u + phases[3]) - np.cos(phases[3])
    )
    return np.stack([dx, dy], axis=1)


def true_positions(spec: FilmSpec, t: float, xy: np.ndarray) -> np.ndarray:
    """``phi_t(x)``: where reference points ``xy (P, 2)`` are in frame ``t``."""
    y = xy.copy()
    for _ in range(60):
        y = xy - _displacement(spec, t, y)
    return y


def make_film(spec: FilmSpec) -> tuple[np.ndarray, np.ndarray]:
    """``(frames (F, S, S) float in [0, 1], occluded (F, S, S) bool)``."""
    tex = picture(spec.picture, spec.size)
    n = spec.size
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float64)
    grid = np.stack([xx.ravel(), yy.ravel()], axis=1)
    rng = np.random.default_rng(spec.seed + 1)
    frames, masks = [], []
    for t in range(spec.frames):
        src = grid + _displacement(spec, t, grid)
        f = map_coordinates(tex, [src[:, 1], src[:, 0]], order=3, mode="reflect").reshape(n, n)
        u = t / max(spec.frames - 1, 1)
        occ = np.zeros((n, n), bool)
        if spec.occluder > 0 and t > 0:
            cx = n * (0.1 + 0.8 * u)
            cy = n * (0.35 + 0.25 * np.sin(2 * np.pi * u))
            occ = (xx - cx) ** 2 + (yy - cy) ** 2 < (spec.occluder * n) ** 2
            f = np.where(occ, 0.85, f)
        gain = 1.0 - spec.drift * u
        f = gain * f + spec.drift * u / 3.0
        f = f + rng.normal(0, spec.noise, f.shape)
        frames.append(np.clip(f, 0, 1))
        masks.append(occ)
    return np.stack(frames).astype(np.float32), np.stack(masks)
