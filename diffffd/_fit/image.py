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

:func:`fit_pyramid` builds one :class:`LevelData` per pyramid level (the pixel rows, the
photometric and silhouette comparisons as :class:`LevelImage`, the level's setup) and one
:class:`ImageSettings` for the whole fit; :func:`_host_level` and :func:`_compiled_level` solve
a level from those two records.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable

import numpy as np

from diffffd._errors import FitError
from diffffd._fit.linear_maps import PENALTIES
from diffffd._fit.observations import _landmark_observations
from diffffd._fit.options import Pyramid, Regularisation, SolverOptions, as_weight
from diffffd._fit.problem import (
    _Setup,
    cached,
    cached_latest,
    default_dtype,
    regulariser_scales,
)
from diffffd._fit.report import FitResult, FitWarning, Stage, finish, tree_finite
from diffffd._fit.sparse import HostImageTerm, HostOptions, Penalty, PixelPattern, host_solve
from diffffd._fit.terms import ImageTerm, LandmarkTerm
from diffffd._lazy import lazy
from diffffd._locate import pixel_rows
from diffffd._surface import Surface

# Imported on first use: host solves (the default) need no JAX; the compiled levels import the
# residual modules and solvers in :func:`_compiled_level`.
jnp = lazy("jax.numpy")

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


@dataclasses.dataclass(frozen=True, eq=False)
class ImageSettings:
    """What every pyramid level of one image fit shares, resolved once from the
    :class:`~diffffd._fit.terms.ImageTerm`, the landmark terms and the options (:func:`_settings`).

    Attributes:
        penalty: the photometric penalty (:class:`~diffffd._fit.sparse.Penalty`; its scale
            ``"auto"`` on the host only).
        photometric: weight of the photometric term.
        mask: weight of the silhouette term (used with both alpha images).
        central: whether the Jacobian samples central-difference gradients
            (``image_gradient="central"``).
        landmarks: ``((LandmarkTerm, weight), ...)``.
        reg: the regularisers.
        options: the solver options.
        max_steps: the step limit of each level.
    """

    penalty: Penalty
    photometric: float
    mask: float
    central: bool
    landmarks: tuple
    reg: Regularisation
    options: SolverOptions
    max_steps: int | np.integer


@dataclasses.dataclass(frozen=True, eq=False)
class _Images:
    """The checked images of an image term as Gaussian pyramids (finest first; ``None`` where
    the term has no such image) and the full-resolution ``(H, W)`` of source and target."""

    source: list
    target: list
    source_alpha: list | None
    target_alpha: list | None
    pixel_weights: list | None
    source_shape: tuple[int, int]
    target_shape: tuple[int, int]

    @property
    def levels(self) -> int:
        return len(self.source)


@dataclasses.dataclass(frozen=True, eq=False)
class LevelImage:
    """One image comparison on a pyramid level: the object pixels' source values against a
    target image level (the photometric term, or the silhouette term's alphas).

    Attributes:
        values: ``(P, C)`` source values at the object pixels.
        target: ``(H_l, W_l, C)`` the target image on this level.
        gradient: ``(H_l, W_l, C, 2)`` its central-difference gradient, or None (the exact
            derivative of the bilinear samples).
        weights: ``(P,)`` per-pixel scale of the residuals.
    """

    values: np.ndarray
    target: np.ndarray
    gradient: np.ndarray | None
    weights: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class LevelData:
    """Everything one pyramid level of an image fit needs, built once per level
    (:func:`_level_data`) and consumed by both the host path (:func:`_host_level`) and the
    compiled path (:func:`_compiled_level`).

    Attributes:
        index: the pyramid level, 0 the finest.
        where: the level as messages name it, e.g. ``"level 2 of 3 (24x24 px)"``.
        setup: the fit's setup on this level's surface (``setup.surface``).
        rows: the pull warp's rows of the object pixels (:class:`_PixelRowsHost`).
        shape: ``(H_l, W_l)`` of the source level.
        scale: ``(2,)`` full-resolution target pixels per target level pixel.
        photometric: the photometric comparison.
        mask: the silhouette comparison (source against target alpha), or None when the fit
            has none (an alpha missing or ``mask=0``).
    """

    index: int
    where: str
    setup: _Setup
    rows: _PixelRowsHost
    shape: tuple[int, int]
    scale: np.ndarray
    photometric: LevelImage
    mask: LevelImage | None

    @property
    def size(self) -> str:
        """``"WxH"`` of the source level."""
        return f"{self.shape[1]}x{self.shape[0]}"


@dataclasses.dataclass(frozen=True)
class _Padding:
    """The compiled path's padded sizes: pixel rows and target images of every level padded
    to the finest level's (``Pyramid.pad``), so one program serves all levels."""

    rows: int
    shape: tuple[int, int]


def _padded_rows(a: np.ndarray, pad: _Padding | None, fill=0.0) -> np.ndarray:
    return a if pad is None else _pad_rows(a, pad.rows, fill)


def _padded_image(a: np.ndarray, pad: _Padding | None) -> np.ndarray:
    return a if pad is None else _pad_image(a, pad.shape)


def _settings(term: ImageTerm, landmarks, reg, options: SolverOptions, penalty_scale):
    """The :class:`ImageSettings` of a fit (checks the weights)."""
    if options.max_steps is not None:
        max_steps = options.max_steps
    else:  # a host step that keeps its matrix costs one pass over the pixels: more, cheaper
        max_steps = 100 if options.on_host else 30
    photometric = as_weight("photometric", term.weight)
    mask = as_weight("mask", term.mask)
    return ImageSettings(
        penalty=Penalty(term.penalty, penalty_scale),
        photometric=photometric,
        mask=mask,
        central=term.image_gradient == "central",
        landmarks=tuple((t, as_weight("landmark_weight", t.weight)) for t in landmarks),
        reg=reg,
        options=options,
        max_steps=max_steps,
    )


def _images(src, tgt, alphas, levels: int) -> _Images:
    """The pyramids of the checked images (:func:`_check_image_term`)."""
    if min(src.shape[0], src.shape[1], tgt.shape[0], tgt.shape[1]) < 2**levels:
        raise FitError(f"images are too small for {levels} pyramid levels.")
    sa, ta, pw = alphas
    return _Images(
        source=_pyramid(src, levels),
        target=_pyramid(tgt, levels),
        source_alpha=_pyramid(sa, levels) if sa is not None else None,
        target_alpha=_pyramid(ta, levels) if ta is not None else None,
        pixel_weights=_pyramid(pw, levels) if pw is not None else None,
        source_shape=tuple(src.shape[:2]),
        target_shape=tuple(tgt.shape[:2]),
    )


def _level_rows(surf: Surface, lv: int, images: _Images) -> _PixelRowsHost:
    """The pull warp's rows of level ``lv`` (cached per surface and image shapes)."""
    src_shape, S_l = images.source_shape, images.source[lv]
    scale_src = np.array([src_shape[1] / S_l.shape[1], src_shape[0] / S_l.shape[0]])
    rest_l = (np.asarray(surf.rest) + 0.5) / scale_src - 0.5
    warp = cached_latest(
        surf,
        f"pixel_rows {lv}",
        (src_shape, S_l.shape[:2]),
        lambda: _PixelRowsHost(*pixel_rows(rest_l, surf.triangles, S_l.shape)),
    )
    if warp.n_pixels == 0:
        raise FitError(
            "the rest surface covers no pixel centre of the source image; the mesh must lie "
            "on the image (pixel coordinates, (0, 0) the centre of the top-left pixel)."
        )
    return warp


def _level_data(setup: _Setup, lv: int, rows: _PixelRowsHost, images: _Images, fit) -> LevelData:
    """The :class:`LevelData` of pyramid level ``lv`` (``setup`` on the level's surface)."""
    S_l, T_l = images.source[lv], images.target[lv]
    tgt_shape = images.target_shape
    pix = np.asarray(rows.pixels)
    if images.source_alpha is None:
        pix_w = np.ones(pix.size)
    else:
        pix_w = images.source_alpha[lv].reshape(-1)[pix]
    if images.pixel_weights is not None:
        pix_w = pix_w * np.sqrt(np.maximum(images.pixel_weights[lv].reshape(-1)[pix], 0.0))
    photometric = LevelImage(
        S_l.reshape(-1, S_l.shape[2])[pix], T_l, _central(T_l) if fit.central else None, pix_w
    )
    mask = None
    if images.target_alpha is not None and images.source_alpha is not None and fit.mask > 0:
        ta = images.target_alpha[lv]
        mask = LevelImage(
            images.source_alpha[lv].reshape(-1, 1)[pix],
            ta,
            _central(ta) if fit.central else None,
            np.ones(pix.size),
        )
    levels = images.levels
    return LevelData(
        index=lv,
        where=f"level {levels - lv} of {levels} ({S_l.shape[1]}x{S_l.shape[0]} px)",
        setup=setup,
        rows=rows,
        shape=tuple(S_l.shape[:2]),
        scale=np.array([tgt_shape[1] / T_l.shape[1], tgt_shape[0] / T_l.shape[0]]),
        photometric=photometric,
        mask=mask,
    )


def _landmark_terms(surface: Surface, fit: ImageSettings) -> list:
    """``(name, observations, weight)`` of every landmark term with a positive weight."""
    out = []
    for i, (lt, w) in enumerate(fit.landmarks):
        if w > 0:
            key = "landmarks" if i == 0 else f"landmarks_{i}"
            obs = _landmark_observations(
                surface, lt.source_points, lt.target_points, lt.weights, key
            )
            out.append((key, obs, w))
    return out


def _host_level(level: LevelData, fit: ImageSettings, y):
    """One pyramid level on the host (:func:`diffffd._fit.sparse.host_solve`): ``(result, y)``."""
    setup = level.setup
    surf = setup.surface
    n = level.rows.n_pixels
    pattern = level.rows.pattern(surf.n_vertices)
    images, scales = [], regulariser_scales(surf, fit.reg)
    for name, image, weight, penalty, count in (
        ("photometric", level.photometric, fit.photometric, fit.penalty,
         n * level.photometric.target.shape[2]),
        ("mask", level.mask, fit.mask, Penalty("l2", 0.05), n),
    ):  # fmt: skip
        if image is not None and weight > 0:
            term = HostImageTerm(
                name, pattern, image.values, image.target, level.scale, image.weights,
                image.gradient, penalty,
            )  # fmt: skip
            images.append((term, float(np.sqrt(weight / count))))
    lms = []
    for key, obs, w in _landmark_terms(surf, fit):
        lms.append((obs, key))
        scales[key] = float(np.sqrt(w / obs.count))
    if not images and not lms:
        raise FitError("every term has weight 0; nothing to fit.")
    options = fit.options
    rtol = 1e-4 if options.rtol is None else options.rtol
    atol = 1e-3 if options.atol is None else options.atol
    host = HostOptions(options.method, fit.max_steps, rtol, atol * 2.0**level.index)
    solved = host_solve(setup, images, lms, fit.reg, scales, y0=y, options=host)
    out = finish(setup, solved, [], Stage(level.where, fit.max_steps, options.name))
    return out, solved[0]


def _photometric_module(rows, image: LevelImage, level, pad, dtype, **penalty):
    """The compiled :class:`~diffffd._fit.residuals.Photometric` of one comparison of ``level``
    (``rows``: its padded :class:`PixelRows`; ``penalty``: ``penalty`` and ``penalty_scale``
    where not the defaults)."""
    from diffffd._fit.residuals import Photometric

    T_l = level.photometric.target
    extent = jnp.asarray([T_l.shape[1], T_l.shape[0]], dtype) if pad is not None else None
    gradient = image.gradient
    return Photometric(
        rows,
        jnp.asarray(_padded_rows(image.values, pad), dtype),
        jnp.asarray(_padded_image(image.target, pad), dtype),
        jnp.asarray(level.scale, dtype),
        jnp.asarray(_padded_rows(image.weights, pad), dtype),
        jnp.asarray(_padded_image(gradient, pad), dtype) if gradient is not None else None,
        extent,
        **penalty,
    )


def _compiled_level(level: LevelData, fit: ImageSettings, y, pad: _Padding | None, dtype):
    """One pyramid level as a compiled optimistix solve (:func:`diffffd._fit.solve.solve`):
    ``(result, y)``."""
    from diffffd._fit.compiled import _Problem, regulariser_terms
    from diffffd._fit.residuals import PixelRows, SurfaceArrays
    from diffffd._fit.solve import make_solver, solve

    setup = level.setup
    surf = setup.surface
    n = level.rows.n_pixels
    rows = PixelRows(
        jnp.asarray(_padded_rows(np.asarray(level.rows.vertices), pad), jnp.int32),
        jnp.asarray(_padded_rows(np.asarray(level.rows.weights), pad, 1.0 / 3.0), dtype),
    )
    terms, scales = regulariser_terms(surf, fit.reg, dtype)
    if fit.photometric > 0:
        penalty = {
            "penalty": fit.penalty.name,
            "penalty_scale": jnp.asarray(fit.penalty.scale, dtype),
        }
        terms["photometric"] = _photometric_module(
            rows, level.photometric, level, pad, dtype, **penalty
        )
        scales["photometric"] = np.sqrt(fit.photometric / (n * level.photometric.values.shape[1]))
    if level.mask is not None and fit.mask > 0:
        terms["mask"] = _photometric_module(rows, level.mask, level, pad, dtype)
        scales["mask"] = np.sqrt(fit.mask / n)
    for key, obs, w in _landmark_terms(surf, fit):
        terms[key] = obs.term(dtype)
        scales[key] = np.sqrt(w / obs.count)
    if not terms:
        raise FitError("every term has weight 0; nothing to fit.")
    arrays = cached(surf, ("arrays", dtype), lambda: SurfaceArrays.from_surface(surf, dtype))
    problem = _Problem(
        setup.pose_map(dtype),
        arrays,
        terms,
        {k: jnp.asarray(v, dtype) for k, v in scales.items()},
    )
    opt = make_solver(fit.options, rtol=1e-4, atol=1e-3, cg_steps=10, dtype=dtype)
    solved = solve(opt, y, problem, fit.max_steps)
    out = finish(setup, solved, [], Stage(level.where, fit.max_steps, fit.options.name))
    return out, solved[0]


def _level_record(level: LevelData, out) -> dict:
    """One pyramid level's entry of ``FitResult.history``."""
    return {
        "stage": f"level {level.index}",
        "shape": level.shape,
        "pixels": level.rows.n_pixels,
        "steps": int(out.steps),
        "cost": out.cost,
        "message": out.message,
        "success": out.success,
    }


def _pyramid_levels(setup: _Setup, surfaces, images: _Images, fit: ImageSettings):
    """``(levels, warnings)``: the :class:`LevelData` of every pyramid level (finest first)
    and the warnings about the input (issued as :class:`FitWarning` here)."""
    surface = setup.surface
    out, warns = [], []
    for lv, surf in enumerate(surfaces):
        rows = _level_rows(surf, lv, images)
        if lv == 0:
            msg = _coverage_warning(surf, rows, images.source_shape)
            if msg is not None:
                warns.append(msg)
                warnings.warn(msg, FitWarning, stacklevel=4)  # the frame that called fit()
        lsetup = setup if surf is surface else setup.relevel(surf)
        out.append(_level_data(lsetup, lv, rows, images, fit))
    return out, warns


def fit_pyramid(
    setup: _Setup,
    term: ImageTerm,
    landmarks: list[LandmarkTerm],
    reg: Regularisation,
    pyramid: Pyramid,
    options: SolverOptions,
    *,
    progress: bool | Callable[[int, int, str], None] = True,
) -> FitResult:
    """Coarse-to-fine image fit of ``term`` (plus optional landmark terms) over the Gaussian
    pyramid of ``pyramid``, coarsest level first, each level warm-started from the last.

    ``progress``: a tqdm bar over the levels (``True``), none (``False``), or a function
    ``progress(done, levels, message)`` called as each level starts and as it ends (``done``
    the levels finished); an exception it raises stops the fit.
    """
    from tqdm.auto import tqdm

    surface = setup.surface
    src, tgt, alphas, penalty_scale = _check_image_term(term)
    images = _images(src, tgt, alphas, pyramid.levels)
    levels = images.levels
    fit = _settings(term, landmarks, reg, options, penalty_scale)
    surfaces = _level_surfaces(surface, pyramid, options.on_host)
    for s in surfaces:
        s.check_rest("fit_image")  # the pull warp textures from the rest pose
    dtype = default_dtype(host=options.on_host)
    # Every level's data first (host), so padding knows the finest sizes.
    data, warns = _pyramid_levels(setup, surfaces, images, fit)
    pad = None
    if pyramid.pad and all(s is surface for s in surfaces):
        pad = _Padding(data[0].rows.n_pixels, images.target_shape)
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
        level = data[lv]
        bar.set_postfix_str(level.size)
        if report is not None:
            if out is not None:  # the level before has ended
                report(levels - 1 - lv, levels, out.message)
            report(levels - 1 - lv, levels, f"{level.where}: solving")
        if host:
            out, y = _host_level(level, fit, y)
        else:
            out, y = _compiled_level(level, fit, y, pad, dtype)
        history.append(_level_record(level, out))
        if not tree_finite(y):
            break
    bar.close()
    out = _checked(out, data[0], setup, images, warns)
    if report is not None:
        report(len(history), levels, out.message)
    return dataclasses.replace(
        out,
        history=tuple(history),
        surface=surface,
        source_shape=images.source_shape,
        target_shape=images.target_shape,
    )


def _checked(out: FitResult, finest: LevelData, setup: _Setup, images: _Images, warns):
    """``out`` with the checks of :func:`~diffffd._fit.checks.fit_checks` (each issued as a
    :class:`FitWarning`, beside the input ``warns`` issued before): a fit that any of them
    (or an input warning) finds wanting reports ``success=False`` and says why."""
    from diffffd._fit.checks import fit_checks

    found = []
    if tree_finite((out.points, out.tension, out.normal)):
        start = (setup.points0, setup.tension0, setup.normal0)
        end = (out.points, out.tension, out.normal)
        shapes = {"source_shape": images.source_shape, "target_shape": images.target_shape}
        found = [m for m in fit_checks(finest, start, end, **shapes) if m not in warns]
    for msg in found:
        warnings.warn(msg, FitWarning, stacklevel=4)  # the frame that called fit()
    every = tuple(warns) + tuple(found)
    if not every or not out.success:
        return dataclasses.replace(out, warnings=every)
    message = f"{out.message}, but the fit is not to be trusted: {every[0]}"
    return dataclasses.replace(out, warnings=every, success=False, message=message)
