"""Keyframes from a tracked film: the fewest keys whose playback stays near every tracked pose.

A tracked film has one pose per frame. :func:`select_keys` keeps a subset of frames as key
times such that the scene's own playback of those keys -- the Hermite interpolation of
:class:`~diffffd._keyframes.Keyframes` with the scene's method, cubic (Catmull-Rom tangents) or
linear, sampled at the film's frame times -- puts every finest limit vertex of every frame
within ``tolerance`` pixels of its tracked position.

The playback is linear in the key values (``W @ K``, :func:`diffffd._keyframes.hermite_weights`;
log tension and normal angles alike), so the key poses are not copied from their frames but
**fitted**: the least-squares ``K`` for the whole track. A key then averages the track's
per-frame noise instead of inheriting its frame's, and fewer keys hold the tolerance.

How the times are chosen: the first and last frames are keys; then, greedily, the frame with
the largest error becomes a key until every frame is within the tolerance; then a pruning pass
drops each key whose removal keeps every frame within it; then a **merge search** (a local
search over key placements, which a greedy insertion order cannot do) tries to replace each
pair of neighbouring inner keys by one key anywhere between their neighbours (nearest the
pair first), and keeps the first placement within the tolerance, until no pair merges. The
least-squares keys couple every frame, so the error of a placement is not a sum over
segments and an exact dynamic programme over key times does not apply; every step instead
measures the very playback the scene will play, so the tolerance holds by construction (the
tests check it independently through the scene). Small, but not proven minimal.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
from jaxtyping import Float, Int

from diffffd._keyframes import hermite_weights

__all__ = ["Keys", "select_keys", "fit_keys", "LimitPositions"]

#: ``limit(points (n, 2), tension (k,), normal (k,)) -> (N, 2)`` finest limit positions
#: (linear in ``points`` for a fixed tension and normal, as a surface's limit map is).
LimitPositions = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


@dataclasses.dataclass(frozen=True, eq=False)
class Keys:
    """Keys fitted to a track.

    Attributes:
        frames: ``(K,)`` the frames whose times are key times (sorted).
        points: ``(K, n, 2)``, tension, normal ``(K, k)``: the key poses.
        errors: ``(F,)`` the largest distance (px) of a finest limit vertex of the playback
            from the track, per frame.
    """

    frames: Int[np.ndarray, " K"]
    points: Float[np.ndarray, "K n 2"]
    tension: Float[np.ndarray, "K k"]
    normal: Float[np.ndarray, "K k"]
    errors: Float[np.ndarray, " F"]


def fit_keys(keys, track, times, method: str, limit: LimitPositions, tracked) -> Keys:
    """The least-squares key poses at the frames ``keys`` and their per-frame errors.

    ``track`` is ``(points (F, n, 2), tension (F, k), normal (F, k))``, ``tracked`` its
    finest limit positions ``(F, N, 2)``.
    """
    points, tension, normal = track
    keys = np.asarray(sorted(keys), dtype=np.int64)
    F = len(times)
    W = hermite_weights(times[keys], times, method)  # (F, K)

    def lsq(values):  # (F, ...) -> (K, ...)
        flat = values.reshape(F, -1)
        if flat.shape[1] == 0:
            return np.zeros((keys.size, *values.shape[1:]))
        sol, *_ = np.linalg.lstsq(W, flat, rcond=None)
        return sol.reshape(keys.size, *values.shape[1:])

    kp = lsq(points)
    played_p = np.einsum("fk,knd->fnd", W, kp)
    # Tension and normal the same in every frame (not tracked): the keys and the playback
    # keep them exactly (the playback weights sum to 1), the limit is then linear in the
    # points, and the playback's limit positions are the weights times the keys'.
    fixed = bool(np.all(tension == tension[:1]) and np.all(normal == normal[:1]))
    if fixed:
        kt, kn = np.repeat(tension[:1], keys.size, 0), np.repeat(normal[:1], keys.size, 0)
        fins = np.stack([limit(kp[j], tension[0], normal[0]) for j in range(keys.size)])
        played = np.einsum("fk,knd->fnd", W, fins)
    else:
        kt, kn = np.exp(lsq(np.log(tension))), lsq(normal)
        played_t = np.exp(W @ np.log(kt)) if kt.shape[1] else tension[:, :0]
        played_n = W @ kn if kn.shape[1] else normal[:, :0]
        played = np.stack([limit(played_p[i], played_t[i], played_n[i]) for i in range(F)])
    errors = np.sqrt(np.max(np.sum((played - tracked) ** 2, axis=2), axis=1))
    return Keys(keys, kp, kt, kn, errors)


def _merge(frames: list, best: Keys, fitted, tolerance: float) -> tuple[list, Keys]:
    """Replace neighbouring inner keys ``frames[i], frames[i + 1]`` by one key between
    ``frames[i - 1]`` and ``frames[i + 2]`` while such a placement keeps the tolerance."""
    if best.errors.max() > tolerance:
        return frames, best
    merged = True
    while merged:
        merged = False
        for i in range(1, len(frames) - 2):
            lo, hi = frames[i - 1] + 1, frames[i + 2] - 1
            mid = (frames[i] + frames[i + 1]) / 2
            for c in sorted(range(lo, hi + 1), key=lambda c: (abs(c - mid), c)):
                trial_frames = [*frames[:i], c, *frames[i + 2 :]]
                trial = fitted(trial_frames)
                if trial.errors.max() <= tolerance:
                    frames, best, merged = trial_frames, trial, True
                    break
            if merged:
                break
    return frames, best


def select_keys(
    limit: LimitPositions,
    track: tuple[np.ndarray, np.ndarray, np.ndarray],
    times: Float[np.ndarray, " F"],
    *,
    tolerance: float = 0.25,
    method: str = "cubic",
) -> Keys:
    """The fewest keys found (see the module docstring) whose playback with ``method`` keeps
    every frame within ``tolerance`` px of the track.

    Examples:
        >>> import numpy as np
        >>> t = np.arange(9) / 8.0
        >>> points = np.array([[0.0, 0.0], [9.0, 0.0]]) + 4.0 * t[:, None, None]  # a line
        >>> noisy = points + 0.01 * np.random.default_rng(0).normal(size=points.shape)
        >>> zeros = np.zeros((9, 0))
        >>> keys = select_keys(lambda p, a, b: p, (noisy, zeros, zeros), t, tolerance=0.05,
        ...                    method="linear")
        >>> keys.frames.tolist(), bool(keys.errors.max() <= 0.05)
        ([0, 8], True)
    """
    points, tension, normal = track
    F = len(times)
    tracked = np.stack([limit(points[i], tension[i], normal[i]) for i in range(F)])

    def fitted(frames):
        return fit_keys(frames, track, times, method, limit, tracked)

    frames = sorted({0, F - 1})
    best = fitted(frames)
    while best.errors.max() > tolerance and len(frames) < F:
        err = np.where(np.isin(np.arange(F), frames), -1.0, best.errors)
        frames = sorted({*frames, int(np.argmax(err))})
        best = fitted(frames)
    for k in sorted(frames[1:-1], key=lambda k: best.errors[max(k - 1, 0) : k + 2].max()):
        trial = fitted([j for j in frames if j != k])
        if trial.errors.max() <= tolerance:
            frames, best = [j for j in frames if j != k], trial
    frames, best = _merge(frames, best, fitted, tolerance)
    if best.errors.max() > tolerance:  # every frame a key: the track itself, exactly
        best = Keys(np.arange(F), points.copy(), tension.copy(), normal.copy(), np.zeros(F))
    return best
