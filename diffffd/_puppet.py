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

from diffffd._errors import DiffffdError, ImageError, KeyframeError, LayerWarning, MeshError
from diffffd._keyframes import Keyframes, Pose
from diffffd._mesh import ControlMesh
from diffffd._scene import MAX_LEVELS, Playback

__all__ = [
    "Layer",
    "LayeredImage",
    "Part",
    "Puppet",
    "OrderKey",
    "PuppetScene",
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
