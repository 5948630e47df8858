"""Scenes: a mesh, the image it deforms, its poses and how they play (docs/file-format.md).

A :class:`Scene` is what a scene file holds, in memory: the :class:`~diffffd._mesh.ControlMesh`,
the path of its image, the subdivision level, its poses (:class:`~diffffd._keyframes.Pose`,
every field optional) and a :class:`Playback` (fps, frame count or duration, background,
antialiasing, interpolation). It lives on the animation floor, so the renderer of films, the
editor and the command layer share one type; :mod:`diffffd._io.meshfile` only reads and writes
it.

Examples:
    >>> import numpy as np
    >>> from diffffd import ControlMesh, Playback, Pose, Scene
    >>> points = np.array([[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]])
    >>> mesh = ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    >>> scene = Scene(mesh, poses=[Pose(time=0.0), Pose(points + [3.0, 0.0], time=1.0)],
    ...               playback=Playback(fps=4, method="linear"))
    >>> keys = scene.keyframes()  # the playback's method
    >>> keys.methods, float(keys.duration)
    (('linear', 'linear'), 1.0)
    >>> print(playback_times(keys, scene.playback))
    [0.   0.25 0.5  0.75 1.  ]
    >>> scene.pose(-1).points[4].tolist()
    [10.5, 7.5]
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from jaxtyping import Float, Real

from diffffd._deprecate import record_alias
from diffffd._errors import KeyframeError, MeshError
from diffffd._keyframes import Keyframes, Pose, check_frame_count, frame_times
from diffffd._mesh import TENSION_RULE, ControlMesh, tension_ok
from diffffd._typing import AnyArray, ArrayInput

__all__ = [
    "Playback",
    "Scene",
    "ScenePose",
    "keyframes_from_scene",
    "playback_times",
    "scene_pose",
    "PLAYBACK_KEYS",
    "POSE_KEYS",
    "METHODS",
    "MAX_LEVELS",
]

#: Subdivision levels a scene may ask for.
MAX_LEVELS = _MAX_LEVELS = 8
#: The fields of a :class:`Playback` (and of a scene file's ``"playback"`` object).
PLAYBACK_KEYS = _PLAYBACK_KEYS = ("fps", "frames", "duration", "background", "antialias", "method")
#: Pose interpolation methods.
METHODS = _METHODS = ("cubic", "linear")
#: The fields of a pose object in a scene file (others are kept in ``Pose.extra``).
POSE_KEYS = _POSE_KEYS = ("time", "points", "tension", "normal", "method")


def _scene_pose(
    time: float | int | np.number | None = None,
    points: Real[AnyArray, "n 2"] | ArrayInput | None = None,
    tension: Real[AnyArray, " k"] | ArrayInput | None = None,
    normal: Real[AnyArray, " k"] | ArrayInput | None = None,
    extra: Mapping[str, Any] | None = None,
    method: str | None = None,
) -> Pose:
    return Pose(points, tension, normal, time=time, method=method, extra=dict(extra or {}))


ScenePose = record_alias(
    "ScenePose",
    Pose,
    _scene_pose,
    "diffffd.ScenePose(time=..., points=..., ...) is deprecated; use "
    "diffffd.Pose(points, tension, normal, time=..., method=..., extra=...).",
    """Deprecated: one pose of a scene is a :class:`~diffffd._keyframes.Pose`.
    ``ScenePose(time=..., points=..., ...)`` returns the :class:`Pose` with those fields (with a
    :class:`DeprecationWarning`); ``isinstance(x, ScenePose)`` is ``isinstance(x, Pose)``.

    Examples:
        >>> import warnings
        >>> from diffffd import ScenePose
        >>> with warnings.catch_warnings():
        ...     warnings.simplefilter("ignore", DeprecationWarning)
        ...     pose = ScenePose(time=1.0)
        >>> type(pose).__name__, pose.time, pose.points, isinstance(pose, ScenePose)
        ('Pose', 1.0, None, True)
    """,
)


def _is_number(v: Any) -> bool:
    return not isinstance(v, bool) and isinstance(v, int | float | np.integer | np.floating)


@dataclass(frozen=True)
class Playback:
    """How a scene's poses play back as an animation (format 1.1, ``"playback"``), so that
    ``diffffd animate scene.json`` replays a film frame for frame.

    Frame ``i`` is at ``t0 + i / fps`` (``t0``: the first pose's time), for ``frames`` frames;
    without ``frames``, ``floor(duration * fps) + 1`` frames (both ends), and without
    ``duration`` up to the last pose.

    Attributes:
        fps: frames per second, ``0 < fps <= 1000``.
        frames: frame count ``>= 1``, or ``None``.
        duration: seconds from the first pose, ``>= 0``, or ``None`` (to the last pose).
        background: what shows outside the object: ``None`` (black, or transparent with
            alpha), a number in [0, 1] for every channel, a tuple of channel values in [0, 1],
            or ``"source"`` (the scene's own image as backdrop).
        antialias: samples per pixel and axis, ``1`` (off) to ``16``.
        method: pose interpolation, ``"cubic"`` or ``"linear"``, after every pose that names
            no ``method`` of its own.

    Raises:
        KeyframeError: a value outside its range (the message names the field).

    Examples:
        >>> from diffffd import Playback
        >>> Playback(fps=12, frames=48, background="source", antialias=True)
        Playback(fps=12.0, frames=48, duration=None, background='source', antialias=3, method='cubic')
        >>> Playback(fps=0)
        Traceback (most recent call last):
        ...
        diffffd._errors.KeyframeError: playback `fps` must be a number in (0, 1000]; got 0.
    """

    # (Annotations are loose on purpose: __post_init__ checks every value and says what is
    # wrong, with the field's name, rather than a bare type error.)
    fps: float | int = 24.0
    frames: int | None = None
    duration: float | int | None = None
    background: Any = None
    antialias: int | bool = 1
    method: str = "cubic"

    def __post_init__(self):
        fps = self.fps
        if not _is_number(fps) or not (math.isfinite(fps) and 0 < fps <= 1000):
            raise KeyframeError(f"playback `fps` must be a number in (0, 1000]; got {fps!r}.")
        object.__setattr__(self, "fps", float(fps))
        f = self.frames
        if f is not None:
            if isinstance(f, bool) or not isinstance(f, int | np.integer) or f < 1:
                raise KeyframeError(f"playback `frames` must be an integer >= 1; got {f!r}.")
            object.__setattr__(self, "frames", int(f))
        d = self.duration
        if d is not None:
            if not _is_number(d) or not (math.isfinite(d) and d >= 0):
                raise KeyframeError(
                    f"playback `duration` must be a finite number of seconds >= 0; got {d!r}."
                )
            object.__setattr__(self, "duration", float(d))
        object.__setattr__(self, "background", _check_background(self.background))
        a = self.antialias
        if isinstance(a, bool):
            a = 3 if a else 1
        if not isinstance(a, int | np.integer) or not 1 <= a <= 16:
            raise KeyframeError(
                f"playback `antialias` must be a sample count per axis in [1, 16] (1: off); "
                f"got {self.antialias!r}."
            )
        object.__setattr__(self, "antialias", int(a))
        if self.method not in _METHODS:
            raise KeyframeError(
                f"playback `method` must be one of {', '.join(_METHODS)}; got {self.method!r}."
            )


def _check_background(bg: Any) -> float | tuple[float, ...] | str | None:
    """A valid background value of :class:`Playback` (raises KeyframeError)."""
    if bg is None or bg == "source":
        return bg
    fix = (
        'use a number in [0, 1], a list of channel values in [0, 1] (1 to 4 of them), "source" '
        "or null"
    )
    if isinstance(bg, str):
        raise KeyframeError(f"playback `background` {bg!r} is not understood; {fix}.")
    if _is_number(bg):
        vals = [bg]
    elif isinstance(bg, list | tuple | np.ndarray) and all(_is_number(v) for v in bg):
        vals = list(bg)
    else:
        raise KeyframeError(f"playback `background` {bg!r} is not understood; {fix}.")
    vals = [float(v) for v in vals]
    if not 1 <= len(vals) <= 4 or not all(math.isfinite(v) and 0 <= v <= 1 for v in vals):
        raise KeyframeError(f"playback `background` {bg!r} is out of range; {fix}.")
    return vals[0] if _is_number(bg) else tuple(vals)


def _as_pose(p: Any, i: int) -> Pose:
    """A :class:`Pose` from a Pose, a pose-shaped object or a plain dict."""
    if isinstance(p, Pose):
        return p
    if isinstance(p, Mapping):
        d = dict(p)
        extra = dict(d.pop("extra", {}) or {})
        fields = {key: d.pop(key) for key in _POSE_KEYS if key in d}
        extra.update(d)  # other keys are extension fields, as in a file
        return Pose(**fields, extra=extra)
    if all(hasattr(p, name) for name in ("points", "tension", "normal")):
        # Anything shaped like a pose (an editor's key, another library's record).
        return Pose(
            p.points,
            p.tension,
            p.normal,
            time=getattr(p, "time", None),
            method=getattr(p, "method", None),
        )
    raise KeyframeError(
        f"poses[{i}] must be a diffffd.Pose, or a dict with any of time, "
        f"points, tension, normal, method; got {type(p).__name__}."
    )


@dataclass(frozen=True, eq=False)
class Scene:
    """A mesh, the image it deforms, a subdivision level, a list of poses and how they play.

    Attributes:
        mesh: the control mesh.
        image: path of the source image (absolute after :func:`load_scene`, resolved against
            the scene file's folder), or ``None``.
        levels: subdivision levels, ``0 <= levels <= 8``.
        poses: the poses, in file order (no ordering is imposed here; keyframe code checks
            times). Given as :class:`~diffffd.Pose` objects (every field optional) or plain
            dicts (``{"time": 0.0, "points": ...}``); stored as Pose.
        metadata: free-form JSON-compatible mapping, kept verbatim.
        playback: how the poses play as an animation (:class:`Playback`), or ``None`` (the
            defaults of ``diffffd animate``).

    Raises:
        MeshError: ``mesh`` is not a ControlMesh or ``levels`` is invalid.
        KeyframeError: a pose's arrays do not match the mesh, or are not finite, or a tension
            is outside [1e-3, 1e3], or its ``method`` is not ``"cubic"``, ``"linear"`` or
            ``None``; ``playback`` is not a Playback (or a dict of its fields).

    Examples:
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Pose, Scene
        >>> mesh = ControlMesh([[0, 0], [9, 0], [0, 9]], [[0, 1, 2]])
        >>> scene = Scene(mesh, image="tri.png", levels=2,
        ...               poses=[{"time": 0.0}, Pose(mesh.points + 1.0, time=0.5)])
        >>> [type(p).__name__ for p in scene.poses], scene.poses[1].time
        (['Pose', 'Pose'], 0.5)
        >>> scene.pose(0).points.tolist()  # the mesh's own points where the pose has none
        [[0.0, 0.0], [9.0, 0.0], [0.0, 9.0]]
    """

    mesh: ControlMesh
    image: Path | str | os.PathLike | None = None
    levels: int = 3
    poses: Sequence[Pose | Mapping[str, Any] | object] = ()
    metadata: Mapping[str, Any] = field(default_factory=dict)
    playback: Playback | Mapping[str, Any] | None = None

    def __post_init__(self):
        if not isinstance(self.mesh, ControlMesh):
            raise MeshError(
                f"`mesh` must be a diffffd.ControlMesh; got {type(self.mesh).__name__}."
            )
        lv = self.levels
        if isinstance(lv, bool) or not isinstance(lv, (int, np.integer)) or not 0 <= lv <= 8:
            raise MeshError(f"`levels` must be an integer in [0, {_MAX_LEVELS}]; got {lv!r}.")
        object.__setattr__(self, "levels", int(lv))
        if self.image is not None:
            object.__setattr__(self, "image", Path(self.image))
        poses = tuple(_as_pose(p, i) for i, p in enumerate(self.poses))
        n, k = self.mesh.n_points, len(self.mesh.interpolating)
        for i, p in enumerate(poses):
            for name, arr, shape in (
                ("points", p.points, (n, 2)),
                ("tension", p.tension, (k,)),
                ("normal", p.normal, (k,)),
            ):
                if arr is None:
                    continue
                try:
                    a = np.asarray(arr, dtype=np.float64)
                except (TypeError, ValueError):
                    raise KeyframeError(
                        f"poses[{i}].{name} must be numbers of shape {shape}."
                    ) from None
                if a.shape != shape:
                    raise KeyframeError(
                        f"poses[{i}].{name} has shape {a.shape}; the mesh needs {shape}."
                    )
                if not np.isfinite(a).all():
                    raise KeyframeError(
                        f"poses[{i}].{name} has non-finite values (NaN or infinity); give "
                        "finite numbers."
                    )
            if p.tension is not None and not tension_ok(p.tension).all():
                j = int(np.flatnonzero(~tension_ok(p.tension))[0])
                raise KeyframeError(
                    f"poses[{i}].tension[{j}] is {np.asarray(p.tension)[j]}; {TENSION_RULE}."
                )
            if p.time is not None and not (_is_number(p.time) and math.isfinite(p.time)):
                raise KeyframeError(f"poses[{i}].time must be a finite number; got {p.time!r}.")
            if p.method is not None and (not isinstance(p.method, str) or p.method not in _METHODS):
                raise KeyframeError(
                    f"poses[{i}].method must be one of {', '.join(_METHODS)} (the interpolation "
                    f"from this pose to the next) or None; got {p.method!r:.80}."
                )
        object.__setattr__(self, "poses", poses)
        object.__setattr__(self, "metadata", dict(self.metadata))
        pb = self.playback
        if isinstance(pb, Mapping):
            unknown = set(pb) - set(_PLAYBACK_KEYS)
            if unknown:
                raise KeyframeError(
                    f"`playback` has unknown fields {sorted(unknown)}; expected some of "
                    f"{', '.join(_PLAYBACK_KEYS)}."
                )
            pb = Playback(**pb)
        if pb is not None and not isinstance(pb, Playback):
            raise KeyframeError(
                f"`playback` must be a Playback, a dict of its fields or None; got "
                f"{type(pb).__name__}."
            )
        object.__setattr__(self, "playback", pb)

    def pose(self, index: int | None = None) -> Pose:
        """Pose ``index`` (default: the last; the rest pose when the scene has none) with the
        mesh's own points, tension and normal where it has none (see :func:`scene_pose`)."""
        return scene_pose(self, index)

    def keyframes(
        self, *, method: str | None = None, spacing: float | int | None = None
    ) -> Keyframes:
        """The poses as :class:`~diffffd._keyframes.Keyframes` (see
        :func:`keyframes_from_scene`); ``method`` defaults to the playback's (else cubic)."""
        if method is None:
            method = self.playback.method if self.playback is not None else "cubic"
        return keyframes_from_scene(self, method=method, spacing=spacing)


def keyframes_from_scene(
    scene: Scene, *, method: str = "cubic", spacing: float | int | None = None
) -> Keyframes:
    """:class:`~diffffd._keyframes.Keyframes` of the poses of a scene
    (:class:`Scene`).

    Every pose becomes a key at its ``time``; a pose without ``points`` (``tension``,
    ``normal``) takes the mesh's own, one without ``method`` the ``method`` given here. Either
    every pose has a time, or none has: then pose ``i`` is put at ``i * spacing`` seconds
    (``spacing`` must be given, except for a single pose, which is put at 0).

    Args:
        scene: a scene with ``mesh`` and ``poses`` (each with ``time``, ``points``,
            ``tension``, ``normal``, any of them ``None``).
        method: ``"cubic"`` (Catmull-Rom) or ``"linear"``, see :class:`Keyframes`: the
            interpolation after each pose that names none (a pose's own ``method`` wins).
        spacing: seconds between poses that have no times.

    Raises:
        KeyframeError: no poses; some poses with and some without a time; no times and no
            ``spacing``; times not strictly increasing; poses that do not match the mesh. The
            message names the pose (``poses[i]``, its index in the scene file).

    Examples:
        >>> from diffffd import ControlMesh, Scene, keyframes_from_scene
        >>> mesh = ControlMesh([[0, 0], [9, 0], [0, 9]], [[0, 1, 2]])
        >>> untimed = Scene(mesh, poses=[{}, {"points": mesh.points + 2.0}])
        >>> keys = keyframes_from_scene(untimed, method="linear", spacing=0.5)
        >>> keys.times.tolist(), keys(0.25).points[0].tolist()
        ([0.0, 0.5], [1.0, 1.0])
    """
    if not isinstance(scene, Scene):
        raise KeyframeError(f"`scene` must be a diffffd.Scene; got {type(scene).__name__}.")
    mesh, poses = scene.mesh, scene.poses
    if not poses:
        raise KeyframeError(
            "the scene has no poses to animate; add poses with a `time` (seconds) each."
        )
    timed = [p.time is not None for p in poses]
    if any(timed) and not all(timed):
        i = timed.index(False)
        raise KeyframeError(
            f"poses[{i}] has no time but other poses have one; give every pose a `time` "
            "(seconds) or none."
        )
    if all(timed):
        times = [float(p.time) for p in poses]
    elif len(poses) == 1:
        times = [0.0]
    elif spacing is None:
        raise KeyframeError(
            "the scene's poses have no times; give every pose a `time` (seconds), or a "
            "spacing between poses."
        )
    else:
        if not isinstance(spacing, int | float | np.number) or not (
            math.isfinite(spacing) and spacing > 0
        ):
            raise KeyframeError(f"`spacing` must be a positive number of seconds; got {spacing!r}.")
        times = [i * float(spacing) for i in range(len(poses))]
    keys = [
        Pose(p.points, p.tension, p.normal, time=t, method=p.method, extra=p.extra)
        for t, p in zip(times, poses, strict=True)
    ]
    try:
        return Keyframes(mesh, keys, method=method)
    except KeyframeError as exc:
        # Keyframes names keys by position, which is the pose's index in the scene.
        msg = re.sub(r"\bkey (\d+)", r"poses[\1]", str(exc))
        raise KeyframeError(f"scene: {msg}") from None


def playback_times(keys: Keyframes, playback: Playback) -> Float[np.ndarray, " T"]:
    """Frame times of ``keys`` played by ``playback`` (a :class:`diffffd.Playback`).

    ``playback.frames`` frames from the first key, ``1 / fps`` apart; without ``frames``,
    :func:`frame_times` over ``playback.duration`` (default: up to the last key).

    Raises:
        KeyframeError: more than :data:`MAX_FRAMES` frames (counted before allocating).
    """
    t0 = float(keys.times[0])
    if playback.frames is not None:
        check_frame_count(playback.frames, f"frames = {playback.frames}")
        return t0 + np.arange(playback.frames) / playback.fps
    duration = keys.duration if playback.duration is None else playback.duration
    return frame_times(duration, playback.fps, start=t0)


def scene_pose(scene: Scene, index: int | None = None) -> Pose:
    """The :class:`~diffffd._keyframes.Pose` of ``scene.poses[index]`` (default: the last
    pose; the rest pose when the scene has none), missing fields taken from the mesh.

    Raises:
        KeyframeError: ``index`` out of range (the message says how many poses there are).
    """
    mesh = scene.mesh
    poses = tuple(scene.poses)
    if not poses:
        if index not in (None, 0, -1):
            raise KeyframeError(f"pose {index}: the scene has no poses (only the rest pose).")
        return Pose(np.array(mesh.points), np.array(mesh.tension), np.array(mesh.normal))
    i = len(poses) - 1 if index is None else index
    if (
        isinstance(i, bool)
        or not isinstance(i, int | np.integer)
        or not -len(poses) <= i < len(poses)
    ):
        raise KeyframeError(
            f"pose {index!r} is out of range: the scene has {len(poses)} poses "
            f"(0..{len(poses) - 1}, or negative from the end)."
        )
    p = poses[i]
    return Pose(
        np.array(mesh.points if p.points is None else p.points, np.float64),
        np.array(mesh.tension if p.tension is None else p.tension, np.float64),
        np.array(mesh.normal if p.normal is None else p.normal, np.float64),
    )
