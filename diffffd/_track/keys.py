"""Keyframes from a tracked film: the fewest keys whose playback stays near every tracked pose.

A tracked film has one pose per frame. :func:`select_keys` keeps a subset of frames as keys such
that the scene's own playback of those keys -- :class:`~diffffd._keyframes.Keyframes` with the
scene's method, cubic (Catmull-Rom Hermite) or linear, at the film's frame times -- puts every
finest limit vertex of every frame within ``tolerance`` pixels of its tracked position.

How: the first and last frames are keys; then, greedily, the frame with the largest error
becomes a key until every frame is within the tolerance; then a pruning pass drops each key
(the smallest-error neighbourhoods first) whose removal keeps every frame within it. Both
passes measure the very interpolation the scene plays, so the tolerance holds by construction
(:func:`key_errors` recomputes it). The result is small but not proven minimal (a cubic
segment depends on four keys, so the exact minimum is a combinatorial search).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from jaxtyping import Float, Int

from diffffd._keyframes import Keyframes, Pose
from diffffd._mesh import ControlMesh

__all__ = ["select_keys", "key_errors", "LimitPositions"]

#: ``limit(points (n, 2), tension (k,), normal (k,)) -> (N, 2)`` finest limit positions.
LimitPositions = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def _interpolated(mesh: ControlMesh, keys, times, points, tension, normal, method):
    poses = [
        Pose(points[i], tension[i], normal[i], time=float(times[i]), method=method) for i in keys
    ]
    return Keyframes(mesh, poses, method=method).sample(times)


def key_errors(
    mesh: ControlMesh,
    limit: LimitPositions,
    keys,
    track: tuple[np.ndarray, np.ndarray, np.ndarray],
    times: Float[np.ndarray, " F"],
    method: str = "cubic",
    tracked: np.ndarray | None = None,
) -> Float[np.ndarray, " F"]:
    """The largest distance (px) of a finest limit vertex from its tracked position, per frame,
    when only the frames ``keys`` are kept and played back with ``method``.

    ``track`` is ``(points (F, n, 2), tension (F, k), normal (F, k))``; ``tracked`` the tracked
    finest positions ``(F, N, 2)`` if already known.
    """
    points, tension, normal = track
    if tracked is None:
        tracked = np.stack([limit(points[i], tension[i], normal[i]) for i in range(len(times))])
    batch = _interpolated(mesh, sorted(keys), times, points, tension, normal, method)
    out = np.zeros(len(times))
    for i in range(len(times)):
        fin = limit(batch.points[i], batch.tension[i], batch.normal[i])
        out[i] = float(np.sqrt(np.max(np.sum((fin - tracked[i]) ** 2, axis=1))))
    return out


def select_keys(
    mesh: ControlMesh,
    limit: LimitPositions,
    track: tuple[np.ndarray, np.ndarray, np.ndarray],
    times: Float[np.ndarray, " F"],
    *,
    tolerance: float = 0.25,
    method: str = "cubic",
) -> tuple[Int[np.ndarray, " K"], Float[np.ndarray, " F"]]:
    """``(keys, errors)``: the frames kept as keys (sorted, first and last included) and the
    per-frame error of their playback (px, :func:`key_errors`), every one ``<= tolerance``.

    Examples:
        >>> import numpy as np
        >>> from diffffd import ControlMesh
        >>> mesh = ControlMesh([[0, 0], [9, 0], [0, 9]], [[0, 1, 2]])
        >>> t = np.arange(9) / 8.0
        >>> points = mesh.points[None] + 4.0 * t[:, None, None]  # a straight line in time
        >>> zeros = np.zeros((9, 0))
        >>> keys, err = select_keys(mesh, lambda p, a, b: p, (points, zeros, zeros), t,
        ...                         method="linear")
        >>> keys.tolist(), bool(err.max() < 1e-9)
        ([0, 8], True)
    """
    points, tension, normal = track
    F = len(times)
    tracked = np.stack([limit(points[i], tension[i], normal[i]) for i in range(F)])

    def errors(keys):
        return key_errors(mesh, limit, keys, track, times, method, tracked)

    keys = sorted({0, F - 1})
    err = errors(keys)
    while err.max() > tolerance and len(keys) < F:
        worst = int(np.argmax(np.where(np.isin(np.arange(F), keys), -1.0, err)))
        keys = sorted({*keys, worst})
        err = errors(keys)
    # Pruning: try to drop each inner key, where the playback is closest first.
    order = sorted(keys[1:-1], key=lambda k: err[max(k - 1, 0) : k + 2].max())
    for k in order:
        trial = [j for j in keys if j != k]
        e = errors(trial)
        if e.max() <= tolerance:
            keys, err = trial, e
    return np.asarray(keys, dtype=np.int64), err
