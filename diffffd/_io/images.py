"""Reading and writing images as float arrays in [0, 1].

:func:`read_image` returns ``(H, W)`` (grayscale), ``(H, W, 3)`` (RGB) or ``(H, W, 4)`` (RGBA,
straight alpha) float32 arrays with values in [0, 1], whatever the file's bit depth (8 or 16),
mode (bilevel, grayscale, grayscale + alpha, palette, RGB, RGBA, CMYK, ...) or EXIF orientation
(applied, so the array is upright). A file that cannot be decoded completely -- corrupt,
truncated, larger than ``max_pixels`` (decompression bomb) -- raises
:class:`~diffffd._errors.ImageError`; a partial image is never returned.

:func:`write_image` writes 8 bits per channel by default, or 16 bits for PNG, atomically: the
data goes to a temporary file next to the target, which then replaces the target
(``os.replace``); if anything fails nothing is left behind and an existing file is untouched.

Pillow does not keep more than 8 bits of 16-bit colour PNGs and cannot write them, so those
are decoded and encoded here with :mod:`zlib` (all filter types and Adam7 interlacing are
read).
"""

from __future__ import annotations

import os
import struct
import warnings
import zlib
from pathlib import Path

import numpy as np
from jaxtyping import Float

from diffffd._atomic import atomic_path
from diffffd._errors import ImageError
from diffffd._typing import AnyArray, ArrayInput

__all__ = ["read_image", "write_image", "MAX_PIXELS"]

#: Default upper bound on ``width * height`` of an image to read (Pillow's own default).
MAX_PIXELS = 89_478_485

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PILLOW_FORMATS = {
    ".png": "PNG",
    ".jpg": "JPEG",
    ".jpeg": "JPEG",
    ".tif": "TIFF",
    ".tiff": "TIFF",
    ".bmp": "BMP",
    ".gif": "GIF",
    ".webp": "WEBP",
}


# --- reading -----------------------------------------------------------------------------------


def read_image(
    path: str | os.PathLike, *, max_pixels: int | None = MAX_PIXELS
) -> Float[np.ndarray, "H W *C"]:
    """Read an image file as a float32 array in [0, 1].

    Args:
        path: image file (any format Pillow reads: PNG, JPEG, TIFF, BMP, GIF, WebP, ...).
        max_pixels: refuse images with more than this many pixels (decompression bombs);
            ``None`` for no limit.

    Returns:
        ``(H, W)``, ``(H, W, 3)`` or ``(H, W, 4)`` float32, straight alpha, EXIF orientation
        applied. Palette images become RGB (RGBA if the palette has transparency),
        grayscale + alpha becomes RGBA, other colour spaces become RGB.

    Raises:
        FileNotFoundError: no such file.
        ImageError: the file is not an image, is corrupt or truncated, or is too large.

    Examples:
        >>> import os, tempfile
        >>> import numpy as np
        >>> import diffffd
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = diffffd.write_image(os.path.join(folder, "ramp.png"), np.full((2, 3), 0.5))
        ...     image = diffffd.read_image(path)
        >>> image.shape, image.dtype, round(float(image[0, 0]), 3)  # 0.5 is stored as 128 / 255
        ((2, 3), dtype('float32'), 0.502)
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"image file not found: {path}")
    if path.is_dir():
        raise ImageError(f"{path} is a folder, not an image file.")
    with open(path, "rb") as fh:
        head = fh.read(33)
    if head.startswith(_PNG_SIGNATURE) and len(head) >= 33:
        depth, colour = head[24], head[25]
        if depth == 16 and colour in (2, 4, 6):  # 16-bit RGB, gray + alpha, RGBA
            return _read_png16(path, max_pixels)
    return _read_pillow(path, max_pixels)


def _too_large(path: Path, w: int, h: int, max_pixels: int | None) -> ImageError | None:
    if max_pixels is not None and w * h > max_pixels:
        return ImageError(
            f"{path}: image of {w} x {h} = {w * h} pixels exceeds max_pixels={max_pixels} "
            "(a possible decompression bomb); pass a larger max_pixels if the file is trusted."
        )
    return None


def _read_pillow(path: Path, max_pixels: int | None) -> np.ndarray:
    from PIL import Image, ImageFile, ImageOps, UnidentifiedImageError

    if ImageFile.LOAD_TRUNCATED_IMAGES:
        raise ImageError(
            "PIL.ImageFile.LOAD_TRUNCATED_IMAGES is True in this process, so truncated files "
            "would load padded; set it to False to read images with diffffd."
        )
    try:
        with warnings.catch_warnings():
            # The size check below is ours (max_pixels); Pillow's own hard limit, twice
            # PIL.Image.MAX_IMAGE_PIXELS, still applies in Image.open.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                err = _too_large(path, im.width, im.height, max_pixels)
                if err is not None:
                    raise err
                im.load()
                im = ImageOps.exif_transpose(im)
                array = _pillow_to_array(im, path)
    except ImageError:
        raise
    except UnidentifiedImageError:
        raise ImageError(f"{path}: not an image file Pillow can identify.") from None
    except Image.DecompressionBombError as exc:
        raise ImageError(f"{path}: image too large (possible decompression bomb): {exc}") from None
    except (OSError, SyntaxError, ValueError, EOFError, struct.error, zlib.error) as exc:
        raise ImageError(f"{path}: corrupt or truncated image ({exc}).") from None
    return array


def _pillow_to_array(im, path: Path) -> np.ndarray:
    mode = im.mode
    if mode == "P":
        im = im.convert("RGBA" if "transparency" in im.info else "RGB")
    elif mode in ("PA", "LA", "La", "RGBa"):
        im = im.convert("RGBA")
    elif mode == "1":
        im = im.convert("L")
    elif mode not in ("L", "RGB", "RGBA", "I", "F") and not mode.startswith("I;16"):
        im = im.convert("RGB")  # CMYK, YCbCr, LAB, HSV, RGBX
    mode = im.mode
    if mode.startswith("I;16"):
        return (np.asarray(im).astype(np.float32) / 65535.0).astype(np.float32)
    a = np.asarray(im)
    if mode == "I":
        if a.size and (a.min() < 0 or a.max() > 65535):
            raise ImageError(
                f"{path}: 32-bit integer image with values outside [0, 65535]; only 8- and "
                "16-bit integer images are supported."
            )
        return (a.astype(np.float64) / 65535.0).astype(np.float32)
    if mode == "F":
        a = a.astype(np.float32)
        if not np.all(np.isfinite(a)) or (a.size and (a.min() < 0 or a.max() > 1)):
            raise ImageError(f"{path}: floating-point image with values outside [0, 1] or NaN.")
        return a
    return (a.astype(np.float32) / 255.0).astype(np.float32)


def _png_chunks(data: bytes, path: Path):
    if not data.startswith(_PNG_SIGNATURE):
        raise ImageError(f"{path}: not a PNG file.")
    pos = len(_PNG_SIGNATURE)
    while True:
        if pos + 8 > len(data):
            raise ImageError(f"{path}: truncated PNG (no IEND chunk).")
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        end = pos + 12 + length
        if end > len(data):
            raise ImageError(f"{path}: truncated PNG ({kind!r} chunk cut off).")
        body = data[pos + 8 : pos + 8 + length]
        (crc,) = struct.unpack(">I", data[end - 4 : end])
        if zlib.crc32(kind + body) & 0xFFFFFFFF != crc:
            raise ImageError(f"{path}: corrupt PNG (CRC mismatch in {kind!r} chunk).")
        yield kind, body
        if kind == b"IEND":
            return
        pos = end


def _unfilter(raw: np.ndarray, rows: int, stride: int, bpp: int, path: Path) -> np.ndarray:
    """Undo the PNG scanline filters of ``rows`` rows of ``stride`` bytes (+1 filter byte).

    Pixel ``(r, i)`` depends on its left, upper and upper-left neighbours only, so whole
    anti-diagonals ``r + i = d`` are decoded at once (``rows + width - 1`` vector steps).
    """
    raw = raw.reshape(rows, stride + 1)
    filters = raw[:, 0].astype(np.int32)
    if filters.size and filters.max() > 4:
        bad = int(np.flatnonzero(filters > 4)[0])
        raise ImageError(f"{path}: corrupt PNG (unknown filter type {filters[bad]} in row {bad}).")
    width = stride // bpp
    data = raw[:, 1:].astype(np.int32).reshape(rows, width, bpp)
    # One zero row above and one zero column to the left stand for the missing neighbours.
    out = np.zeros((rows + 1, width + 1, bpp), np.int32)
    for d in range(rows + width - 1):
        r = np.arange(max(0, d - width + 1), min(rows, d + 1))
        i = d - r
        x = data[r, i]
        left = out[r + 1, i]
        up = out[r, i + 1]
        upleft = out[r, i]
        p = left + up - upleft
        pa, pb, pc = np.abs(p - left), np.abs(p - up), np.abs(p - upleft)
        paeth = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, upleft))
        preds = np.stack([np.zeros_like(x), left, up, (left + up) >> 1, paeth])
        f = filters[r]
        out[r + 1, i + 1] = (x + preds[f, np.arange(len(r))]) & 0xFF
    return out[1:, 1:].reshape(rows, stride).astype(np.uint8)


_ADAM7 = (
    (0, 0, 8, 8),
    (4, 0, 8, 8),
    (0, 4, 4, 8),
    (2, 0, 4, 4),
    (0, 2, 2, 4),
    (1, 0, 2, 2),
    (0, 1, 1, 2),
)


def _read_png16(path: Path, max_pixels: int | None) -> np.ndarray:
    data = path.read_bytes()
    header = None
    idat = []
    orientation = 1
    for kind, body in _png_chunks(data, path):
        if kind == b"IHDR":
            if len(body) != 13:
                raise ImageError(f"{path}: corrupt PNG (IHDR of {len(body)} bytes).")
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"eXIf":
            orientation = _exif_orientation(body)
    if header is None:
        raise ImageError(f"{path}: corrupt PNG (no IHDR chunk).")
    w, h, depth, colour, _, _, interlace = header
    err = _too_large(path, w, h, max_pixels)
    if err is not None:
        raise err
    if w == 0 or h == 0:
        raise ImageError(f"{path}: corrupt PNG (zero size {w} x {h}).")
    channels = {2: 3, 4: 2, 6: 4}[colour]
    bpp = 2 * channels
    passes = [(0, 0, 1, 1)] if interlace == 0 else list(_ADAM7)
    sizes = []
    for x0, y0, dx, dy in passes:
        pw = (w - x0 + dx - 1) // dx if w > x0 else 0
        ph = (h - y0 + dy - 1) // dy if h > y0 else 0
        sizes.append((pw, ph))
    expected = sum(ph * (pw * bpp + 1) for pw, ph in sizes if pw and ph)
    try:
        dec = zlib.decompressobj()
        raw = dec.decompress(b"".join(idat), expected + 1)
    except zlib.error as exc:
        raise ImageError(f"{path}: corrupt PNG image data ({exc}).") from None
    if len(raw) != expected or not dec.eof:
        raise ImageError(
            f"{path}: truncated or corrupt PNG image data ({len(raw)} of {expected} bytes)."
        )
    raw = np.frombuffer(raw, np.uint8)
    image = np.zeros((h, w, channels), np.uint16)
    pos = 0
    for (x0, y0, dx, dy), (pw, ph) in zip(passes, sizes, strict=True):
        if not pw or not ph:
            continue
        n = ph * (pw * bpp + 1)
        rows = _unfilter(raw[pos : pos + n], ph, pw * bpp, bpp, path)
        pos += n
        image[y0::dy, x0::dx] = rows.view(">u2").reshape(ph, pw, channels)
    out = image.astype(np.float32) / 65535.0
    if channels == 2:  # gray + alpha -> RGBA
        out = np.concatenate([out[..., :1]] * 3 + [out[..., 1:]], axis=-1)
    return _orient(out, orientation)


def _exif_orientation(exif: bytes) -> int:
    """Orientation tag (1-8) of a raw EXIF block; 1 if absent or unreadable (as Pillow)."""
    from PIL import Image

    try:
        e = Image.Exif()
        e.load(exif)
        return int(e.get(0x0112, 1))
    except Exception:  # noqa: BLE001 - a broken EXIF block is ignored, as Pillow does
        return 1


def _orient(a: np.ndarray, orientation: int) -> np.ndarray:
    """Apply an EXIF orientation (1-8) like ``ImageOps.exif_transpose``."""
    ops = {
        2: lambda x: x[:, ::-1],
        3: lambda x: x[::-1, ::-1],
        4: lambda x: x[::-1],
        5: lambda x: np.swapaxes(x, 0, 1),
        6: lambda x: np.swapaxes(x, 0, 1)[:, ::-1],
        7: lambda x: np.swapaxes(x, 0, 1)[::-1, ::-1],
        8: lambda x: np.swapaxes(x, 0, 1)[::-1],
    }
    op = ops.get(orientation)
    return a if op is None else np.ascontiguousarray(op(a))


# --- writing -----------------------------------------------------------------------------------


def write_image(
    path: str | os.PathLike,
    image: Float[AnyArray, "H W *C"] | ArrayInput,
    *,
    bits: int = 8,
    quality: int = 95,
) -> Path:
    """Write a float image in [0, 1] atomically.

    Args:
        path: target file; the format follows the suffix (``.png``, ``.jpg``/``.jpeg``,
            ``.tif``/``.tiff``, ``.bmp``, ``.gif``, ``.webp``).
        image: ``(H, W)``, ``(H, W, 1)``, ``(H, W, 3)`` or ``(H, W, 4)`` (straight alpha)
            float values in [0, 1] (NumPy or JAX array); values are rounded to the nearest
            level. Values within 1e-6 outside [0, 1] (float rounding) are clipped.
        bits: 8, or 16 (PNG only).
        quality: JPEG/WebP quality (1-95).

    Returns:
        The path written.

    Raises:
        ImageError: bad shape, NaN or values outside [0, 1], unsupported bit depth for the
            format, alpha for JPEG, unknown suffix.

    Examples:
        >>> import os, tempfile
        >>> import numpy as np
        >>> import diffffd
        >>> rgba = np.zeros((4, 4, 4))
        >>> rgba[..., 0] = rgba[..., 3] = 1.0  # opaque red
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = diffffd.write_image(os.path.join(folder, "red.png"), rgba, bits=16)
        ...     print(path.name, diffffd.read_image(path)[0, 0])
        red.png [1. 0. 0. 1.]
    """
    path = Path(path)
    a = _check_for_writing(image)
    fmt = _PILLOW_FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise ImageError(
            f"cannot tell the image format from the suffix of {path}; use one of "
            f"{sorted(_PILLOW_FORMATS)}."
        )
    if bits not in (8, 16):
        raise ImageError(f"`bits` must be 8 or 16; got {bits!r}.")
    if bits == 16 and fmt != "PNG":
        raise ImageError(f"16-bit output is only supported for PNG; {path.name} is {fmt}.")
    if fmt == "JPEG" and a.shape[2] == 4:
        raise ImageError(
            f"JPEG cannot store alpha; drop the alpha channel or write PNG instead of {path.name}."
        )
    if not path.parent.exists():
        raise ImageError(f"folder {path.parent} does not exist; create it before writing {path}.")

    if bits == 16:
        levels = np.round(a * 65535.0).astype(np.uint16)
        payload = _encode_png16(levels)
    else:
        payload = None
        levels = np.round(a * 255.0).astype(np.uint8)

    with atomic_path(path, error=ImageError) as tmp:
        with open(tmp, "wb") as fh:
            if payload is not None:
                fh.write(payload)
            else:
                _save_pillow(fh, levels, fmt, quality)
            fh.flush()
            os.fsync(fh.fileno())
    return path


def _check_for_writing(image: ArrayInput) -> np.ndarray:
    try:
        a = np.asarray(image)
    except Exception as exc:  # noqa: BLE001 - anything that is not array-like
        raise ImageError(f"`image` must be an array; got {type(image).__name__} ({exc}).") from None
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[2] not in (1, 3, 4) or a.shape[0] == 0 or a.shape[1] == 0:
        raise ImageError(
            "`image` must have shape (H, W) or (H, W, C) with C in {1, 3, 4} and H, W > 0; "
            f"got {tuple(np.shape(image))}."
        )
    if a.dtype.kind not in "fiub":
        raise ImageError(f"`image` must be a float array in [0, 1]; got dtype {a.dtype}.")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0][:2])
        raise ImageError(f"`image` has a NaN or infinite value at pixel (row, col) = {bad}.")
    lo, hi = float(a.min()), float(a.max())
    if lo < -1e-6 or hi > 1 + 1e-6:
        raise ImageError(
            f"`image` values must lie in [0, 1]; got [{lo:.6g}, {hi:.6g}]. Scale 8-bit data by "
            "1/255 first."
        )
    return np.clip(a, 0.0, 1.0)


def _save_pillow(fh, levels: np.ndarray, fmt: str, quality: int) -> None:
    from PIL import Image

    c = levels.shape[2]
    mode = {1: "L", 3: "RGB", 4: "RGBA"}[c]
    im = Image.fromarray(levels[..., 0] if c == 1 else levels, mode=mode)
    kwargs = {"quality": int(quality)} if fmt in ("JPEG", "WEBP") else {}
    try:
        im.save(fh, format=fmt, **kwargs)
    except (OSError, ValueError) as exc:
        raise ImageError(f"cannot write a {mode} image as {fmt}: {exc}") from None


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    crc = zlib.crc32(kind + body) & 0xFFFFFFFF
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", crc)


def _encode_png16(levels: np.ndarray) -> bytes:
    h, w, c = levels.shape
    colour = {1: 0, 3: 2, 4: 6}[c]
    rows = levels.astype(">u2").reshape(h, w * c).view(np.uint8)
    # Filter "Up" on every row (row 0: "None"), vectorised; it compresses images well.
    up = rows.copy()
    up[1:] = rows[1:] - rows[:-1]
    filt = np.full((h, 1), 2, np.uint8)
    filt[0] = 0
    up[0] = rows[0]
    raw = np.concatenate([filt, up], axis=1).tobytes()
    ihdr = struct.pack(">IIBBBBB", w, h, 16, colour, 0, 0, 0)
    return (
        _PNG_SIGNATURE
        + _png_chunk(b"IHDR", ihdr)
        + _png_chunk(b"IDAT", zlib.compress(raw, 6))
        + _png_chunk(b"IEND", b"")
    )
