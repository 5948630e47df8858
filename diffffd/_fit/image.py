"""Image fits: the pull warp of a target image against the source, coarse to fine
(docs/method.md §Pyramids).

A Gaussian pyramid (``skimage.transform.pyramid_gaussian``); level ``l`` has pixel coordinates
``x_l = (x + 1/2) / s - 1/2`` (``s`` = full-resolution pixels per level pixel); the same
parameters carry from level to level (and across subdivision levels with
``Pyramid.surface_levels``). With ``"lm"``/``"gn"`` (default) each level is solved on the host
(:mod:`diffffd._fit.sparse`: the Gauss-Newton normal equations assembled sparsely from the
pixels; nothing is compiled, so a fresh process fits as fast as a warm one). Otherwise
(``linear_solver="cg"``, ``"bfgs"``, optimistix solvers) each level's solve is one compiled
program per shapes, reused by
every later fit with the same shapes; with ``Pyramid.pad`` every level is padded to the finest
level's sizes (padding pixels have weight 0, padded images repeat their border), so one
program serves all levels. By default the Jacobian of the photometric term interpolates
central-difference image gradients (``image_gradient="central"``, as ITK does), which is
continuous across pixel cells; ``"bilinear"`` uses the exact derivative of the bilinear
samples.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable

import jax.numpy as jnp
import numpy as np

from diffffd._errors import FitError
from diffffd._fit.observations import _landmark_observations
from diffffd._fit.options import Pyramid, Regularisation, SolverOptions, as_weight
from diffffd._fit.problem import (
    _Problem,
    _Setup,
    cached,
    cached_latest,
    default_dtype,
    regulariser_scales,
    regulariser_terms,
)
from diffffd._fit.report import FitResult, FitWarning, tree_finite
from diffffd._fit.residuals import PENALTIES, Photometric, PixelRows, SurfaceArrays
from diffffd._fit.solve import finish, make_solver, solve
from diffffd._fit.sparse import HostImageTerm, PixelPattern, host_solve
from diffffd._fit.terms import ImageTerm, LandmarkTerm
from diffffd._surface import Surface
from diffffd._warp import pixel_rows

_GRADIENTS = ("central", "bilinear")


def _as_image(name: str, image) -> np.ndarray:
    try:
        a = np.asarray(image, dtype=np.float64)
    except (TypeError, ValueError):
        raise FitError(f"`{name}` must be a float image (H, W) or (H, W, C).") from None
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[0] < 2 or a.shape[1] < 2 or not 1 <= a.shape[2] <= 4:
        raise FitError(
            f"`{name}` must have shape (H, W) or (H, W, C) with H, W >= 2 and C <= 4; got "
            f"{np.shape(image)}."
        )
    if not np.all(np.isfinite(a)):
        raise FitError(f"`{name}` holds NaN or inf values.")
    return a


def _central(image: np.ndarray) -> np.ndarray:
    """Central-difference gradient ``(H, W, C, 2)`` (d/dx, d/dy) per pixel, one-sided at edges."""
    gy, gx = np.gradient(image, axis=(0, 1))
    return np.stack([gx, gy], axis=-1)


def _pyramid(image: np.ndarray, levels: int) -> list[np.ndarray]:
    """Gaussian pyramid, finest first, each ``(H_l, W_l, C)``."""
    if levels == 1:
        return [image]
    from skimage.transform import pyramid_gaussian

    return [
        np.asarray(p)
        for p in pyramid_gaussian(image, max_layer=levels - 1, downscale=2, channel_axis=-1)
    ]


def _level_surfaces(surface: Surface, pyramid: Pyramid, host: bool) -> list[Surface]:
    """The surface of every pyramid level, finest first (``Pyramid.surface_levels``; the
    coarser surfaces are cached on ``surface``)."""
    levels = pyramid.surface_levels
    if levels == "auto":
        if not host:
            return [surface] * pyramid.levels
        out = []
        for lv in range(pyramid.levels):
            s = _relevel(surface, max(surface.levels - lv, 0))
            out.append(surface if s.rest_folds else s)
        return out
    if levels is None:
        return [surface] * pyramid.levels
    return [_relevel(surface, int(lv)) for lv in levels][::-1]  # finest first, like the pyramid


def _relevel(surface: Surface, levels: int) -> Surface:
    if levels == surface.levels:
        return surface
    return cached(surface, ("surface_levels", levels), lambda: Surface(surface.mesh, levels=levels))


def _pad_rows(a: np.ndarray, n: int, fill=0.0) -> np.ndarray:
    if a.shape[0] == n:
        return a
    pad = np.full((n - a.shape[0], *a.shape[1:]), fill, dtype=a.dtype)
    return np.concatenate([a, pad], axis=0)


def _pad_image(a: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    h, w = a.shape[:2]
    if (h, w) == tuple(shape):
        return a
    widths = [(0, shape[0] - h), (0, shape[1] - w)] + [(0, 0)] * (a.ndim - 2)
    return np.pad(a, widths, mode="edge")


def _check_image_term(term: ImageTerm):
    src = _as_image("source", term.source)
    tgt = _as_image("target", term.target)
    if src.shape[2] != tgt.shape[2]:
        raise FitError(
            f"`source` and `target` must have the same channels; got {src.shape[2]} and "
            f"{tgt.shape[2]}."
        )
    if term.image_gradient not in _GRADIENTS:
        raise FitError(
            f"`image_gradient` must be one of {_GRADIENTS}; got {term.image_gradient!r}."
        )
    if term.penalty not in PENALTIES:
        raise FitError(f"`penalty` must be one of {PENALTIES}; got {term.penalty!r}.")
    if isinstance(term.penalty_scale, str) and term.penalty_scale == "auto":
        scale = "auto"
    else:
        scale = as_weight("penalty_scale", term.penalty_scale)
        if scale <= 0:
            raise FitError(
                f"`penalty_scale` must be positive or 'auto'; got {term.penalty_scale!r}."
            )
    alphas = []
    for name, a, ref in (
        ("source_alpha", term.source_alpha, src),
        ("target_alpha", term.target_alpha, tgt),
        ("pixel_weights", term.pixel_weights, src),
    ):
        if a is None:
            alphas.append(None)
            continue
        a = _as_image(name, a)
        if a.shape != (*ref.shape[:2], 1):
            raise FitError(f"`{name}` must have shape {ref.shape[:2]}; got {np.shape(a)}.")
        if name == "pixel_weights" and np.any(a < 0):
            raise FitError("`pixel_weights` must be non-negative.")
        alphas.append(a)
    return src, tgt, alphas, scale


class _PixelRowsHost:
    """:func:`diffffd._warp.pixel_rows` of one level, kept as NumPy arrays (the host solvers
    use them directly; the compiled path pads them), and their sparse pattern for the host
    solver (:class:`diffffd._fit.sparse.PixelPattern`, built once: the rows of the latest image
    shape are cached per surface and pyramid level)."""

    def __init__(self, pixels, vertices, weights):
        self.pixels, self.vertices, self.weights = pixels, vertices, weights
        self._pattern = None

    @property
    def n_pixels(self) -> int:
        return int(self.pixels.size)

    def pattern(self, n_vertices: int) -> PixelPattern:
        if self._pattern is None:
            self._pattern = PixelPattern(self.vertices, self.weights, n_vertices)
        return self._pattern


def _coverage_warning(surface: Surface, warp: _PixelRowsHost, shape) -> str | None:
    """A warning when less than half of the rest surface lies over the source image."""
    rest = np.asarray(surface.rest)
    x = rest[surface.triangles]
    e1, e2 = x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]
    area = float(np.sum(0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])))
    if area <= 0 or warp.n_pixels >= 0.5 * area:
        return None
    lo, hi = rest.min(axis=0), rest.max(axis=0)
    return (
        f"only {warp.n_pixels} source pixels lie inside the rest surface, which covers "
        f"{area:.0f} px^2 (x {lo[0]:.0f}..{hi[0]:.0f}, y {lo[1]:.0f}..{hi[1]:.0f}) against a "
        f"{shape[1]}x{shape[0]} source image: most of the mesh is off the image. The mesh must "
        "be in the source image's pixel coordinates ((0, 0) the centre of the top-left pixel)."
    )


def _host_level(
    setup, lv, warp, src_vals, T_l, scale_tgt, pix_w, central, term, penalty_scale, w_photo,
    w_mask, sa_pyr, ta_pyr, landmarks, lm_weights, reg, options, y, max_steps, where,
):  # fmt: skip
    """One pyramid level on the host (:func:`diffffd._fit.sparse.host_image_solve`)."""
    surf = setup.surface
    pix = np.asarray(warp.pixels)
    V, Wb = np.asarray(warp.vertices), np.asarray(warp.weights, np.float64)
    images, scales = [], regulariser_scales(surf, reg)
    if w_photo > 0:
        images.append(
            (
                HostImageTerm(
                    "photometric",
                    V,
                    Wb,
                    src_vals,
                    T_l,
                    scale_tgt,
                    pix_w,
                    _central(T_l) if central else None,
                    term.penalty,
                    penalty_scale,
                    warp.pattern(surf.n_vertices),
                ),  # fmt: skip
                float(np.sqrt(w_photo / (pix.size * T_l.shape[2]))),
            )
        )
    if ta_pyr is not None and sa_pyr is not None and w_mask > 0:
        ta = ta_pyr[lv]
        images.append(
            (
                HostImageTerm(
                    "mask",
                    V,
                    Wb,
                    sa_pyr[lv].reshape(-1, 1)[pix],
                    ta,
                    scale_tgt,
                    np.ones(pix.size),
                    _central(ta) if central else None,
                    "l2",
                    0.05,
                    warp.pattern(surf.n_vertices),
                ),  # fmt: skip
                float(np.sqrt(w_mask / pix.size)),
            )
        )
    lms = []
    for i, (lt, w) in enumerate(zip(landmarks, lm_weights, strict=True)):
        if w > 0:
            key = "landmarks" if i == 0 else f"landmarks_{i}"
            obs = _landmark_observations(surf, lt.source_points, lt.target_points, lt.weights, key)
            lms.append((obs, key))
            scales[key] = float(np.sqrt(w / obs.count))
    if not images and not lms:
        raise FitError("every term has weight 0; nothing to fit.")
    rtol = 1e-4 if options.rtol is None else options.rtol
    atol = 1e-3 if options.atol is None else options.atol
    solved = host_solve(
        setup, images, lms, reg, scales, y0=y, method=options.method, max_steps=max_steps,
        rtol=rtol, atol=atol * 2.0**lv,
    )  # fmt: skip
    out = finish(setup, solved, [], where=where, max_steps=max_steps, solver=options.name)
    return out, solved[0]


def _level_record(level: int, source, pixels, out) -> dict:
    """One pyramid level's entry of ``FitResult.history``."""
    return {
        "stage": f"level {level}",
        "shape": source.shape[:2],
        "pixels": int(pixels.size),
        "steps": int(out.steps),
        "cost": out.cost,
        "message": out.message,
        "success": out.success,
    }


def fit_images(
    setup: _Setup,
    term: ImageTerm,
    landmarks: list[LandmarkTerm],
    reg: Regularisation,
    pyramid: Pyramid,
    options: SolverOptions,
    *,
    progress: bool | Callable[[int, int, str], None] = True,
) -> FitResult:
    """Coarse-to-fine image fit of ``term`` (plus optional landmark terms).

    ``progress``: a tqdm bar over the levels (``True``), none (``False``), or a function
    ``progress(done, levels, message)`` called as each level starts and as it ends (``done``
    the levels finished); an exception it raises stops the fit.
    """
    from tqdm.auto import tqdm

    surface = setup.surface
    levels = pyramid.levels
    # a host step that keeps its matrix costs one pass over the pixels: more, cheaper steps
    max_steps = (100 if options.on_host else 30) if options.max_steps is None else options.max_steps
    src, tgt, (sa, ta, pw), penalty_scale = _check_image_term(term)
    if min(src.shape[0], src.shape[1], tgt.shape[0], tgt.shape[1]) < 2**levels:
        raise FitError(f"images are too small for {levels} pyramid levels.")
    w_photo = as_weight("photometric", term.weight)
    w_mask = as_weight("mask", term.mask)
    lm_weights = [as_weight("landmark_weight", t.weight) for t in landmarks]
    surfaces = _level_surfaces(surface, pyramid, options.on_host)
    for s in surfaces:
        s.check_rest("fit_image")  # the pull warp textures from the rest pose
    pad = pyramid.pad and all(s is surface for s in surfaces)
    src_pyr, tgt_pyr = _pyramid(src, levels), _pyramid(tgt, levels)
    sa_pyr = _pyramid(sa, levels) if sa is not None else None
    ta_pyr = _pyramid(ta, levels) if ta is not None else None
    pw_pyr = _pyramid(pw, levels) if pw is not None else None
    dtype = default_dtype()
    central = term.image_gradient == "central"

    # Pixel rows of every level first (host), so padding knows the finest sizes.
    warps = []
    warns = []
    for lv in range(levels):
        surf, S_l = surfaces[lv], src_pyr[lv]
        scale_src = np.array([src.shape[1] / S_l.shape[1], src.shape[0] / S_l.shape[0]])
        rest_l = (np.asarray(surf.rest) + 0.5) / scale_src - 0.5
        warp = cached_latest(
            surf,
            f"pixel_rows {lv}",
            (src.shape[:2], S_l.shape[:2]),
            lambda: _PixelRowsHost(*pixel_rows(rest_l, surf.triangles, S_l.shape)),  # noqa: B023
        )
        if warp.n_pixels == 0:
            raise FitError(
                "the rest surface covers no pixel centre of the source image; the mesh must lie "
                "on the image (pixel coordinates, (0, 0) the centre of the top-left pixel)."
            )
        if lv == 0:
            msg = _coverage_warning(surf, warp, src.shape)
            if msg is not None:
                warns.append(msg)
                warnings.warn(msg, FitWarning, stacklevel=3)
        warps.append(warp)
    n_rows = warps[0].n_pixels if pad else None
    tgt_shape = tgt.shape[:2]

    def padded_rows(a, fill=0.0):
        return a if n_rows is None else _pad_rows(a, n_rows, fill)

    def padded_image(a):
        return a if not pad else _pad_image(a, tgt_shape)

    host = options.on_host
    if penalty_scale == "auto" and not host:
        raise FitError(
            "`penalty_scale='auto'` is estimated by the host solver: use solver 'lm' or 'gn' "
            "(without linear_solver='cg'), or give a number."
        )
    y = setup.y0_host() if host else setup.y0(dtype=dtype)
    history = []
    out = None
    report = progress if callable(progress) else None
    bar = tqdm(
        range(levels - 1, -1, -1),
        desc="fit_image",
        unit="level",
        disable=report is not None or not progress,
    )
    for lv in bar:
        surf, warp = surfaces[lv], warps[lv]
        S_l, T_l = src_pyr[lv], tgt_pyr[lv]
        shape = f"{S_l.shape[1]}x{S_l.shape[0]}"
        where = f"level {levels - lv} of {levels} ({shape} px)"
        bar.set_postfix_str(shape)
        if report is not None:
            if out is not None:  # the level before has ended
                report(levels - 1 - lv, levels, out.message)
            report(levels - 1 - lv, levels, f"{where}: solving")
        scale_tgt = np.array([tgt.shape[1] / T_l.shape[1], tgt.shape[0] / T_l.shape[0]])
        pix = np.asarray(warp.pixels)
        src_vals = S_l.reshape(-1, S_l.shape[2])[pix]
        pix_w = np.ones(pix.size) if sa_pyr is None else sa_pyr[lv].reshape(-1)[pix]
        if pw_pyr is not None:
            pix_w = pix_w * np.sqrt(np.maximum(pw_pyr[lv].reshape(-1)[pix], 0.0))
        lsetup = setup if surf is surface else setup.relevel(surf)
        if host:
            out, y = _host_level(
                lsetup,
                lv,
                warp,
                src_vals,
                T_l,
                scale_tgt,
                pix_w,
                central,
                term,
                penalty_scale,
                w_photo,
                w_mask,
                sa_pyr,
                ta_pyr,
                landmarks,
                lm_weights,
                reg,
                options,
                y,
                max_steps,
                where,
            )
            history.append(_level_record(lv, S_l, pix, out))
            if not tree_finite(y):
                break
            continue
        extent = jnp.asarray([T_l.shape[1], T_l.shape[0]], dtype) if pad else None
        rows = PixelRows(
            jnp.asarray(padded_rows(np.asarray(warp.vertices)), jnp.int32),
            jnp.asarray(padded_rows(np.asarray(warp.weights), 1.0 / 3.0), dtype),
        )
        terms, scales = regulariser_terms(surf, reg, dtype)
        if w_photo > 0:
            terms["photometric"] = Photometric(
                rows,
                jnp.asarray(padded_rows(src_vals), dtype),
                jnp.asarray(padded_image(T_l), dtype),
                jnp.asarray(scale_tgt, dtype),
                jnp.asarray(padded_rows(pix_w), dtype),
                jnp.asarray(padded_image(_central(T_l)), dtype) if central else None,
                extent,
                term.penalty,
                jnp.asarray(penalty_scale, dtype),
            )
            scales["photometric"] = np.sqrt(w_photo / (pix.size * S_l.shape[2]))
        if ta_pyr is not None and sa_pyr is not None and w_mask > 0:
            terms["mask"] = Photometric(
                rows,
                jnp.asarray(padded_rows(sa_pyr[lv].reshape(-1, 1)[pix]), dtype),
                jnp.asarray(padded_image(ta_pyr[lv]), dtype),
                jnp.asarray(scale_tgt, dtype),
                jnp.asarray(padded_rows(np.ones(pix.size)), dtype),
                jnp.asarray(padded_image(_central(ta_pyr[lv])), dtype) if central else None,
                extent,
            )
            scales["mask"] = np.sqrt(w_mask / pix.size)
        for i, (lt, w) in enumerate(zip(landmarks, lm_weights, strict=True)):
            if w > 0:
                key = "landmarks" if i == 0 else f"landmarks_{i}"
                obs = _landmark_observations(
                    surf, lt.source_points, lt.target_points, lt.weights, key
                )
                terms[key] = obs.term(dtype)
                scales[key] = np.sqrt(w / obs.count)
        if not terms:
            raise FitError("every term has weight 0; nothing to fit.")
        arrays = cached(
            surf, ("arrays", dtype), lambda s=surf: SurfaceArrays.from_surface(s, dtype)
        )
        problem = _Problem(
            lsetup.pose_map(dtype),
            arrays,
            terms,
            {k: jnp.asarray(v, dtype) for k, v in scales.items()},
        )
        opt = make_solver(options, rtol=1e-4, atol=1e-3, cg_steps=10, dtype=dtype)
        solved = solve(opt, y, problem, max_steps)
        y = solved[0]
        out = finish(lsetup, solved, [], where=where, max_steps=max_steps, solver=options.name)
        history.append(_level_record(lv, S_l, pix, out))
        if not tree_finite(y):
            break
    bar.close()
    if report is not None:
        report(len(history), levels, out.message)
    return dataclasses.replace(
        out,
        history=tuple(history),
        warnings=tuple(warns),
        surface=surface,
        source_shape=tuple(src.shape[:2]),
        target_shape=tuple(tgt.shape[:2]),
    )
