"""Puppets: characters of many layered parts (docs/file-format.md §Puppet scene).

A layered picture (:class:`LayeredImage`, read by :func:`diffffd.read_layers` from an
OpenRaster ``.ora`` file, a Photoshop ``.psd`` file or a folder of PNGs) is a canvas and a
stack of :class:`Layer` records, bottom first. A :class:`Puppet` is an ordered set of
:class:`Part` records, drawn bottom first: each part has its own picture (straight-alpha
RGBA), placed on the canvas at an integer ``offset``, its own control mesh (in canvas pixels),
opacity and visibility, and optionally a ``parent`` (the part it follows, see
:mod:`diffffd._rig`) and a ``clip`` (the part whose alpha it is drawn inside).
:func:`puppet_from_layers` makes one part per non-empty layer, its mesh from the layer's alpha
(:func:`~diffffd.mesh_from_image`).

A part's texture coordinates are its rest limit positions minus its ``offset`` (pixels of its
own picture); its poses are in canvas pixels. The draw order may change over time
(:class:`OrderKey`: from its time on, the parts are drawn in its order).

Examples:
    >>> import numpy as np
    >>> from diffffd import Layer, LayeredImage
    >>> square = np.ones((8, 8, 4), np.float32)
    >>> picture = LayeredImage((20, 30), [Layer("body", square, offset=(4, 2))])
    >>> picture.layers[0].offset, picture.shape
    ((4, 2), (20, 30))
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from diffffd._errors import ImageError, KeyframeError, LayerWarning, MeshError
from diffffd._keyframes import Keyframes, Pose, PoseBatch, check_frame_count, frame_times
from diffffd._mesh import ControlMesh
from diffffd._scene import MAX_LEVELS, Playback

__all__ = [
    "Layer",
    "LayeredImage",
    "Part",
    "Puppet",
    "OrderKey",
    "puppet_from_scene",
    "puppet_times",
    "puppet_from_layers",
    "as_rgba",
    "BLEND_NORMAL",
]

#: The one blend mode diffffd composites (source over, premultiplied).
BLEND_NORMAL = "normal"


def as_rgba(image: Any, what: str) -> np.ndarray:
    """``image`` ``(h, w)``, ``(h, w, C)`` with C in 1..4, floats in [0, 1] (or 8-bit
    integers) as a float32 ``(h, w, 4)`` straight-alpha copy (grey spread to RGB, opaque
    where there is no alpha).

    Raises:
        ImageError: another shape, dtype or range (the message starts with ``what``).
    """
    a = np.asarray(image)
    if a.dtype == np.uint8:
        a = a.astype(np.float32) / 255.0
    if a.dtype.kind not in "f" or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] > 4):
        raise ImageError(
            f"{what}: expected a float image (h, w) or (h, w, C) with C in 1..4; got "
            f"{a.dtype} {a.shape}."
        )
    if a.shape[0] < 1 or a.shape[1] < 1:
        raise ImageError(f"{what}: the image is empty ({a.shape}).")
    if not np.isfinite(a).all() or a.min() < 0 or a.max() > 1:
        raise ImageError(f"{what}: values must be finite and in [0, 1].")
    a = a.astype(np.float32)
    if a.ndim == 2:
        a = a[..., None]
    c = a.shape[2]
    if c in (1, 2):
        rgb, alpha = np.repeat(a[..., :1], 3, axis=2), (a[..., 1:] if c == 2 else None)
    else:
        rgb, alpha = a[..., :3], (a[..., 3:] if c == 4 else None)
    if alpha is None:
        alpha = np.ones(a.shape[:2] + (1,), np.float32)
    out = np.concatenate([rgb, alpha], axis=2)
    out.setflags(write=False)
    return out


def _check_offset(offset: Any, what: str) -> tuple[int, int]:
    try:
        x, y = offset
    except (TypeError, ValueError):
        raise ImageError(f"{what}: `offset` must be (x, y) integers; got {offset!r}.") from None
    for v in (x, y):
        if isinstance(v, bool) or not isinstance(v, int | np.integer):
            raise ImageError(f"{what}: `offset` must be (x, y) integers; got {offset!r}.")
    return int(x), int(y)


def _check_opacity(opacity: Any, what: str) -> float:
    ok = not isinstance(opacity, bool) and isinstance(opacity, int | float | np.number)
    if not ok or not (math.isfinite(opacity) and 0 <= opacity <= 1):
        raise ImageError(f"{what}: `opacity` must be a number in [0, 1]; got {opacity!r}.")
    return float(opacity)


@dataclass(frozen=True, eq=False)
class Layer:
    """One layer of a layered picture.

    Attributes:
        name: the layer's name in its file.
        image: ``(h, w, 4)`` float32 straight-alpha RGBA in [0, 1] (given as any image
            :func:`as_rgba` takes).
        offset: ``(x, y)``: the canvas pixel of the image's top-left pixel.
        visible: shown (the layer's own flag and every enclosing group's).
        opacity: in [0, 1] (the layer's own times every enclosing group's).
        group: names of the enclosing groups, outermost first (``()``: at the top level).
        blend: the file's blend mode (``"normal"``, or e.g. ``"multiply"``: diffffd composites
            every layer as normal, and the readers warn, :class:`~diffffd.LayerWarning`).

    Examples:
        >>> import numpy as np
        >>> from diffffd import Layer
        >>> layer = Layer("eye", np.zeros((4, 5)), offset=(10, 3), visible=False, group=("face",))
        >>> layer.image.shape, layer.offset, layer.visible, layer.group
        ((4, 5, 4), (10, 3), False, ('face',))
    """

    name: str
    image: Any
    offset: tuple[int, int] = (0, 0)
    visible: bool = True
    opacity: float = 1.0
    group: tuple[str, ...] = ()
    blend: str = BLEND_NORMAL

    def __post_init__(self):
        if not isinstance(self.name, str):
            raise ImageError(f"layer name must be a string; got {self.name!r}.")
        what = f"layer {self.name!r}"
        object.__setattr__(self, "image", as_rgba(self.image, what))
        object.__setattr__(self, "offset", _check_offset(self.offset, what))
        object.__setattr__(self, "visible", bool(self.visible))
        object.__setattr__(self, "opacity", _check_opacity(self.opacity, what))
        object.__setattr__(self, "group", tuple(str(g) for g in self.group))
        object.__setattr__(self, "blend", str(self.blend))


@dataclass(frozen=True, eq=False)
class LayeredImage:
    """A canvas of ``shape`` ``(H, W)`` and its layers, bottom first.

    ``source``: the file it was read from (or ``None``).

    Examples:
        >>> import numpy as np
        >>> from diffffd import Layer, LayeredImage
        >>> pic = LayeredImage((6, 6), [Layer("a", np.ones((2, 2))), Layer("b", np.ones((3, 3)))])
        >>> [layer.name for layer in pic.layers], pic.flatten().shape
        (['a', 'b'], (6, 6, 4))
    """

    shape: tuple[int, int]
    layers: Sequence[Layer]
    source: Any = None

    def __post_init__(self):
        try:
            h, w = (int(v) for v in self.shape)
        except (TypeError, ValueError):
            raise ImageError(f"`shape` must be (H, W); got {self.shape!r}.") from None
        if h < 1 or w < 1:
            raise ImageError(f"`shape` must be positive; got {self.shape!r}.")
        object.__setattr__(self, "shape", (h, w))
        layers = tuple(self.layers)
        for i, layer in enumerate(layers):
            if not isinstance(layer, Layer):
                raise ImageError(
                    f"layers[{i}] must be a diffffd.Layer; got {type(layer).__name__}."
                )
        object.__setattr__(self, "layers", layers)

    def flatten(self, *, hidden: bool = False) -> np.ndarray:
        """The visible layers (all with ``hidden=True``) composited as normal, ``(H, W, 4)``
        straight alpha (each layer at its offset and opacity; premultiplied "over")."""
        h, w = self.shape
        out = np.zeros((h, w, 4), np.float64)
        for layer in self.layers:
            if not (layer.visible or hidden):
                continue
            pre = _placed(layer.image, layer.offset, (h, w)) * layer.opacity
            pre[..., :3] *= pre[..., 3:] / max(layer.opacity, 1e-30)
            out = pre + (1.0 - pre[..., 3:]) * out
        a = out[..., 3:]
        out[..., :3] = np.where(a > 0, out[..., :3] / np.where(a > 0, a, 1.0), 0.0)
        return out.astype(np.float32)


def _placed(image: np.ndarray, offset: tuple[int, int], shape: tuple[int, int]) -> np.ndarray:
    """``image`` (h, w, C) pasted into a zero canvas of ``shape`` at ``offset`` (cropped)."""
    h, w = shape
    out = np.zeros((h, w, image.shape[2]), np.float64)
    x, y = offset
    ih, iw = image.shape[:2]
    x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + iw, w), min(y + ih, h)
    if x1 > x0 and y1 > y0:
        out[y0:y1, x0:x1] = image[y0 - y : y1 - y, x0 - x : x1 - x]
    return out


# --- parts and puppets -----------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Part:
    """One part of a :class:`Puppet`: a picture, its control mesh and how it is drawn.

    Attributes:
        name: unique within the puppet (parents, clips and order keys name parts).
        mesh: the control mesh, in **canvas** pixels (its texture coordinates are the rest
            limit positions minus ``offset``).
        image: the part's own picture, ``(h, w, 4)`` straight-alpha RGBA in [0, 1] (any image
            :func:`as_rgba` takes).
        offset: ``(x, y)`` integers, the canvas pixel of the picture's top-left pixel.
        opacity: in [0, 1], multiplies the part's alpha.
        visible: drawn or not (a hidden part still clips the parts clipped by it).
        parent: name of the part it follows (:mod:`diffffd._rig`), or ``None``.
        clip: name of the part inside whose alpha it is drawn, or ``None``.
        group: names of the layer groups it came from, outermost first.
        poses: timed :class:`~diffffd.Pose` keys of this part (canvas pixels; for a bound part
            the points are its own offsets plus its rest points, see :mod:`diffffd._rig`);
            ``()``: the rest pose throughout.
        source: where the picture comes from in a file (``{"image": path}`` or
            ``{"file": path, "layer": index}``), or ``None`` (written as a PNG next to the
            scene file).

    Examples:
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Part
        >>> mesh = ControlMesh([[2, 2], [9, 2], [2, 9]], [[0, 1, 2]])
        >>> part = Part("arm", mesh, np.ones((10, 10)), offset=(1, 1), opacity=0.5)
        >>> part.image.shape, part.offset, part.parent
        ((10, 10, 4), (1, 1), None)
    """

    name: str
    mesh: ControlMesh
    image: Any
    offset: tuple[int, int] = (0, 0)
    opacity: float = 1.0
    visible: bool = True
    parent: str | None = None
    clip: str | None = None
    group: tuple[str, ...] = ()
    poses: Sequence[Pose] = ()
    source: Mapping[str, Any] | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise MeshError(f"a part's `name` must be a non-empty string; got {self.name!r}.")
        what = f"part {self.name!r}"
        if not isinstance(self.mesh, ControlMesh):
            raise MeshError(f"{what}: `mesh` must be a diffffd.ControlMesh.")
        object.__setattr__(self, "image", as_rgba(self.image, what))
        object.__setattr__(self, "offset", _check_offset(self.offset, what))
        object.__setattr__(self, "opacity", _check_opacity(self.opacity, what))
        object.__setattr__(self, "visible", bool(self.visible))
        object.__setattr__(self, "group", tuple(str(g) for g in self.group))
        poses = []
        for i, p in enumerate(self.poses):
            if not isinstance(p, Pose) or p.time is None:
                raise KeyframeError(f"{what}: poses[{i}] must be a diffffd.Pose with a time.")
            poses.append(p.filled(self.mesh, where=f"{what}: poses[{i}]"))
        if poses:
            Keyframes(self.mesh, poses)  # checks the times (increasing)
        object.__setattr__(self, "poses", tuple(poses))
        if self.source is not None:
            object.__setattr__(self, "source", dict(self.source))

    def keyframes(self, method: str = "cubic") -> Keyframes | None:
        """The part's poses as :class:`~diffffd.Keyframes` (``None`` without poses)."""
        return Keyframes(self.mesh, self.poses, method=method) if self.poses else None


@dataclass(frozen=True, eq=False)
class OrderKey:
    """From ``time`` (seconds) on, the parts are drawn in ``order`` (part names, bottom
    first, each part once), until the next key.

    Examples:
        >>> from diffffd import OrderKey
        >>> OrderKey(1.0, ["back", "arm", "torso"]).order
        ('back', 'arm', 'torso')
    """

    time: float
    order: Sequence[str]

    def __post_init__(self):
        t = self.time
        if (
            isinstance(t, bool)
            or not isinstance(t, int | float | np.number)
            or not math.isfinite(t)
        ):
            raise KeyframeError(f"an order key's `time` must be a finite number; got {t!r}.")
        object.__setattr__(self, "time", float(t))
        object.__setattr__(self, "order", tuple(str(n) for n in self.order))


@dataclass(frozen=True, eq=False)
class Puppet:
    """A character of layered parts, and how it plays: the scene of format 2.0.

    Attributes:
        parts: the :class:`Part` records, in the draw order before the first order key
            (bottom first).
        shape: the canvas ``(H, W)`` the parts are drawn on.
        levels: subdivision levels of every part's surface, ``0..8``.
        order_keys: :class:`OrderKey` records, times strictly increasing.
        playback: a :class:`~diffffd.Playback` (``None``: the defaults).
        metadata: free-form, kept verbatim.

    Raises:
        MeshError: duplicate part names; a parent or clip that names no part, the part itself,
            or a parent chain that loops.
        KeyframeError: an order key that is not a permutation of the part names, or out of
            time order.

    Examples:
        >>> import numpy as np
        >>> from diffffd import ControlMesh, OrderKey, Part, Puppet
        >>> mesh = ControlMesh([[2, 2], [9, 2], [2, 9]], [[0, 1, 2]])
        >>> a, b = Part("a", mesh, np.ones((12, 12))), Part("b", mesh, np.zeros((12, 12)), parent="a")
        >>> puppet = Puppet([a, b], (12, 12), levels=1, order_keys=[OrderKey(1.0, ["b", "a"])])
        >>> puppet.order_at(0.5), puppet.order_at(1.0), puppet.names
        ((0, 1), (1, 0), ('a', 'b'))
    """

    parts: Sequence[Part]
    shape: tuple[int, int]
    levels: int = 3
    order_keys: Sequence[OrderKey] = ()
    playback: Playback | None = None
    metadata: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        parts = tuple(self.parts)
        if not parts:
            raise MeshError("a puppet needs at least one part.")
        for i, p in enumerate(parts):
            if not isinstance(p, Part):
                raise MeshError(f"parts[{i}] must be a diffffd.Part; got {type(p).__name__}.")
        object.__setattr__(self, "parts", parts)
        names = [p.name for p in parts]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise MeshError(f"part names must be unique; {dup[0]!r} is used twice. Rename one.")
        index = {n: i for i, n in enumerate(names)}
        for p in parts:
            for role in ("parent", "clip"):
                other = getattr(p, role)
                if other is not None and (other not in index or other == p.name):
                    what = "the part itself" if other == p.name else "no part"
                    raise MeshError(f"part {p.name!r}: {role} {other!r} names {what}.")
        for p in parts:  # parent chains end
            seen, q = [p.name], p
            while q.parent is not None:
                if q.parent in seen:
                    raise MeshError(
                        f"part {p.name!r}: the parent chain {' -> '.join(seen + [q.parent])} "
                        "loops; a part cannot follow itself."
                    )
                seen.append(q.parent)
                q = parts[index[q.parent]]
        h, w = _check_shape2(self.shape)
        object.__setattr__(self, "shape", (h, w))
        lv = self.levels
        if (
            isinstance(lv, bool)
            or not isinstance(lv, int | np.integer)
            or not 0 <= lv <= MAX_LEVELS
        ):
            raise MeshError(f"`levels` must be an integer in [0, {MAX_LEVELS}]; got {lv!r}.")
        object.__setattr__(self, "levels", int(lv))
        keys = tuple(self.order_keys)
        for i, k in enumerate(keys):
            if not isinstance(k, OrderKey):
                raise KeyframeError(f"order_keys[{i}] must be a diffffd.OrderKey.")
            if sorted(k.order) != sorted(names):
                raise KeyframeError(
                    f"order_keys[{i}] (time {k.time:g}) must list every part once; it lists "
                    f"{list(k.order)}, the parts are {names}."
                )
            if i and k.time <= keys[i - 1].time:
                raise KeyframeError(
                    f"order_keys[{i}] at time {k.time:g} does not come after order_keys[{i - 1}]"
                    f" at {keys[i - 1].time:g}; order key times must be strictly increasing."
                )
        object.__setattr__(self, "order_keys", keys)
        if self.playback is not None and not isinstance(self.playback, Playback):
            raise KeyframeError("`playback` must be a diffffd.Playback or None.")
        object.__setattr__(self, "metadata", dict(self.metadata))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parts)

    def index(self, name: str) -> int:
        """The index of the part called ``name`` (raises MeshError naming the parts)."""
        if name not in self.names:
            raise MeshError(f"no part is called {name!r}; the parts are {list(self.names)}.")
        return self.names.index(name)

    def order_at(self, time: float) -> tuple[int, ...]:
        """Part indices in draw order (bottom first) at ``time``: the order of the last order
        key at or before ``time`` (it switches exactly at the key's time), else the parts'."""
        order = tuple(range(len(self.parts)))
        for k in self.order_keys:
            if k.time <= time:
                order = tuple(self.index(n) for n in k.order)
        return order

    def replace_part(self, name: str, **changes) -> Puppet:
        """A new puppet with the fields of part ``name`` changed (``poses=...``, ...)."""
        import dataclasses

        i = self.index(name)
        parts = list(self.parts)
        parts[i] = dataclasses.replace(parts[i], **changes)
        return dataclasses.replace(self, parts=parts)


def _check_shape2(shape: Any) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in shape)
    except (TypeError, ValueError):
        raise ImageError(f"`shape` must be (H, W); got {shape!r}.") from None
    if h < 1 or w < 1:
        raise ImageError(f"`shape` must be positive; got {shape!r}.")
    return h, w


def puppet_times(puppet: Puppet, playback: Playback | None = None) -> np.ndarray:
    """Frame times of ``puppet`` played by ``playback`` (default the puppet's, else the
    defaults): from the earliest key (pose or order key; 0 without keys), ``1 / fps`` apart,
    ``playback.frames`` frames, else up to ``playback.duration`` or the last key."""
    pb = playback if playback is not None else (puppet.playback or Playback())
    times = [float(p.time) for part in puppet.parts for p in part.poses]
    times += [k.time for k in puppet.order_keys]
    t0 = min(times) if times else 0.0
    if pb.frames is not None:
        check_frame_count(pb.frames, f"frames = {pb.frames}")
        return t0 + np.arange(pb.frames) / pb.fps
    duration = (max(times) - t0 if times else 0.0) if pb.duration is None else pb.duration
    return frame_times(duration, pb.fps, start=t0)


def part_poses(part: Part, times: np.ndarray, method: str = "cubic") -> PoseBatch:
    """The part's poses at ``times`` (its rest pose where it has no keys)."""
    t = np.asarray(times, np.float64)
    keys = part.keyframes(method)
    if keys is not None:
        return keys.sample(t)
    m = part.mesh
    return PoseBatch(
        times=t,
        points=np.broadcast_to(m.points, (len(t), *m.points.shape)).copy(),
        tension=np.broadcast_to(m.tension, (len(t), len(m.tension))).copy(),
        normal=np.broadcast_to(m.normal, (len(t), len(m.normal))).copy(),
    )


def puppet_from_layers(
    picture: LayeredImage,
    *,
    n_points: int = 120,
    levels: int = 3,
    parents: Mapping[str, str] | None = None,
    clips: Mapping[str, str] | None = None,
) -> Puppet:
    """A puppet of one part per non-empty layer of ``picture`` (bottom first), each with a
    control mesh over its layer's alpha (:func:`~diffffd.mesh_from_image`, pinned border, about
    ``n_points`` control points) moved to canvas pixels; name, offset, opacity, visibility
    and groups from the layer. Layers with no pixel of alpha above 1/2 get no part
    (:class:`~diffffd.LayerWarning`). ``parents`` and ``clips`` map part names to the part
    they follow / are clipped by.

    Examples:
        >>> import numpy as np
        >>> from diffffd import Layer, LayeredImage, puppet_from_layers
        >>> disc = np.zeros((24, 24, 4)); yy, xx = np.mgrid[:24, :24]
        >>> disc[(yy - 12) ** 2 + (xx - 12) ** 2 < 81] = 1.0
        >>> pic = LayeredImage((40, 40), [Layer("a", disc), Layer("b", disc, offset=(10, 12))])
        >>> puppet = puppet_from_layers(pic, n_points=30, levels=1, parents={"b": "a"})
        >>> puppet.names, puppet.parts[1].parent, bool(puppet.parts[1].mesh.points.min() >= 10)
        (('a', 'b'), 'a', True)
    """
    from diffffd._authoring import mesh_from_image

    if not isinstance(picture, LayeredImage):
        raise ImageError(f"`picture` must be a diffffd.LayeredImage; got {type(picture).__name__}.")
    parents, clips = dict(parents or {}), dict(clips or {})
    parts = []
    for i, layer in enumerate(picture.layers):
        if not (layer.image[..., 3] > 0.5).any():
            warnings.warn(
                f"layer {layer.name!r} has no pixel with alpha above 1/2; it gets no part.",
                LayerWarning,
                stacklevel=2,
            )
            continue
        try:
            mesh, _ = mesh_from_image(layer.image, n_points=n_points, levels=levels)
        except (ImageError, MeshError) as exc:
            raise type(exc)(f"layer {layer.name!r}: {exc}") from None
        mesh = mesh.replace(points=mesh.points + np.asarray(layer.offset, np.float64))
        source = None if picture.source is None else {"file": str(picture.source), "layer": i}
        parts.append(
            Part(
                layer.name,
                mesh,
                layer.image,
                offset=layer.offset,
                opacity=layer.opacity,
                visible=layer.visible,
                parent=parents.get(layer.name),
                clip=clips.get(layer.name),
                group=layer.group,
                source=source,
            )
        )
    unknown = sorted((set(parents) | set(clips)) - {p.name for p in parts})
    if unknown:
        raise MeshError(f"`parents`/`clips` name {unknown[0]!r}, which is not a part.")
    return Puppet(parts, picture.shape, levels=levels)


def puppet_from_scene(scene: Any, image: Any, *, name: str = "picture") -> Puppet:
    """A 1.x :class:`~diffffd.Scene` as a one-part puppet (its image on a canvas of the
    image's size; untimed poses spread as ``diffffd animate`` does)."""
    pb = scene.playback
    poses = list(scene.poses)
    if poses and all(p.time is None for p in poses):
        spacing = 1.0
        if pb is not None and pb.duration and len(poses) > 1:
            spacing = pb.duration / (len(poses) - 1)
        poses = [
            Pose(p.points, p.tension, p.normal, time=i * spacing, method=p.method, extra=p.extra)
            for i, p in enumerate(poses)
        ]
    rgba = as_rgba(image, f"the image of scene part {name!r}")
    source = None if scene.image is None else {"image": str(scene.image)}
    part = Part(name, scene.mesh, rgba, poses=poses, source=source)
    return Puppet([part], rgba.shape[:2], levels=scene.levels, playback=pb, metadata=scene.metadata)
