"""Tracking a film: one pose of the control mesh per frame, every frame registered to the
reference frame's texture (docs/method.md §Tracking).

The mesh's rest pose lies on the reference frame, whose pixels are the texture. Frames are
tracked outwards from the reference: ``reference + 1, ..., F - 1``, then
``reference - 1, ..., 0``. For each frame:

1. **Prediction.** Constant velocity from the last two successfully tracked frames on the way
   out from the reference (``p_a + (p_a - p_b) (t - a) / (a - b)``; the last pose alone after
   one; the rest pose for the first).
2. **Brightness.** A gain and offset per channel map the frame onto the reference's
   intensities (``settings.gain``): matched on the quantiles of the object pixels at the
   predicted pose, then re-estimated by robust regression at the fitted pose; a change of more
   than ``gain_refit`` re-runs the finest level with the new gain.
3. **Registration** to the reference texture (never only to the previous frame, so errors do
   not accumulate): :func:`diffffd.fit_image` from the prediction, with a robust photometric
   penalty (``"cauchy"``, scale ``"auto"``: an occluder or a highlight pulls least) and a
   **temporal term**: landmarks on a subset of finest rest vertices pulled towards their
   predicted positions with weight ``temporal`` -- with the earlier frames fixed this is the
   second difference ``x_t - 2 x_{t-1} + x_{t-2}`` of the trajectory, a temporal smoothness
   term that holds parts the picture cannot (an occluded region) on their course.
4. **Confidence**: the fraction of object pixels whose brightness-corrected residual is below
   ``inlier``. A frame whose fit fails, is not finite or has a confidence below
   ``min_confidence`` is tried once more from the last good pose with one more pyramid level
   and no temporal term; if that fails too it is reported (``frame_success``, ``messages``),
   kept as its better attempt, and not used to predict later frames, so the track recovers.
5. **Hold** (``settings.hold``, :mod:`diffffd._track.hold`): where the reference has no
   texture (a flat sky) the picture holds the mesh nowhere, and an occluder crossing such a
   region drags it (a drifting flat region matches as well as a still one, so the
   confidence does not see it). After each fit, the pixels whose residual stands out of the
   frame's noise (median + 4 robust deviations, at least ``_OUTLIER``) are taken as hidden; a
   control point with more than ``_HIDDEN`` of its influence on them is *covered*, and a
   covered point that the pixels still seen do not pin (a confidence map per control point:
   the smaller eigenvalue of its Gauss-Newton block against the noise floor and the mesh's
   median) is moved onto the harmonic continuation of the held points' displacement. How far
   the fit had dragged them is said in the frame's message when above 1 px. Points no
   occluder covers keep what their data say, however weak. Limit: the motion of a hidden
   region without texture is a guess (the continuation of its surroundings').
6. **Occluder mask** (``settings.occluders``): before the fit, the object pixels whose
   residual at the predicted pose stands out (a blob, filled to its convex hull, grown a few
   px) get weight 0 in the fit and count as hidden for the hold, so a part of the texture that
   happens to look like the occluder is not dragged along with it.

Once every frame is tracked, the control point trajectories are smoothed robustly across all
frames (``smoothing``; :mod:`diffffd._track.smooth`): per-frame noise and the jumps of points
the picture does not hold go, and the residual and confidence are measured again.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from jaxtyping import Bool, Float

from diffffd._errors import FitError, ImageError
from diffffd._fit import fit_image
from diffffd._fit.checks import BARELY_IMPROVED
from diffffd._fit.sparse import point_map
from diffffd._keyframes import Pose
from diffffd._scene import METHODS, Playback, Scene
from diffffd._surface import Surface
from diffffd._track.hold import Filler, Texture
from diffffd._track.keys import Keys, select_keys
from diffffd._track.smooth import smooth_trajectories
from diffffd._warp import pixel_rows

__all__ = ["TrackSettings", "TrackResult", "track_frames", "check_frames", "frame_order"]

_KEYS = ("auto", "all")
_DRAGGED = 1.0  # px: a frame's message says how far its fit dragged the untextured part
_HIDDEN = 0.1  # a control point with more of its influence on outlier pixels is covered
_OUTLIER = 0.02  # the smallest residual (intensity) that counts as an outlier (occluder)
# The smallest residual at the predicted pose that the occluder mask takes (the frame's own
# noise sets the threshold above it: median + 4 robust deviations). 0.08 left a disc of 0.85
# over a sky of 0.8 unmasked, and it dragged the sky it crossed: camera's last frame 0.62 px,
# 0.41 px at 0.04 (isolated noise pixels above it go with the opening and the blob size).
_MASK_FLOOR = 0.04
_BLOB = 64  # px: the smallest outlier blob at the predicted pose taken as an occluder
_GROW = 3  # px: an occluder mask is grown this much (the prediction's error)
_MASKED = 0.5  # a mask over more of the object than this is the prediction's failure: none


def _positive(name: str, value, *, zero: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = float("nan")
    if not math.isfinite(v) or v < 0 or (v == 0 and not zero):
        raise FitError(f"`{name}` must be a {'non-negative' if zero else 'positive'} number; "
                       f"got {value!r}.")  # fmt: skip
    return v


@dataclasses.dataclass(frozen=True)
class TrackSettings:
    """How a film is tracked (see the module docstring for what each step does).

    Attributes:
        levels: pyramid levels of each frame's fit (the prediction is close, so few).
        max_steps: solver steps per pyramid level (``None``: :func:`diffffd.fit_image`'s).
        atol, rtol: the solver's tolerances at the finest level (largest step, px; relative
            cost decrease), looser than a single fit's: a frame's error is far above them.
        smoothness, foldover: the spatial regularisers of each fit
            (:class:`diffffd.Regularisation`). ``smoothness`` is a fifth of
            :func:`diffffd.fit_image`'s: a film's motion bends over a few control cells, and
            the Laplacian fights such a bend wherever the texture is weak (on the benchmark's
            camera film 1e-4 gave 1.00 px worst frame, 2e-5 0.69 px).
        penalty, penalty_scale: the photometric penalty (:class:`diffffd.ImageTerm`).
        temporal: weight of the temporal term (px^2 of deviation from the predicted
            trajectory against the photometric mean squared error); 0 turns it off.
        prior_points: how many finest rest vertices carry the temporal term.
        prior_margin: those vertices keep this far (px) inside the limit border (so they lie
            on a pyramid's coarser surfaces too).
        smoothing: strength (in frames^6) of the final robust temporal smoothing of the
            control point trajectories (:mod:`diffffd._track.smooth`: third differences, so a
            course of constant acceleration is kept, to the film's last frame); 0 turns it
            off. The default suits motion that is smooth over a few frames (a film at its own
            frame rate); lower it (0.25) for a motion that turns within a handful of frames.
        outlier: the distance (px) at which that smoothing starts to treat a frame's
            control point as a jump.
        surface_levels: the fits' ``Pyramid.surface_levels``.
        gain: compensate a change of brightness and contrast per frame and channel.
        gain_refit: re-run the finest level when the gain moves more than this (the
            re-estimated gain is kept either way, so the next frames' prediction follows a
            slow drift).
        inlier: a pixel whose corrected residual is below this (intensity) counts as seen.
        min_confidence: a frame with a smaller fraction of inliers has failed.
        fit_tension, fit_normal: also track tensions and normals.
        hold: after each frame's fit, the control points an occluder covers and whose
            pixels still seen do not pin them (a flat sky, or a textured part mostly hidden)
            follow the others (the harmonic continuation of the held points' displacement,
            :mod:`diffffd._track.hold`), so the occluder does not drag them and no drift
            feeds on itself; how far the fit had dragged them is in the frame's message.
        texture: a control point whose seen texture pins it less than this fraction of the
            mesh's median (or than the noise alone) is not held
            (:class:`~diffffd._track.hold.Texture`).
        occluders: before each frame's fit, mask the occluder out of the photometric term
            (pixel weight 0): the object pixels whose residual at the predicted pose stands
            out, without thin bands (a misaligned edge), each blob filled to its convex hull
            (the parts of the texture that happen to match the occluder are hidden too) and
            grown by ``_GROW`` px; the hold then also counts them as hidden.

    Examples:
        >>> settings = TrackSettings(levels=3, temporal=0.0)
        >>> settings.penalty, settings.levels
        ('cauchy', 3)
    """

    levels: int = 2
    max_steps: int | None = 30
    atol: float | int = 0.01
    rtol: float | int = 1e-3
    smoothness: float | int = 2e-5
    foldover: float | int = 1e-3
    penalty: str = "cauchy"
    penalty_scale: float | str = "auto"
    temporal: float | int = 1e-5
    prior_points: int = 256
    prior_margin: float | int = 4.0
    smoothing: float | int = 100.0
    outlier: float | int = 0.5
    surface_levels: object = "auto"
    gain: bool = True
    gain_refit: float | int = 0.02
    inlier: float | int = 0.1
    min_confidence: float | int = 0.4
    fit_tension: bool = False
    fit_normal: bool = False
    hold: bool = True
    texture: float | int = 0.08
    occluders: bool = True

    def __post_init__(self):
        lv = self.levels
        if isinstance(lv, bool) or not isinstance(lv, int | np.integer) or lv < 1:
            raise FitError(f"`levels` must be a positive integer; got {lv!r}.")
        for name in ("atol", "rtol"):
            _positive(name, getattr(self, name))
        _positive("outlier", self.outlier)
        for name in ("temporal", "gain_refit", "smoothing", "prior_margin", "texture"):
            _positive(name, getattr(self, name), zero=True)
        _positive("inlier", self.inlier)
        mc = self.min_confidence
        if isinstance(mc, bool) or not isinstance(mc, int | float) or not 0 <= mc <= 1:
            raise FitError(f"`min_confidence` must be in [0, 1]; got {mc!r}.")
        pp = self.prior_points
        if isinstance(pp, bool) or not isinstance(pp, int | np.integer) or pp < 1:
            raise FitError(f"`prior_points` must be a positive integer; got {pp!r}.")
        if not isinstance(self.hold, bool | np.bool_):
            raise FitError(f"`hold` must be True or False; got {self.hold!r}.")
        if not isinstance(self.occluders, bool | np.bool_):
            raise FitError(f"`occluders` must be True or False; got {self.occluders!r}.")

    def fit_keywords(self) -> dict:
        """The :func:`diffffd.fit_image` keywords of one frame's fit."""
        return {
            "levels": self.levels,
            "max_steps": self.max_steps,
            "atol": self.atol,
            "rtol": self.rtol,
            "smoothness": self.smoothness,
            "foldover": self.foldover,
            "penalty": self.penalty,
            "penalty_scale": self.penalty_scale,
            "fit_tension": self.fit_tension,
            "fit_normal": self.fit_normal,
            "surface_levels": self.surface_levels,
        }


@dataclasses.dataclass(frozen=True, eq=False)
class TrackResult:
    """The poses of a tracked film, one per frame, and how well each frame was tracked.

    Attributes:
        surface: the surface tracked (its mesh's rest pose lies on the reference frame).
        points: ``(F, n, 2)`` control points per frame (pixels).
        tension, normal: ``(F, k)`` per frame (the mesh's own unless fitted).
        residual: ``(F,)`` RMS brightness-corrected intensity difference of the reference's
            object pixels against each frame at its pose.
        confidence: ``(F,)`` fraction of those pixels below ``settings.inlier`` (1 at the
            reference).
        frame_success: ``(F,)`` whether each frame was tracked (False also for frames not
            done, see ``done``).
        done: ``(F,)`` frames tracked so far (all after a full run; fewer when interrupted).
        gain: ``(F, C, 2)`` the (gain, offset) per channel that maps each frame onto the
            reference.
        messages: one line per frame (``"ok"``, or what went wrong).
        reference: the reference frame.
        fps: the film's frame rate, or ``None``.
        settings: the :class:`TrackSettings`.
        smoothed: whether the trajectories were smoothed (a finished track; the partial
            results given to ``on_frame`` are not).

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> yy, xx = np.mgrid[0:24, 0:24]
        >>> frames = np.stack([0.5 + 0.4 * np.sin((xx - dx) / 3.0) * np.cos(yy / 4.0)
        ...                    for dx in (0.0, 0.5, 1.0)])  # moving right 0.5 px a frame
        >>> mesh = diffffd.ControlMesh([[-4, -4], [28, -4], [-4, 28], [28, 28]],
        ...                            [[0, 1, 3], [0, 3, 2]])
        >>> result = diffffd.track(diffffd.Surface(mesh, levels=1), frames, progress=False,
        ...                        settings=diffffd.TrackSettings(levels=1))
        >>> result.message, result.failed, result.confidence.round(2).tolist()
        ('tracked 3 of 3 frames', (), [1.0, 1.0, 1.0])
        >>> keys = result.keys(keys="auto", tolerance=0.25)
        >>> keys.frames.tolist(), bool(keys.errors.max() <= 0.25)
        ([0, 2], True)
    """

    surface: Surface
    points: Float[np.ndarray, "F n 2"]
    tension: Float[np.ndarray, "F k"]
    normal: Float[np.ndarray, "F k"]
    residual: Float[np.ndarray, " F"]
    confidence: Float[np.ndarray, " F"]
    frame_success: Bool[np.ndarray, " F"]
    done: Bool[np.ndarray, " F"]
    gain: Float[np.ndarray, "F C 2"]
    messages: tuple[str, ...]
    reference: int
    fps: float | None
    settings: TrackSettings
    smoothed: bool = False

    @property
    def n_frames(self) -> int:
        return int(self.points.shape[0])

    @property
    def success(self) -> bool:
        """Every frame tracked."""
        return bool(self.done.all() and self.frame_success.all())

    @property
    def failed(self) -> tuple[int, ...]:
        """The frames tracked that failed."""
        return tuple(int(i) for i in np.flatnonzero(self.done & ~self.frame_success))

    @property
    def message(self) -> str:
        """One line: how many frames were tracked and which failed."""
        done = int(self.done.sum())
        head = f"tracked {done} of {self.n_frames} frames"
        if not self.failed:
            return head + (" (interrupted)" if done < self.n_frames else "")
        listed = ", ".join(str(i) for i in self.failed[:10])
        more = "" if len(self.failed) <= 10 else f" and {len(self.failed) - 10} more"
        first = self.messages[self.failed[0]]
        return f"{head}; {len(self.failed)} failed (frames {listed}{more}; frame " \
               f"{self.failed[0]}: {first})"  # fmt: skip

    def times(self, fps: float | int | None = None) -> np.ndarray:
        """``(F,)`` frame times in seconds (``i / fps``; default the film's, else 24)."""
        return np.arange(self.n_frames) / float(fps or self.fps or 24.0)

    def limit(self, points, tension, normal) -> np.ndarray:
        """Finest limit positions ``(N, 2)`` of a pose, on the host (float64)."""
        return _limit(self.surface, points, tension, normal)

    def keys(
        self, *, keys: str = "auto", tolerance: float | int = 0.25, method: str = "cubic"
    ) -> Keys:
        """The keys of a scene of this track (:class:`~diffffd._track.keys.Keys`: key frames,
        key poses, each frame's playback error in px).

        ``keys="auto"``: the fewest key times found whose playback with ``method`` keeps every
        finest vertex within ``tolerance`` pixels of the track, the key poses fitted to the
        whole track by least squares (:func:`~diffffd._track.keys.select_keys`); ``"all"``:
        every frame a key, its tracked pose.
        """
        if keys not in _KEYS:
            raise FitError(f"`keys` must be one of {_KEYS}; got {keys!r}.")
        if method not in METHODS:
            raise FitError(f"`method` must be one of {METHODS}; got {method!r}.")
        tolerance = _positive("tolerance", tolerance)
        self._check_complete()
        track = (self.points, self.tension, self.normal)
        if keys == "all":
            F = self.n_frames
            return Keys(np.arange(F), self.points, self.tension, self.normal, np.zeros(F))
        return select_keys(self.limit, track, self.times(), tolerance=tolerance, method=method)

    def _check_complete(self) -> None:
        if not self.done.all():
            missing = int((~self.done).sum())
            raise FitError(f"the track is incomplete ({missing} frames not tracked); resume it.")

    def scene(
        self,
        *,
        image: str | Path | None = None,
        keys: str = "auto",
        tolerance: float | int = 0.25,
        method: str = "cubic",
        fps: float | int | None = None,
    ) -> Scene:
        """A :class:`~diffffd.Scene` of the track: the mesh, ``image`` (the texture: the
        reference frame's file, or another picture on the same mesh), the keys of
        :meth:`keys` at times ``frame / fps``, and a playback of every frame at the film's
        fps (else ``fps``, else 24) with ``method``; ``metadata["track"]`` records the
        per-frame residual, confidence, success and the key errors.
        """
        chosen = self.keys(keys=keys, tolerance=tolerance, method=method)
        frames, errors = chosen.frames, chosen.errors
        rate = float(fps or self.fps or 24.0)
        times = np.arange(self.n_frames) / rate
        poses = [
            Pose(chosen.points[j], chosen.tension[j], chosen.normal[j], time=float(times[i]))
            for j, i in enumerate(frames)
        ]
        meta = {
            "reference": self.reference,
            "frames": self.n_frames,
            "keys": [int(i) for i in frames],
            "keys_mode": keys,
            "tolerance": float(tolerance),
            "max_key_error": float(errors.max()),
            "residual": [round(float(v), 6) for v in self.residual],
            "confidence": [round(float(v), 4) for v in self.confidence],
            "failed": list(self.failed),
            "message": self.message,
        }
        return Scene(
            self.surface.mesh,
            image=image,
            levels=self.surface.levels,
            poses=poses,
            metadata={"track": meta},
            playback=Playback(fps=rate, frames=self.n_frames, method=method),
        )


def _limit(surface: Surface, points, tension, normal) -> np.ndarray:
    """Finest limit positions ``(N, 2)``: the host's sparse map (cached) at the mesh's own
    tension and normal, else a jitted :meth:`Surface.evaluate`."""
    mesh = surface.mesh
    tension, normal = np.asarray(tension, np.float64), np.asarray(normal, np.float64)
    if np.array_equal(tension, mesh.tension) and np.array_equal(normal, mesh.normal):
        M = point_map(surface, tension, normal)
        return (M @ np.asarray(points, np.float64).reshape(-1)).reshape(-1, 2)
    fin = surface.evaluate(np.asarray(points, np.float64), tension=tension, normal=normal)
    return np.asarray(fin, np.float64)


def check_frames(frames) -> np.ndarray:
    """``frames`` as ``(F, H, W, C)`` float32 (an array ``(F, H, W[, C])`` or a list of
    images ``(H, W[, C])``), checked: at least two frames, one size, finite values in [0, 1].

    Raises:
        ImageError: naming the offending frame.
    """
    if isinstance(frames, np.ndarray) or hasattr(frames, "__array__"):
        a = np.asarray(frames)
        if a.ndim not in (3, 4):
            raise ImageError(f"`frames` must have shape (F, H, W) or (F, H, W, C); got {a.shape}.")
        items = list(a)
    elif isinstance(frames, Sequence) and not isinstance(frames, str | bytes):
        items = [np.asarray(f) for f in frames]
    else:
        raise ImageError(
            "`frames` must be an array (F, H, W[, C]), a list of images or a film path; got "
            f"{type(frames).__name__}."
        )
    if len(items) < 2:
        raise ImageError(
            f"a film needs at least 2 frames to track; got {len(items)}. Give more frames."
        )
    out = []
    for i, f in enumerate(items):
        if not np.issubdtype(f.dtype, np.floating):
            raise ImageError(
                f"frame {i} has dtype {f.dtype}; frames must be float images in [0, 1] (divide "
                "8-bit data by 255, or read the film with diffffd.read_film)."
            )
        if f.ndim == 2:
            f = f[:, :, None]
        if f.ndim != 3 or not 1 <= f.shape[2] <= 4 or min(f.shape[:2]) < 4:
            raise ImageError(f"frame {i} must be an image (H, W[, C]), H, W >= 4; got {f.shape}.")
        if out and f.shape != out[0].shape:
            raise ImageError(
                f"frame {i} has shape {f.shape} but frame 0 has {out[0].shape}; every frame "
                "of a film must have the same size and channels."
            )
        if not np.all(np.isfinite(f)) or f.min() < 0 or f.max() > 1:
            raise ImageError(f"frame {i} has values outside [0, 1] or NaN; give frames in [0, 1].")
        out.append(np.asarray(f, np.float32))
    return np.stack(out)


def frame_order(n_frames: int, reference: int) -> list[tuple[int, int]]:
    """``(frame, direction)`` in tracking order after the reference: forwards, then backwards.

    Examples:
        >>> frame_order(5, 2)
        [(3, 1), (4, 1), (1, -1), (0, -1)]
    """
    fwd = [(t, 1) for t in range(reference + 1, n_frames)]
    return fwd + [(t, -1) for t in range(reference - 1, -1, -1)]


@dataclasses.dataclass
class _State:
    """The arrays of a track in progress (what :class:`TrackResult` holds)."""

    points: np.ndarray
    tension: np.ndarray
    normal: np.ndarray
    residual: np.ndarray
    confidence: np.ndarray
    success: np.ndarray
    done: np.ndarray
    gain: np.ndarray
    messages: list

    def result(self, surface, reference, fps, settings) -> TrackResult:
        return TrackResult(
            surface,
            self.points.copy(),
            self.tension.copy(),
            self.normal.copy(),
            self.residual.copy(),
            self.confidence.copy(),
            self.success.copy(),
            self.done.copy(),
            self.gain.copy(),
            tuple(self.messages),
            reference,
            fps,
            settings,
        )


class _Warp:
    """The reference's object pixels and their pull-warp rows (built once per track)."""

    def __init__(self, surface: Surface, reference: np.ndarray, settings: TrackSettings):
        h, w, c = reference.shape
        self.pixels, self.vertices, self.weights = pixel_rows(
            np.asarray(surface.rest), surface.triangles, (h, w)
        )
        if self.pixels.size == 0:
            raise FitError(
                "the mesh covers no pixel of the reference frame; its rest pose must lie on the "
                "reference frame (pixel coordinates)."
            )
        self.values = reference.reshape(-1, c)[self.pixels].astype(np.float64)
        self.shape = (h, w)
        self.prior = _inner_vertices(surface, settings.prior_points, settings.prior_margin)
        self.prior_rest = np.asarray(surface.rest, np.float64)[self.prior]
        self.texture = None
        self._last = None  # (frame, finest, sample) of the last sample
        if settings.hold:
            self._hold(surface, reference, settings)

    def _hold(self, surface: Surface, reference: np.ndarray, settings: TrackSettings) -> None:
        """The texture confidence of the control points and the filler (hold.py)."""
        mesh = surface.mesh
        S = point_map(surface, np.asarray(mesh.tension, np.float64),
                      np.asarray(mesh.normal, np.float64))[0::2, 0::2]  # fmt: skip
        P = self.pixels.size
        rows = sp.csr_matrix(
            (self.weights.ravel(), (np.repeat(np.arange(P), 3), self.vertices.ravel())),
            shape=(P, S.shape[0]),
        )
        self.texture = Texture(reference, self.pixels, rows @ S, relative=settings.texture)
        self.control_confidence = self.texture.confidence()
        self.mesh_arrays = (np.asarray(mesh.points, np.float64), np.asarray(mesh.triangles))

    def occluder_mask(self, frame: np.ndarray, finest: np.ndarray, gain: np.ndarray):
        """``(P,)`` bool, the object pixels an occluder hides at the predicted positions
        ``finest`` (see ``TrackSettings.occluders``), or ``None`` where none is found."""
        from scipy import ndimage

        r, valid = _pixel_residuals(self, frame, finest, gain)
        med = float(np.median(r[valid])) if valid.any() else 0.0
        spread = 1.4826 * float(np.median(np.abs(r[valid] - med))) if valid.any() else 0.0
        out = valid & (r > max(med + 4.0 * spread, _MASK_FLOOR))
        h, w = self.shape
        img = np.zeros(h * w, bool)
        img[self.pixels] = out
        disc = ndimage.generate_binary_structure(2, 1)
        img = ndimage.binary_opening(img.reshape(h, w), structure=disc, iterations=2)
        labels, n = ndimage.label(img)
        if n == 0:
            return None
        sizes = np.bincount(labels.ravel(), minlength=n + 1)
        mask = np.zeros((h, w), bool)
        for k in np.flatnonzero(sizes[1:] >= _BLOB) + 1:
            mask |= _hull(labels == k)
        mask = ndimage.binary_dilation(mask, structure=disc, iterations=_GROW)
        hidden = mask.reshape(-1)[self.pixels]
        if not hidden.any() or hidden.mean() > _MASKED:
            return None
        return hidden

    def seen_fill(self, frame: np.ndarray, finest: np.ndarray, gain: np.ndarray, hidden=None):
        """The filler of a frame, or ``None``: the control points that an occluder covers
        (more than ``_HIDDEN`` of their influence on pixels whose residual at the fitted
        positions ``finest`` stands out of the frame's noise) and that the pixels still seen
        do not hold follow the others."""
        r, valid = _pixel_residuals(self, frame, finest, gain)
        med = float(np.median(r[valid])) if valid.any() else 0.0
        spread = 1.4826 * float(np.median(np.abs(r[valid] - med))) if valid.any() else 0.0
        seen = valid & (r < max(med + 4.0 * spread, _OUTLIER))
        if hidden is not None:
            seen &= ~hidden
        conf = self.texture.confidence(seen)
        conf[self.texture.unseen(seen) <= _HIDDEN] = 1.0  # not covered: its data stands
        if not (conf < 0.5).any():
            return None
        fill = Filler(*self.mesh_arrays, conf)
        return fill if fill.active else None

    def sample(self, frame: np.ndarray, finest: np.ndarray):
        """``(values (P, C), valid (P,))``: ``frame`` at the warped object pixels (the last
        frame and pose asked for again -- the gain, the hold and the score of one fitted pose
        -- are answered from the last call; treat the arrays as read-only)."""
        last = self._last
        if last is not None and last[0] is frame and np.array_equal(last[1], finest):
            return last[2]
        out = self._sample(frame, finest)
        self._last = (frame, np.array(finest, copy=True), out)
        return out

    def _sample(self, frame: np.ndarray, finest: np.ndarray):
        from scipy.ndimage import map_coordinates

        q = np.einsum("pk,pkd->pd", self.weights, finest[self.vertices])
        h, w = self.shape
        valid = (q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h - 1)
        coords = [q[:, 1], q[:, 0]]
        vals = np.stack(
            [
                map_coordinates(frame[:, :, ch], coords, order=1, mode="nearest")
                for ch in range(frame.shape[2])
            ],
            axis=1,
        )
        return vals, valid


def _hull(blob: np.ndarray) -> np.ndarray:
    """``blob`` (an ``(H, W)`` bool image of one component) filled to its convex hull."""
    from scipy.spatial import ConvexHull, QhullError

    ys, xs = np.nonzero(blob)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    try:
        eq = ConvexHull(np.stack([xs, ys], 1).astype(np.float64)).equations
    except QhullError:  # a line of pixels: the blob itself
        return blob
    gy, gx = np.mgrid[y0:y1, x0:x1]
    inside = (gx[..., None] * eq[:, 0] + gy[..., None] * eq[:, 1] + eq[:, 2] <= 1e-9).all(-1)
    out = blob.copy()
    out[y0:y1, x0:x1] |= inside
    return out


def _checked_surface_levels(surface: Surface, settings: TrackSettings) -> TrackSettings:
    """``surface_levels="auto"`` fits coarse pyramid levels on coarser surfaces; where one of
    those cannot be built (an interpolating vertex whose ghosts fold a coarse level), every
    level uses the surface itself."""
    from diffffd._errors import GhostError

    if settings.surface_levels != "auto" or settings.levels == 1:
        return settings
    try:
        for lv in range(1, settings.levels):
            level = max(surface.levels - lv, 0)
            if level != surface.levels:
                Surface(surface.mesh, levels=level)
    except GhostError:
        return dataclasses.replace(settings, surface_levels=None)
    return settings


def _inner_vertices(surface: Surface, count: int, margin: float = 4.0) -> np.ndarray:
    """About ``count`` finest vertices, evenly spread, at least ``margin`` px inside the limit
    border (so they lie on the coarser surfaces of a pyramid fit too)."""
    from scipy.spatial import cKDTree

    rest = np.asarray(surface.rest, np.float64)
    tri = np.asarray(surface.triangles)
    edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    border = np.unique(uniq[counts == 1])
    used = np.unique(tri)
    if border.size and margin > 0:
        dist, _ = cKDTree(rest[border]).query(rest[used])
        used = used[dist > margin]
    if used.size == 0:
        return np.zeros(0, np.int64)
    step = max(1, used.size // count)
    return used[::step]


def _quantile_gain(ref: np.ndarray, vals: np.ndarray) -> np.ndarray:
    """``(C, 2)`` gain and offset matching quantiles 10..90 % of ``vals`` to ``ref``."""
    qs = np.linspace(0.1, 0.9, 9)
    out = np.zeros((ref.shape[1], 2))
    for ch in range(ref.shape[1]):
        a, b = np.quantile(vals[:, ch], qs), np.quantile(ref[:, ch], qs)
        var = np.var(a)
        g = float(np.cov(a, b, bias=True)[0, 1] / var) if var > 1e-12 else 1.0
        g = min(max(g, 0.5), 2.0)
        out[ch] = g, float(np.mean(b) - g * np.mean(a))
    return out


def _robust_gain(ref: np.ndarray, vals: np.ndarray, start: np.ndarray) -> np.ndarray:
    """``(C, 2)`` gain and offset by iteratively reweighted least squares (Cauchy weights)."""
    out = start.copy()
    for ch in range(ref.shape[1]):
        x, y = vals[:, ch], ref[:, ch]
        g, o = out[ch]
        for _ in range(5):
            r = y - (g * x + o)
            s = max(1.4826 * float(np.median(np.abs(r - np.median(r)))), 1e-3)
            wt = 1.0 / (1.0 + (r / (2.385 * s)) ** 2)
            # The weighted least squares line through (x, y), centred (2x2 normal equations).
            sw = float(wt.sum())
            mx, my = float((wt * x).sum()) / sw, float((wt * y).sum()) / sw
            wdx = wt * (x - mx)
            sxx = float((wdx * (x - mx)).sum())
            g = float((wdx * (y - my)).sum()) / sxx if sxx > 1e-12 * sw else g
            o = my - g * mx
        out[ch] = min(max(g, 0.5), 2.0), o
    return out


def _corrected(frame: np.ndarray, gain: np.ndarray) -> np.ndarray:
    return frame * gain[:, 0] + gain[:, 1]


def _pixel_residuals(warp: _Warp, frame, finest, gain) -> tuple[np.ndarray, np.ndarray]:
    """``(r (P,), valid (P,))``: each object pixel's brightness-corrected residual."""
    vals, valid = warp.sample(frame, finest)
    r = np.linalg.norm(warp.values - _corrected(vals, gain), axis=1) / np.sqrt(vals.shape[1])
    return r, valid


def _score(warp: _Warp, frame, finest, gain, settings) -> tuple[float, float]:
    """``(residual, confidence)`` of ``frame`` at finest positions ``finest``."""
    r, valid = _pixel_residuals(warp, frame, finest, gain)
    if not valid.any():
        return float("inf"), 0.0
    conf = float(np.mean(valid & (r < settings.inlier)))
    return float(np.sqrt(np.mean(r[valid] ** 2))), conf


def _predict(state: _State, t: int, direction: int, reference: int):
    """``(prediction, last pose, last gain)``: constant velocity from the last two good frames
    behind frame ``t``, the last good pose, its gain (``None`` at the reference)."""
    good = []
    s = t - direction
    while len(good) < 2 and 0 <= s < state.done.size:
        if state.done[s] and state.success[s]:
            good.append(s)
        if s == reference:
            break
        s -= direction
    if not good:
        good = [reference]
    a = good[0]
    pts, ten, nor = state.points[a], state.tension[a], state.normal[a]
    if len(good) == 2:
        b = good[1]
        f = (t - a) / (a - b)
        pts = pts + (pts - state.points[b]) * f
        ten = ten * (ten / state.tension[b]) ** f
        nor = nor + (nor - state.normal[b]) * f
    gain = state.gain[a] if a != reference else None
    if len(good) == 2 and good[1] != reference:
        gain = state.gain[a] + (state.gain[a] - state.gain[good[1]]) * (t - a) / (a - good[1])
    return (pts, ten, nor), (state.points[a], state.tension[a], state.normal[a]), gain


@dataclasses.dataclass(frozen=True, eq=False)
class _Context:
    """What every frame's fit of one track shares."""

    surface: Surface
    warp: _Warp
    reference: np.ndarray
    settings: TrackSettings


def _fit_frame(ctx: _Context, frame, start, gain, *, prior: bool, levels: int, hidden=None):
    """One registration of ``frame`` to the reference from pose ``start``; ``hidden``: the
    object pixels an occluder hides (weight 0)."""
    surface, warp, reference, settings = ctx.surface, ctx.warp, ctx.reference, ctx.settings
    kw = settings.fit_keywords()
    kw["levels"] = levels
    if hidden is not None:
        weights = np.ones(warp.shape)
        weights.reshape(-1)[warp.pixels[hidden]] = 0.0
        kw["pixel_weights"] = weights
    if prior and settings.temporal > 0 and warp.prior.size:
        target = _limit(surface, *start)[warp.prior]
        kw["landmarks"] = (warp.prior_rest, target)
        kw["landmark_weight"] = settings.temporal
    return fit_image(
        surface,
        reference,
        _corrected(frame, gain),
        points0=start[0],
        tension0=start[1],
        normal0=start[2],
        progress=False,
        **kw,
    )


def _attempt(ctx: _Context, frame, start, *, prior: bool, levels: int, gain=None):
    """Fit, re-estimate the gain at the fit, refit the finest level if it moved; the pose,
    its gain, residual, confidence, success and message. ``gain``: the start gain (the last
    good frame's), else matched on quantiles at the start pose."""
    surface, warp, settings = ctx.surface, ctx.warp, ctx.settings
    if not settings.gain:
        gain = np.tile([1.0, 0.0], (frame.shape[2], 1))
    elif gain is None:
        gain = np.tile([1.0, 0.0], (frame.shape[2], 1))
        vals, valid = warp.sample(frame, _limit(surface, *start))
        if valid.sum() > 16:
            gain = _quantile_gain(warp.values[valid], vals[valid])
    hidden = None
    if settings.occluders:
        hidden = warp.occluder_mask(frame, _limit(surface, *start), gain)
    fit = _fit_frame(ctx, frame, start, gain, prior=prior, levels=levels, hidden=hidden)
    pose = (fit.points, fit.tension, fit.normal)
    ok = _solved(fit)
    if settings.gain and ok:
        vals, valid = warp.sample(frame, _limit(surface, *pose))
        if valid.sum() > 16:
            new = _robust_gain(warp.values[valid], vals[valid], gain)
            moved = np.abs(new - gain).max() > settings.gain_refit
            gain = new  # kept even without a refit: the next frames' prediction follows it
            if moved:
                fit = _fit_frame(ctx, frame, pose, gain, prior=prior, levels=1, hidden=hidden)
                pose = (fit.points, fit.tension, fit.normal)
                ok = _solved(fit)
    if not np.all(np.isfinite(pose[0])):
        return start, gain, float("inf"), 0.0, False, f"not finite: {fit.message}"
    dragged = 0.0
    fill = None  # the parts an occluder covers and nothing seen holds follow the others
    if warp.texture is not None:
        fill = warp.seen_fill(frame, _limit(surface, *pose), gain, hidden)
    if fill is not None:
        held = fill(pose[0])
        dragged = float(np.linalg.norm(held - pose[0], axis=1).max())
        pose = (held, *pose[1:])
    residual, conf = _score(warp, frame, _limit(surface, *pose), gain, settings)
    good = bool(ok and conf >= settings.min_confidence)
    if good:
        msg = "ok"
        if dragged > _DRAGGED:
            msg = (f"ok (the fit dragged the untextured part {dragged:.1f} px; held where the "
                   "textured parts take it)")  # fmt: skip
    elif not ok:
        msg = f"the fit failed: {fit.message}"
    else:
        msg = (f"confidence {conf:.2f} < {settings.min_confidence:g} (only that fraction of "
               "the object matches the reference)")  # fmt: skip
    return pose, gain, residual, conf, good, msg


def _solved(fit) -> bool:
    """Did the frame's fit succeed, finite? Its "barely improved" warning is set aside: a
    frame's fit starts from the predicted pose, often already close, and the track judges the
    outcome by its own confidence (the share of the object that matches the reference)."""
    if not np.all(np.isfinite(fit.points)):
        return False
    if fit.success:
        return True
    solves = bool(fit.history) and all(h.get("success", False) for h in fit.history)
    others = [w for w in fit.warnings if not w.startswith(BARELY_IMPROVED)]
    return solves and len(fit.warnings) > 0 and not others


def _new_state(surface: Surface, n_frames: int, channels: int, reference: int) -> _State:
    mesh = surface.mesh
    k = len(mesh.interpolating)
    state = _State(
        points=np.repeat(np.asarray(mesh.points, np.float64)[None], n_frames, axis=0),
        tension=np.repeat(np.asarray(mesh.tension, np.float64).reshape(1, k), n_frames, 0),
        normal=np.repeat(np.asarray(mesh.normal, np.float64).reshape(1, k), n_frames, 0),
        residual=np.full(n_frames, np.nan),
        confidence=np.zeros(n_frames),
        success=np.zeros(n_frames, bool),
        done=np.zeros(n_frames, bool),
        gain=np.tile([1.0, 0.0], (n_frames, channels, 1)),
        messages=["not tracked"] * n_frames,
    )
    state.residual[reference], state.confidence[reference] = 0.0, 1.0
    state.success[reference] = state.done[reference] = True
    state.messages[reference] = "reference"
    return state


def _resumed(surface, start: TrackResult, n_frames: int, channels: int, reference: int):
    if start.smoothed:
        raise FitError(
            "`start` is a finished track; continue from a partial result (the one `on_frame` "
            "was given) or start afresh."
        )
    if (
        start.n_frames != n_frames
        or start.reference != reference
        or start.points.shape[1:] != (surface.mesh.n_points, 2)
        or start.gain.shape[1] != channels
    ):
        raise FitError(
            "`start` is the track of another film, reference or mesh; start afresh without it."
        )
    return _State(
        start.points.copy(), start.tension.copy(), start.normal.copy(), start.residual.copy(),
        start.confidence.copy(), start.frame_success.copy(), start.done.copy(),
        start.gain.copy(), list(start.messages),
    )  # fmt: skip


def track_frames(
    surface: Surface,
    frames,
    *,
    reference: int = 0,
    settings: TrackSettings | None = None,
    fps: float | int | None = None,
    start: TrackResult | None = None,
    on_frame: Callable[[int, TrackResult], None] | None = None,
) -> TrackResult:
    """Track a film given as arrays (see the module docstring; :func:`diffffd.track` also
    reads film files).

    Args:
        surface: the mesh's surface; its rest pose lies on frame ``reference``.
        frames: ``(F, H, W[, C])`` float array in [0, 1] or a list of such images.
        reference: the frame whose pixels are the texture.
        settings: :class:`TrackSettings`.
        fps: the film's frame rate (recorded in the result), or ``None``.
        start: a partial :class:`TrackResult` of the same film to continue (its frames done
            are kept and the others tracked, exactly as an uninterrupted run would).
        on_frame: called as ``on_frame(frame, result_so_far)`` after each frame (a progress
            bar, a checkpoint); an exception it raises stops the track.

    Returns:
        A :class:`TrackResult`.

    Raises:
        ImageError: bad frames (fewer than two, different sizes, values outside [0, 1]).
        FitError: a bad reference or settings, a mesh off the reference frame.
    """
    from diffffd._fit.problem import check_surface

    surface = check_surface(surface)
    settings = TrackSettings() if settings is None else settings
    if not isinstance(settings, TrackSettings):
        raise FitError(f"`settings` must be a TrackSettings; got {type(settings).__name__}.")
    films = check_frames(frames)
    F, c = films.shape[0], films.shape[3]
    if (
        isinstance(reference, bool)
        or not isinstance(reference, int | np.integer)
        or not (0 <= reference < F)
    ):
        raise FitError(f"`reference` must be a frame index in 0..{F - 1}; got {reference!r}.")
    reference = int(reference)
    if fps is not None:
        fps = _positive("fps", fps)
    ref = films[reference].astype(np.float64)
    settings = _checked_surface_levels(surface, settings)
    warp = _Warp(surface, ref, settings)
    ctx = _Context(surface, warp, ref, settings)
    state = (
        _new_state(surface, F, c, reference)
        if start is None
        else _resumed(surface, start, F, c, reference)
    )
    for t, direction in frame_order(F, reference):
        if state.done[t]:
            continue
        frame = films[t].astype(np.float64)
        predicted, last, gain = _predict(state, t, direction, reference)
        out = _attempt(ctx, frame, predicted, prior=True, levels=settings.levels, gain=gain)
        if not out[4]:  # once more, from the last good pose, one level coarser, no prior
            again = _attempt(ctx, frame, last, prior=False, levels=settings.levels + 1)
            if again[4] or again[3] > out[3]:
                out = again
        pose, gain, residual, conf, good, msg = out
        state.points[t], state.tension[t], state.normal[t] = pose
        state.gain[t], state.residual[t], state.confidence[t] = gain, residual, conf
        state.success[t], state.done[t], state.messages[t] = good, True, msg
        if on_frame is not None:
            on_frame(t, state.result(surface, reference, fps, settings))
    if settings.smoothing > 0:
        _smooth(surface, warp, films, state, settings, reference)
        return dataclasses.replace(state.result(surface, reference, fps, settings), smoothed=True)
    return state.result(surface, reference, fps, settings)


def _smooth(surface, warp, films, state: _State, settings: TrackSettings, reference: int):
    """Smooth the trajectories (:mod:`diffffd._track.smooth`) and score the frames again."""
    conf = np.where(state.success, state.confidence, 1e-3)
    rest = state.points[reference].copy()
    state.points = smooth_trajectories(
        state.points, conf, reference=reference, strength=settings.smoothing,
        outlier=settings.outlier,
    )  # fmt: skip
    state.points[reference] = rest  # exactly the rest pose
    for t in range(state.points.shape[0]):
        if t == reference:
            continue
        pose = (state.points[t], state.tension[t], state.normal[t])
        frame = films[t].astype(np.float64)
        state.residual[t], state.confidence[t] = _score(
            warp, frame, _limit(surface, *pose), state.gain[t], settings
        )
