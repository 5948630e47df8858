"""Poses and keyframes: what moves in an animation, as functions of time.

The interpolation rules are those of docs/method.md §Keyframes and animation.

A :class:`Pose` is the geometry of one frame: control points, and the tension and normal of each
interpolating vertex (in the order of ``mesh.interpolating``). :class:`Keyframes` interpolates
poses held at key times, per parameter, and per segment: the segment from key ``i`` to key
``i + 1`` uses key ``i``'s method (the last key's is kept but unused):

- points: linear, or a smooth cubic Hermite segment whose end tangents are Catmull-Rom
  (time-aware, ``m_i = (p_{i+1} - p_{i-1}) / (t_{i+1} - t_{i-1})``; one-sided at the ends). At a
  key whose other segment is linear the cubic takes that line's slope instead
  (``(p_i - p_{i-1}) / (t_i - t_{i-1})`` before it, ``(p_{i+1} - p_i) / (t_{i+1} - t_i)``
  after it), so a cubic segment joins a linear one C1; every key is C0 (each segment
  interpolates both its keys);
- normals: as angles (the same scheme on the angle in radians, so a key at 3 rad and one at
  -3 rad really turn through 6 rad: write the angles you mean);
- tensions: in log space (the same scheme on ``log(tension)``), so halving and doubling are
  symmetric and tension stays positive.

Both schemes are linear in the key values with weights that sum to one, so interpolating
keyframes and then subdividing equals subdividing the keys and then interpolating (for fixed
tension and normal). Outside ``[t_first, t_last]`` the first or last pose is held.

A *scripted* animation is any Python function of time returning a :class:`Pose` (or a
``(points, tension, normal)`` tuple); :func:`poses_at` samples either kind.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from jaxtyping import Float, Real

from diffffd._deprecate import record_alias
from diffffd._errors import KeyframeError
from diffffd._mesh import TENSION_RULE, ControlMesh, tension_ok
from diffffd._typing import AnyArray, ArrayInput

__all__ = [
    "Pose",
    "Keyframe",
    "Keyframes",
    "PoseBatch",
    "poses_at",
    "rest_pose",
    "frame_times",
    "check_frame_count",
    "MAX_FRAMES",
]

_METHODS = ("linear", "cubic")


def _check_method(value, what: str, *, none: bool = False) -> None:
    """Raise KeyframeError unless ``value`` is one of the methods (or None, with ``none``)."""
    if none and value is None:
        return
    if not isinstance(value, str) or value not in _METHODS:
        also = " or None" if none else ""
        raise KeyframeError(f"{what} must be one of {_METHODS}{also}; got {value!r:.80}.")


@dataclass(frozen=True, eq=False)
class Pose:
    """A pose, the one record of diffffd for "the geometry at a time": control points, the
    tension and normal of each interpolating vertex (in the order of ``mesh.interpolating``),
    and, where the pose is a key or a scene's pose, its time, the interpolation from it to the
    next and any further fields a file gave it.

    Every field is optional: a ``None`` ``points``/``tension``/``normal`` means the mesh's own
    (:meth:`filled` puts them in), a ``None`` ``time`` an untimed pose, a ``None`` ``method``
    the method of the :class:`Keyframes` or of the scene's playback. :class:`Keyframes` takes
    poses with a time as its keys; :class:`~diffffd._scene.Scene` holds them as its poses;
    :meth:`PoseBatch.__getitem__` gives them back (float64 NumPy arrays, no time).

    Attributes:
        points: ``(n, 2)`` control points in pixels, or ``None``.
        tension: ``(k,)`` tension per interpolating vertex, or ``None``.
        normal: ``(k,)`` normal angle per interpolating vertex (radians), or ``None``.
        time: seconds, or ``None``.
        method: ``"cubic"`` or ``"linear"``, the interpolation of the segment that starts at
            this pose, or ``None``.
        extra: further fields kept verbatim (a scene file's extension keys, an editor's notes).

    Examples:
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Pose
        >>> points = np.array([[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]])
        >>> mesh = ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> key = Pose(points + [2.0, 0.0], time=1.0, method="linear")
        >>> key.time, key.method, key.tension is None
        (1.0, 'linear', True)
        >>> full = key.filled(mesh)  # the mesh's own tension and normal put in
        >>> full.points[4].tolist(), full.tension.shape
        ([9.5, 7.5], (0,))
    """

    points: Real[AnyArray, "n 2"] | ArrayInput | None = None
    tension: Real[AnyArray, " k"] | ArrayInput | None = None
    normal: Real[AnyArray, " k"] | ArrayInput | None = None
    time: float | int | np.number | None = None
    # ``str | None``, annotated loosely so that the checks of Keyframes and Scene say what is
    # wrong with a bad value (naming the key or pose) rather than a bare type error.
    method: Any = None
    extra: Mapping[str, Any] = field(default_factory=dict)

    def filled(self, mesh: ControlMesh, *, where: str = "pose") -> Pose:
        """This pose checked against ``mesh``, with the mesh's own points, tension and normal
        where it has none (float64 arrays); ``time``, ``method`` and ``extra`` kept.

        Raises:
            KeyframeError: shapes that do not match the mesh, non-finite values, or a tension
                outside its range (the message starts with ``where``).
        """
        p = _check_pose(mesh, self.points, self.tension, self.normal, where)
        return Pose(p.points, p.tension, p.normal, self.time, self.method, self.extra)


@dataclass(frozen=True, eq=False)
class PoseBatch:
    """Poses at ``T`` times: ``points (T, n, 2)``, ``tension (T, k)``, ``normal (T, k)``.

    ``batch[i]`` is frame ``i``'s :class:`Pose` (with its time).

    Examples:
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Keyframes, Pose
        >>> points = np.array([[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]])
        >>> mesh = ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> keys = Keyframes(mesh, [Pose(points, time=0.0), Pose(points + 2.0, time=1.0)])
        >>> batch = keys.sample([0.0, 0.5])
        >>> len(batch), batch.points.shape, batch[1].time, batch[1].points[0].tolist()
        (2, (2, 5, 2), 0.5, [1.0, 1.0])
    """

    times: Float[np.ndarray, " T"]
    points: Float[np.ndarray, "T n 2"]
    tension: Float[np.ndarray, "T k"]
    normal: Float[np.ndarray, "T k"]

    def __len__(self) -> int:
        return int(self.times.shape[0])

    def __getitem__(self, i: int) -> Pose:
        return Pose(self.points[i], self.tension[i], self.normal[i], time=float(self.times[i]))


def _keyframe(
    time: float | int | np.number,
    points: Real[AnyArray, "n 2"] | ArrayInput,
    tension: Real[AnyArray, " k"] | ArrayInput | None = None,
    normal: Real[AnyArray, " k"] | ArrayInput | None = None,
    method: str | None = None,
) -> Pose:
    return Pose(points, tension, normal, time=time, method=method)


Keyframe = record_alias(
    "Keyframe",
    Pose,
    _keyframe,
    "diffffd.Keyframe(time, points, tension, normal, method) is deprecated; use "
    "diffffd.Pose(points, tension, normal, time=time, method=method).",
    """Deprecated: a :class:`Pose` held at ``time``. ``Keyframe(time, points, tension, normal,
    method)`` returns ``Pose(points, tension, normal, time=time, method=method)`` (with a
    :class:`DeprecationWarning`); ``isinstance(x, Keyframe)`` is ``isinstance(x, Pose)``.

    Examples:
        >>> import warnings
        >>> from diffffd import Keyframe
        >>> with warnings.catch_warnings():
        ...     warnings.simplefilter("ignore", DeprecationWarning)
        ...     key = Keyframe(0.5, [[0.0, 0.0]])
        >>> type(key).__name__, key.time, isinstance(key, Keyframe)
        ('Pose', 0.5, True)
    """,
)


def rest_pose(mesh: ControlMesh) -> Pose:
    """The mesh's own pose (its points, tension and normal)."""
    return Pose(np.array(mesh.points), np.array(mesh.tension), np.array(mesh.normal))


def _check_pose(mesh: ControlMesh, points, tension, normal, where: str) -> Pose:
    n, k = mesh.n_points, len(mesh.interpolating)
    try:
        p = np.array(mesh.points if points is None else points, dtype=np.float64)
    except (TypeError, ValueError):
        raise KeyframeError(f"{where}: `points` must be numeric with shape ({n}, 2).") from None
    if p.shape != (n, 2):
        raise KeyframeError(
            f"{where}: `points` has shape {p.shape} but the mesh has {n} control points; "
            f"expected ({n}, 2)."
        )
    if not np.isfinite(p).all():
        i = int(np.flatnonzero(~np.isfinite(p).all(axis=1))[0])
        raise KeyframeError(f"{where}: point {i} is not finite ({tuple(p[i])}).")
    out = []
    for name, val, own in (("tension", tension, mesh.tension), ("normal", normal, mesh.normal)):
        v = np.array(own if val is None else val, dtype=np.float64)
        if v.ndim == 0:
            v = np.full(k, float(v))
        if v.shape != (k,):
            raise KeyframeError(
                f"{where}: `{name}` has shape {v.shape}; expected ({k},), one entry per "
                "interpolating vertex in the order of `mesh.interpolating`."
            )
        if not np.isfinite(v).all():
            j = int(np.flatnonzero(~np.isfinite(v))[0])
            raise KeyframeError(f"{where}: {name} entry {j} is not finite.")
        out.append(v)
    if not tension_ok(out[0]).all():
        j = int(np.flatnonzero(~tension_ok(out[0]))[0])
        raise KeyframeError(f"{where}: tension entry {j} is {out[0][j]}; {TENSION_RULE}.")
    return Pose(p, out[0], out[1])


def hermite_weights(
    key_times: Float[AnyArray, " K"],
    times: Float[AnyArray, " T"],
    method: str | Sequence[str],
) -> Float[np.ndarray, "T K"]:
    """Weights ``W (T, K)`` such that the interpolant at ``times`` is ``W @ key_values``.

    ``method`` is one method for every segment, or one per key (``K`` of them): the segment
    from key ``i`` to ``i + 1`` uses ``method[i]`` (see the module docstring for the tangents
    of a cubic segment next to a linear one). Rows sum to one; a key's value is reproduced
    exactly at its time.
    """
    kt = np.asarray(key_times, dtype=np.float64)
    t = np.clip(np.asarray(times, dtype=np.float64), kt[0], kt[-1])
    K = kt.size
    methods = [method] * K if isinstance(method, str) else list(method)
    if len(methods) != K or any(m not in _METHODS for m in methods):
        raise KeyframeError(
            f"`method` must be one of {_METHODS} or a list of them, one per key ({K}); got "
            f"{method!r:.80}."
        )
    W = np.zeros((t.size, K))
    if K == 1:
        W[:, 0] = 1.0
        return W
    linear = np.array([m == "linear" for m in methods])
    seg = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, K - 2)
    t0, t1 = kt[seg], kt[seg + 1]
    h = t1 - t0
    u = (t - t0) / h
    rows = np.arange(t.size)
    lin = linear[seg]
    # Linear segments.
    r, s, uu = rows[lin], seg[lin], u[lin]
    W[r, s] += 1 - uu
    W[r, s + 1] += uu
    # Cubic segments: the Hermite basis.
    cub = ~lin
    r, s, uu, hh = rows[cub], seg[cub], u[cub], h[cub]
    h00 = 2 * uu**3 - 3 * uu**2 + 1
    h10 = uu**3 - 2 * uu**2 + uu
    h01 = -2 * uu**3 + 3 * uu**2
    h11 = uu**3 - uu**2
    W[r, s] += h00
    W[r, s + 1] += h01
    # Tangent at key j as weights over keys: (p_hi - p_lo) / (t_hi - t_lo); Catmull-Rom
    # (lo, hi) = (j - 1, j + 1), one-sided at the ends, and at a key whose other segment is
    # linear the slope of that line.
    lo_a = np.maximum(s - 1, 0)
    hi_a = s + 1
    hi_a = np.where((s >= 1) & linear[np.maximum(s - 1, 0)], s, hi_a)
    e = s + 1
    lo_b = e - 1
    hi_b = np.minimum(e + 1, K - 1)
    lo_b = np.where((e <= K - 2) & linear[e], e, lo_b)
    for lo, hi, hb in ((lo_a, hi_a, h10), (lo_b, hi_b, h11)):
        scale = hb * hh / (kt[hi] - kt[lo])
        np.add.at(W, (r, hi), scale)
        np.add.at(W, (r, lo), -scale)
    return W


class Keyframes:
    """Poses held at key times, interpolated per parameter (see the module docstring).

    Args:
        mesh: the control mesh the poses belong to (for shapes and default tags).
        keys: :class:`Pose` objects with a ``time`` (or dicts with ``time``, ``points``, and
            optional ``tension`` / ``normal`` / ``method``), with strictly increasing times; a
            key without ``points`` (``tension``, ``normal``) takes the mesh's own.
        method: ``"cubic"`` (default, Catmull-Rom tangents) or ``"linear"``: the method of
            every key that names none.
        methods: optional, one method per key (``"linear"`` or ``"cubic"``): key ``i``'s is
            the interpolation from key ``i`` to key ``i + 1`` (the last key's is unused); it
            overrides the keys' own ``method``.

    Attributes:
        methods: the method of each key, resolved (``methods``, else the key's own, else
            ``method``).

    Raises:
        KeyframeError: out-of-order or duplicate times, a pose that does not match the mesh, an
            unknown method, or ``methods`` of the wrong length; the message names the key.

    Examples:
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Keyframes, Pose
        >>> points = np.array([[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]])
        >>> mesh = ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> keys = [Pose(points, time=0.0), Pose(points + [4.0, 0.0], time=1.0)]
        >>> poses = Keyframes(mesh, keys, method="linear").sample([0.0, 0.5, 1.0])
        >>> poses.points.shape  # (T, n, 2)
        (3, 5, 2)
        >>> print(poses.points[:, 4])  # the centre vertex slides right
        [[ 7.5  7.5]
         [ 9.5  7.5]
         [11.5  7.5]]

        Linear from the first key to the second, cubic from the second to the third:

        >>> keys.append(Pose(points, time=2.0))
        >>> Keyframes(mesh, keys, methods=["linear", "cubic", "cubic"]).methods
        ('linear', 'cubic', 'cubic')
    """

    def __init__(
        self,
        mesh: ControlMesh,
        keys: Sequence[Pose | dict],
        *,
        method: str = "cubic",
        methods: Sequence[str] | None = None,
    ):
        _check_method(method, "`method`")
        if len(keys) == 0:
            raise KeyframeError("`keys` is empty; give at least one keyframe.")
        if methods is not None:
            if isinstance(methods, str) or not isinstance(methods, Sequence):
                raise KeyframeError(
                    f"`methods` must be a list of methods ({_METHODS}), one per key; got "
                    f"{methods!r:.80} (for one method for every key, use `method=`)."
                )
            if len(methods) != len(keys):
                raise KeyframeError(
                    f"`methods` has {len(methods)} entries but there are {len(keys)} keys; give "
                    "one per key (key i's is the interpolation from key i to key i + 1)."
                )
        times, poses, resolved, keys_in = [], [], [], []
        for i, key in enumerate(keys):
            if isinstance(key, dict):
                unknown = set(key) - {"time", "points", "tension", "normal", "method"}
                if unknown or "time" not in key or "points" not in key:
                    raise KeyframeError(
                        f"key {i}: a keyframe needs `time` and `points` (optional `tension`, "
                        f"`normal`, `method`); got fields {sorted(key)}."
                    )
                key = Pose(**key)
            elif not isinstance(key, Pose):
                raise KeyframeError(
                    f"key {i} must be a diffffd.Pose with a time (or a dict with `time` and "
                    f"`points`); got {type(key).__name__}."
                )
            if key.time is None:
                raise KeyframeError(f"key {i} has no `time`; give every key a time (seconds).")
            try:
                t = float(key.time)
            except (TypeError, ValueError):
                raise KeyframeError(
                    f"key {i}: `time` must be a number; got {key.time!r}."
                ) from None
            if not np.isfinite(t):
                raise KeyframeError(f"key {i}: `time` must be finite; got {t}.")
            if times and t <= times[-1]:
                what = "duplicates" if t == times[-1] else "comes before"
                raise KeyframeError(
                    f"key {i} at time {t:g} {what} key {i - 1} at time {times[-1]:g}; key times "
                    "must be strictly increasing."
                )
            own = getattr(key, "method", None)
            _check_method(own, f"key {i}: `method`", none=True)
            m = own if own is not None else method
            if methods is not None:
                m = methods[i]
                _check_method(m, f"key {i}: methods[{i}]")
            times.append(t)
            resolved.append(m)
            keys_in.append(key)
            poses.append(_check_pose(mesh, key.points, key.tension, key.normal, f"key {i}"))
        self.mesh = mesh
        #: The method of keys that name none (the ``method`` argument).
        self.method = method
        self.methods: tuple[str, ...] = tuple(resolved)
        self.times = np.asarray(times)
        #: The checked keys (float64 arrays, tension, normal and method filled in), e.g. to
        #: write them to a scene file that replays exactly these keyframes.
        self.keys = tuple(
            Pose(p.points, p.tension, p.normal, time=t, method=m, extra=key.extra)
            for t, p, m, key in zip(times, poses, resolved, keys_in, strict=True)
        )
        self._points = np.stack([p.points for p in poses])
        self._log_tension = np.log(np.stack([p.tension for p in poses]))
        self._normal = np.stack([p.normal for p in poses])

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0])

    def __len__(self) -> int:
        return int(self.times.size)

    def sample(self, times: float | int | Real[AnyArray, " T"] | ArrayInput) -> PoseBatch:
        """Interpolated poses at ``times`` ``(T,)`` (held constant outside the key range)."""
        t = np.atleast_1d(np.asarray(times, dtype=np.float64))
        W = hermite_weights(self.times, t, self.methods)
        return PoseBatch(
            times=t,
            points=np.einsum("tk,knd->tnd", W, self._points),
            tension=np.exp(W @ self._log_tension),
            normal=W @ self._normal,
        )

    def __call__(self, time: float | int) -> Pose:
        return self.sample([time])[0]


def poses_at(
    mesh: ControlMesh,
    source: Keyframes | Callable[[float], Pose | tuple],
    times: float | int | Real[AnyArray, " T"] | ArrayInput,
) -> PoseBatch:
    """Sample a keyframed or scripted animation at ``times``.

    ``source`` is :class:`Keyframes` or any function of time returning a :class:`Pose` or a
    ``(points, tension, normal)`` tuple (``tension``/``normal`` may be ``None`` for the mesh's).

    Examples:
        A scripted animation, the mesh sliding right one pixel per second:

        >>> import numpy as np
        >>> from diffffd import ControlMesh, poses_at
        >>> points = np.array([[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]])
        >>> mesh = ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> poses = poses_at(mesh, lambda t: (points + [t, 0.0], None, None), [0.0, 1.0, 2.0])
        >>> print(poses.times, poses.points[:, 4, 0])
        [0. 1. 2.] [7.5 8.5 9.5]
    """
    t = np.atleast_1d(np.asarray(times, dtype=np.float64))
    if isinstance(source, Keyframes):
        return source.sample(t)
    if not callable(source):
        raise KeyframeError("`source` must be Keyframes or a function of time returning a pose.")
    poses = []
    for i, ti in enumerate(t.tolist()):
        p = source(ti)
        if isinstance(p, Pose):
            p = (p.points, p.tension, p.normal)
        if not isinstance(p, tuple) or len(p) != 3:
            raise KeyframeError(
                f"scripted pose at time {ti:g} (frame {i}) must be a Pose or a (points, tension, "
                f"normal) tuple; got {type(p).__name__}."
            )
        poses.append(_check_pose(mesh, *p, f"scripted pose at time {ti:g} (frame {i})"))
    return PoseBatch(
        times=t,
        points=np.stack([p.points for p in poses]),
        tension=np.stack([p.tension for p in poses]),
        normal=np.stack([p.normal for p in poses]),
    )


def frame_times(
    duration: float | int, fps: float | int, *, start: float | int = 0.0
) -> Float[np.ndarray, " T"]:
    """Times ``start + i / fps`` of the frames of an animation lasting ``duration`` seconds.

    Both ends are included: ``T = floor(duration * fps) + 1`` frames (one frame for a
    duration of 0), so a keyframed animation shows its last key.

    Examples:
        >>> from diffffd import frame_times
        >>> print(frame_times(1.0, 4))
        [0.   0.25 0.5  0.75 1.  ]
        >>> print(frame_times(0.5, 2, start=3.0))
        [3.  3.5]
    """
    for name, value in (("duration", duration), ("fps", fps), ("start", start)):
        if not isinstance(value, int | float | np.number) or not math.isfinite(value):
            raise KeyframeError(f"`{name}` must be a finite number; got {value!r}.")
    if fps <= 0:
        raise KeyframeError(f"`fps` must be positive; got {fps}.")
    if duration < 0:
        raise KeyframeError(f"`duration` must be >= 0 seconds; got {duration}.")
    n = math.floor(duration * fps + 1e-9) + 1
    check_frame_count(n, f"{duration:g} s at {fps:g} fps")
    return start + np.arange(n) / float(fps)


#: At most this many frames in one animation (about 70 minutes at 24 fps); more is taken for a
#: mistake in the key times (e.g. milliseconds given as seconds).
MAX_FRAMES = 100_000


def check_frame_count(n: int, how: str) -> None:
    """Refuse an animation of more than :data:`MAX_FRAMES` frames before allocating anything.

    Raises:
        KeyframeError: naming the count and ``how`` it arose (``"1e+09 s at 24 fps"``).
    """
    if n > MAX_FRAMES:
        raise KeyframeError(
            f"the animation would have {n} frames ({how}); at most {MAX_FRAMES} are allowed. "
            "Check the key times (seconds, not milliseconds or frames), or give a shorter "
            "duration or a lower fps."
        )
