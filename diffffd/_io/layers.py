"""Layered pictures: OpenRaster (``.ora``), Photoshop (``.psd``) and folders of PNGs.

:func:`read_layers` reads any of the three into a :class:`~diffffd._puppet.LayeredImage`
(canvas shape and :class:`~diffffd._puppet.Layer` records, bottom first); :func:`write_ora`
writes one as OpenRaster (atomically).

- **OpenRaster**: a zip holding ``mimetype`` (``image/openraster``), ``stack.xml`` and PNG
  layers. ``<stack>`` elements are groups; a stack lists its children top first. A layer's
  ``x``/``y`` is its offset, ``visibility`` ``"hidden"`` hides it (and a hidden group hides
  its layers), ``opacity`` multiplies down the groups, and a ``composite-op`` other than
  ``svg:src-over`` is reported (:class:`~diffffd.LayerWarning`) and composited as normal.
- **PSD** through `psd-tools <https://psd-tools.readthedocs.io>`_ (the optional extra
  ``pip install 'diffffd[layers]'``): pixel layers (and the pixels of shape, type and smart
  object layers) with their offsets, visibility, opacity and groups; blend modes other than
  normal (and pass-through for groups) are reported.
- **A folder** of PNGs with an order file ``layers.txt``: one layer per line, **bottom
  first**: the PNG's file name, then optional ``key=value`` words: ``x=`` and ``y=``
  (offset, integers, default 0), ``opacity=`` (in [0, 1]), ``name=`` (default the file's
  stem), ``group=`` (group names joined by ``/``), and the bare word ``hidden``. ``#`` starts
  a comment. PNGs the file does not list are reported.

Every layer image comes back as float32 straight-alpha RGBA in [0, 1].
"""

from __future__ import annotations

import io
import os
import shlex
import warnings
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from diffffd._atomic import write_bytes_atomic
from diffffd._errors import FileFormatError, ImageError, LayerWarning
from diffffd._puppet import BLEND_NORMAL, Layer, LayeredImage

__all__ = ["read_layers", "write_ora", "ORDER_FILE", "LAYERED_SUFFIXES"]

#: The order file of a folder of PNG layers.
ORDER_FILE = "layers.txt"
#: File suffixes :func:`read_layers` reads (besides folders).
LAYERED_SUFFIXES = (".ora", ".psd")
_ORA_MIME = b"image/openraster"
_ORA_NORMAL = "svg:src-over"
# The largest canvas read (as read_image's limit): a larger one is taken for a mistake.
_MAX_PIXELS = 1 << 28


def read_layers(path: str | os.PathLike) -> LayeredImage:
    """The layers of an ``.ora`` or ``.psd`` file or of a folder with ``layers.txt``.

    Raises:
        FileNotFoundError: no such file or folder.
        FileFormatError: not a layered picture diffffd reads, or a broken one (the message
            names the file and the entry or line).
        ImportError: a ``.psd`` without psd-tools installed (names the extra to install).

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import numpy as np
        >>> from diffffd import Layer, LayeredImage, read_layers, write_ora
        >>> pic = LayeredImage((8, 8), [Layer("back", np.ones((8, 8))),
        ...                             Layer("dot", np.zeros((2, 2)), offset=(3, 4), visible=False)])
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     back = read_layers(write_ora(Path(folder) / "pic.ora", pic))
        >>> [(layer.name, layer.offset, layer.visible) for layer in back.layers]
        [('back', (0, 0), True), ('dot', (3, 4), False)]
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(2, "No such file or folder", str(path))
    if path.is_dir():
        return _read_folder(path)
    suffix = path.suffix.lower()
    if suffix == ".ora":
        return _read_ora(path)
    if suffix == ".psd":
        return _read_psd(path)
    raise FileFormatError(
        f"{path}: not a layered picture diffffd reads; give an OpenRaster .ora file, a "
        f"Photoshop .psd file or a folder of PNGs with a {ORDER_FILE} order file."
    )


def _png_rgba(data: bytes, where: str) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as im:
            if im.width * im.height > _MAX_PIXELS:
                raise FileFormatError(f"{where}: {im.width} x {im.height} pixels is too large.")
            rgba = np.asarray(im.convert("RGBA"), dtype=np.float32) / 255.0
    except FileFormatError:
        raise
    except Exception as exc:  # Pillow raises many kinds for a broken PNG
        raise FileFormatError(f"{where}: not a readable PNG image ({exc}).") from None
    return rgba


def _warn_blend(where: str, blend: str) -> None:
    warnings.warn(
        f"{where}: blend mode {blend!r} is not supported; the layer is composited as normal.",
        LayerWarning,
        stacklevel=4,
    )


# --- OpenRaster ----------------------------------------------------------------------------


def _read_ora(path: Path) -> LayeredImage:
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise FileFormatError(f"{path}: not an OpenRaster file (not a zip: {exc}).") from None
    with zf:
        names = set(zf.namelist())
        if "mimetype" in names and zf.read("mimetype").strip() != _ORA_MIME:
            raise FileFormatError(f"{path}: mimetype is not image/openraster.")
        if "stack.xml" not in names:
            raise FileFormatError(f"{path}: no stack.xml; not an OpenRaster file.")
        try:
            root = ET.fromstring(zf.read("stack.xml"))
        except ET.ParseError as exc:
            raise FileFormatError(f"{path}: stack.xml is not valid XML ({exc}).") from None
        if root.tag != "image":
            raise FileFormatError(f"{path}: stack.xml: the root element must be <image>.")
        w, h = (_int_attr(root, k, f"{path}: stack.xml <image>") for k in ("w", "h"))
        top = root.find("stack")
        if top is None:
            raise FileFormatError(f"{path}: stack.xml: no <stack> in <image>.")
        layers: list[Layer] = []
        _ora_stack(zf, path, top, (), True, 1.0, layers)
    return LayeredImage((h, w), layers[::-1], source=path)


def _int_attr(el, key: str, where: str, default: int | None = None) -> int:
    v = el.get(key)
    if v is None:
        if default is None:
            raise FileFormatError(f"{where}: missing attribute {key!r}.")
        return default
    try:
        return int(v)
    except ValueError:
        raise FileFormatError(f"{where}: attribute {key}={v!r} is not an integer.") from None


def _opacity_attr(el, where: str) -> float:
    v = el.get("opacity", "1")
    try:
        f = float(v)
    except ValueError:
        raise FileFormatError(f"{where}: opacity={v!r} is not a number.") from None
    if not 0 <= f <= 1:
        raise FileFormatError(f"{where}: opacity={v!r} is outside [0, 1].")
    return f


def _ora_stack(zf, path, stack, group, visible, opacity, out) -> None:
    """Append the layers of ``stack`` (children top first) to ``out``, top first."""
    for el in stack:
        name = el.get("name", "")
        where = f"{path}: stack.xml <{el.tag} name={name!r}>"
        vis = visible and el.get("visibility", "visible") != "hidden"
        op = opacity * _opacity_attr(el, where)
        blend = el.get("composite-op", _ORA_NORMAL)
        if el.tag == "stack":
            if blend not in (_ORA_NORMAL, "svg:pass-through"):
                _warn_blend(where, blend)
            _ora_stack(zf, path, el, (*group, name), vis, op, out)
        elif el.tag == "layer":
            src = el.get("src")
            if not src or src not in zf.namelist():
                raise FileFormatError(f"{where}: src={src!r} is not a file in the archive.")
            if blend != _ORA_NORMAL:
                _warn_blend(where, blend)
            image = _png_rgba(zf.read(src), f"{path}: {src}")
            offset = (_int_attr(el, "x", where, 0), _int_attr(el, "y", where, 0))
            mode = BLEND_NORMAL if blend == _ORA_NORMAL else blend.split(":")[-1]
            out.append(Layer(name, image, offset, vis, op, group, mode))


def write_ora(path: str | os.PathLike, picture: LayeredImage) -> Path:
    """Write ``picture`` as an OpenRaster file (atomically); groups become nested stacks
    (consecutive layers of one group path share a stack). Returns the path.

    A layer's ``visible`` and ``opacity`` are written on the layer itself (they are the
    effective values), so groups are written visible and opaque. The file also holds the
    flattened picture (``mergedimage.png``) and a thumbnail, as the format asks.

    Examples:
        >>> import tempfile, zipfile
        >>> from pathlib import Path
        >>> import numpy as np
        >>> from diffffd import Layer, LayeredImage, write_ora
        >>> pic = LayeredImage((4, 4), [Layer("a", np.ones((4, 4)))])
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = write_ora(Path(folder) / "a.ora", pic)
        ...     zipfile.ZipFile(path).namelist()[:2]
        ['mimetype', 'stack.xml']
    """
    from PIL import Image

    path = Path(path)
    if not isinstance(picture, LayeredImage):
        raise FileFormatError(
            f"`picture` must be a diffffd.LayeredImage; got {type(picture).__name__}."
        )
    h, w = picture.shape
    root = ET.Element("image", w=str(w), h=str(h), version="0.0.5")
    stacks: dict[tuple[str, ...], ET.Element] = {(): ET.SubElement(root, "stack")}
    files: list[tuple[str, bytes]] = []

    def png(a: np.ndarray) -> bytes:
        buf = io.BytesIO()
        Image.fromarray(np.round(np.clip(a, 0, 1) * 255).astype(np.uint8), "RGBA").save(buf, "PNG")
        return buf.getvalue()

    last: tuple[str, ...] = ()
    for i, layer in enumerate(picture.layers):
        group = layer.group
        if group != last:  # a new run of this group: new stacks below the common prefix
            common = 0
            while common < min(len(group), len(last)) and group[common] == last[common]:
                common += 1
            for key in [k for k in stacks if len(k) > common]:
                del stacks[key]
            for d in range(common, len(group)):
                parent = stacks[group[:d]]
                stacks[group[: d + 1]] = ET.Element("stack", name=group[d])
                parent.insert(0, stacks[group[: d + 1]])
            last = group
        src = f"data/layer{i:03d}.png"
        files.append((src, png(layer.image)))
        attrs = {
            "name": layer.name,
            "src": src,
            "x": str(layer.offset[0]),
            "y": str(layer.offset[1]),
            "opacity": repr(layer.opacity),
            "visibility": "visible" if layer.visible else "hidden",
            "composite-op": _ORA_NORMAL if layer.blend == BLEND_NORMAL else f"svg:{layer.blend}",
        }
        stacks[group].insert(0, ET.Element("layer", attrs))  # top first
    merged = picture.flatten()
    thumb = Image.fromarray(np.round(merged * 255).astype(np.uint8), "RGBA")
    thumb.thumbnail((256, 256))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr(zipfile.ZipInfo("mimetype"), _ORA_MIME, compress_type=zipfile.ZIP_STORED)
        zf.writestr("stack.xml", ET.tostring(root, encoding="utf-8", xml_declaration=True))
        for name, data in files:
            zf.writestr(name, data)
        zf.writestr("mergedimage.png", png(merged))
        tb = io.BytesIO()
        thumb.save(tb, "PNG")
        zf.writestr("Thumbnails/thumbnail.png", tb.getvalue())
    return write_bytes_atomic(path, buf.getvalue(), error=FileFormatError)


# --- Photoshop -----------------------------------------------------------------------------


def _read_psd(path: Path) -> LayeredImage:
    try:
        from psd_tools import PSDImage
    except ImportError:
        raise ImportError(
            f"{path}: reading .psd files needs psd-tools; install it with "
            "pip install 'diffffd[layers]' (or pip install psd-tools)."
        ) from None
    try:
        psd = PSDImage.open(path)
    except Exception as exc:  # psd-tools raises many kinds for a broken file
        raise FileFormatError(f"{path}: not a readable Photoshop file ({exc}).") from None
    w, h = psd.size
    layers: list[Layer] = []
    _psd_group(path, psd, (), True, 1.0, layers)
    return LayeredImage((h, w), layers, source=path)


def _psd_group(path, group, names, visible, opacity, out) -> None:
    """Append the layers of a psd-tools group (children bottom first) to ``out``."""
    for layer in group:
        name = str(layer.name)
        where = f"{path}: layer {'/'.join((*names, name))!r}"
        vis = visible and bool(layer.visible)
        op = opacity * float(layer.opacity) / 255.0
        blend = str(getattr(layer.blend_mode, "name", layer.blend_mode)).lower()
        if layer.is_group():
            if blend not in ("pass_through", "normal"):
                _warn_blend(where, blend)
            _psd_group(path, layer, (*names, name), vis, op, out)
            continue
        if blend != "normal":
            _warn_blend(where, blend)
        pil = layer.topil()
        if pil is None or layer.width == 0 or layer.height == 0:
            warnings.warn(f"{where} has no pixels; it is skipped.", LayerWarning, stacklevel=3)
            continue
        image = np.asarray(pil.convert("RGBA"), dtype=np.float32) / 255.0
        offset = (int(layer.left), int(layer.top))
        mode = BLEND_NORMAL if blend == "normal" else blend
        out.append(Layer(name, image, offset, vis, op, names, mode))


# --- a folder of PNGs ----------------------------------------------------------------------


def _read_folder(folder: Path) -> LayeredImage:
    order = folder / ORDER_FILE
    if not order.is_file():
        raise FileFormatError(
            f"{folder}: a folder of layers needs an order file {ORDER_FILE}: one PNG file name "
            "a line, bottom layer first (optional x= y= opacity= name= group= hidden)."
        )
    try:
        text = order.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise FileFormatError(f"{order}: cannot read it as UTF-8 text ({exc}).") from None
    layers, listed = [], set()
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        layers.append(_folder_layer(folder, order, lineno, line))
        listed.add(shlex.split(line)[0])
    if not layers:
        raise FileFormatError(f"{order}: lists no layers; write one PNG file name a line.")
    unlisted = sorted(p.name for p in folder.glob("*.png") if p.name not in listed)
    if unlisted:
        warnings.warn(
            f"{folder}: PNG files not listed in {ORDER_FILE} are not layers: "
            f"{', '.join(unlisted)}.",
            LayerWarning,
            stacklevel=3,
        )
    h = max(la.offset[1] + la.image.shape[0] for la in layers)
    w = max(la.offset[0] + la.image.shape[1] for la in layers)
    return LayeredImage((h, w), layers, source=folder)


def _folder_layer(folder: Path, order: Path, lineno: int, line: str) -> Layer:
    where = f"{order}: line {lineno}"
    try:
        words = shlex.split(line)
    except ValueError as exc:
        raise FileFormatError(f"{where}: {exc}.") from None
    file, opts = words[0], words[1:]
    fields: dict[str, Any] = {"x": 0, "y": 0, "opacity": 1.0, "name": Path(file).stem}
    visible, group = True, ()
    for word in opts:
        if word == "hidden":
            visible = False
            continue
        key, sep, value = word.partition("=")
        if not sep or key not in ("x", "y", "opacity", "name", "group"):
            raise FileFormatError(
                f"{where}: {word!r} is not understood; use x=, y=, opacity=, name=, group= or "
                "hidden."
            )
        try:
            if key in ("x", "y"):
                fields[key] = int(value)
            elif key == "opacity":
                fields[key] = float(value)
            elif key == "group":
                group = tuple(g for g in value.split("/") if g)
            else:
                fields[key] = value
        except ValueError:
            raise FileFormatError(f"{where}: {key}={value!r} is not a valid {key}.") from None
    png = folder / file
    if Path(file).name != file or not png.is_file():
        raise FileFormatError(f"{where}: {file!r} is not a file in {folder}.")
    try:
        return Layer(
            fields["name"],
            _png_rgba(png.read_bytes(), str(png)),
            (fields["x"], fields["y"]),
            visible,
            fields["opacity"],
            group,
        )
    except ImageError as exc:
        raise FileFormatError(f"{where}: {exc}") from None
