"""Writing animations: GIF, MP4 or a folder of PNG frames, resumable and atomic.

:func:`write_animation` renders the frames of a :class:`~diffffd._keyframes.PoseBatch` with
:func:`diffffd._animate.render_frames` and writes them to ``path``:

- ``*.gif``: an animated GIF (Pillow) that loops forever (``loop=0``), with one **global
  palette** of 256 colours (255 plus a transparent index for images with alpha; alpha below
  1/2 is transparent), computed by median cut refined by k-means from up to 16 frames spread
  over the animation.
  Every pixel is mapped to its exact nearest palette colour (squared RGB distance) after an
  **ordered dither** (an 8 x 8 Bayer pattern as large as the palette's median colour spacing,
  at most 32 levels, fixed to the pixel grid; colours the palette holds exactly are not
  dithered), so gradients do not band and still regions do not shimmer between
  frames (``dither=False``: the nearest colour alone; ``dither=True``: Pillow's
  Floyd-Steinberg). GIF times are in hundredths of a second, so frame ``i`` lasts
  ``10 * (round(100 (i + 1) / fps) - round(100 i / fps))`` ms: per-frame durations that add up
  to the right total (:func:`gif_durations`). Pillow merges a frame identical to the previous
  one into it, adding their durations; browsers slow down frames shorter than 2/100 s
  (``fps > 50``).
- ``*.mp4``: H.264 (libx264, ``yuv420p``, CRF 18 by default) through the ffmpeg binary that
  ``imageio-ffmpeg`` ships. yuv420p needs even sizes: an odd width or height is padded with
  one column at the right or one row at the bottom in the background colour (the last
  column or row repeated when the background is a backdrop image), and
  :attr:`AnimationResult.padded` says so. Alpha is composited over black.
- anything else without a suffix (or an existing folder): a folder of PNG frames
  ``frame_00000.png``, ``frame_00001.png``, ... (8 bits per channel, the image's channels).

**Frames folder and resuming.** Frames are always written first as PNG files (8 bits, rounded)
into a frames folder -- the output folder itself for PNG output, ``<path>.frames/`` next to a
GIF/MP4 -- together with ``manifest.json``::

    {"format": "diffffd-frames", "version": "1.0", "scene_hash": "<sha256>",
     "n_frames": T, "frames": {"frame_00000.png": "<sha256 of the file>", ...}}

which is rewritten (atomically) after every finished frame. The GIF/MP4 is then assembled from
the PNG files, so an interrupted and resumed render gives the same bytes as an uninterrupted
one. ``resume=True`` reuses every frame listed in the manifest whose file exists and whose
bytes still have the recorded hash, and renders the others; a manifest of a different scene is
refused (:class:`ResumeError`). Without ``resume`` any previous frames in the folder are
replaced. After a successful GIF/MP4 the frames folder is removed unless ``keep_frames``.

The **scene hash** (:func:`scene_hash`) is a SHA-256 of everything the frames depend on: the
control mesh (points, triangles, interpolating vertices, tensions, normals, layers), the
subdivision level, the source image array (dtype, shape, bytes), the poses (times, points,
tensions, normals), the output shape, the background, the antialiasing, the effective batch
size, device count and vmap choice (XLA may round the last bits differently otherwise), JAX's
float dtype and version, the frame file format and the PNG compression level. Not the frame
rate: it only changes the GIF/MP4 timing, which is assembled anew every time.

**Atomic writes.** Every file (frame, manifest, GIF, MP4) goes to a temporary file in its
target's folder and then replaces the target with :func:`os.replace`; on failure the temporary
file is removed and an existing target is left as it was. (No ``fsync``: a frame torn by a
power cut has the wrong hash and is rendered again on resume.)
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
import struct
import time
import warnings
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from jaxtyping import ArrayLike, Float

from diffffd._animate import RenderSettings, background_of
from diffffd._atomic import atomic_path, check_output, write_bytes_atomic
from diffffd._deprecate import settings_keywords
from diffffd._errors import DiffffdError, FileFormatError, ImageError, KeyframeError, ResumeError
from diffffd._keyframes import PoseBatch
from diffffd._surface import Surface
from diffffd._typing import ArrayInput

__all__ = [
    "AnimationResult",
    "FilmOptions",
    "ResumeError",
    "gif_durations",
    "output_kind",
    "scene_hash",
    "write_animation",
    "write_frames",
    "FrameJob",
    "MANIFEST",
]

#: Name of the manifest file in a frames folder.
MANIFEST = "manifest.json"
_FRAMES_FORMAT = "diffffd-frames"
_FRAMES_VERSION = "1.0"
_FRAME_RE = re.compile(r"^frame_(\d+)\.png$")
_PALETTE_FRAMES = 16
_PALETTE_PIXELS = 1 << 18


@dataclass(frozen=True)
class AnimationResult:
    """What :func:`write_animation` wrote.

    Attributes:
        path: the GIF/MP4 file or the PNG frames folder.
        kind: ``"gif"``, ``"mp4"`` or ``"png"``.
        n_frames: frames in the animation.
        rendered: frames rendered by this call.
        reused: finished frames taken over from an interrupted run (``resume=True``).
        frames_dir: the folder holding the PNG frames, or ``None`` once they are removed
            (GIF/MP4 without ``keep_frames``).
        scene_hash: the hash recorded in the manifest.
        padded: ``(H, W)`` of an MP4 whose odd frame size was padded to even with the
            background (one row at the bottom / one column at the right), else ``None``.

    Examples:
        >>> from pathlib import Path
        >>> from diffffd._io.film import AnimationResult
        >>> result = AnimationResult(
        ...     Path("walk.mp4"), "mp4", n_frames=12, rendered=7, reused=5, frames_dir=None,
        ...     scene_hash="9f2c...", padded=(34, 46),
        ... )
        >>> result.rendered + result.reused == result.n_frames, result.padded
        (True, (34, 46))
    """

    path: Path
    kind: str
    n_frames: int
    rendered: int
    reused: int
    frames_dir: Path | None
    scene_hash: str
    padded: tuple[int, int] | None = None


def _check_fps(fps: object) -> float:
    if isinstance(fps, bool) or not isinstance(fps, int | float | np.number):
        raise DiffffdError(f"`fps` must be a positive number; got {fps!r}.")
    if not math.isfinite(fps) or fps <= 0:
        raise DiffffdError(f"`fps` must be positive and finite; got {fps}.")
    return float(fps)


def _check_level(value: object, name: str, top: int) -> int:
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer):
        raise DiffffdError(f"`{name}` must be an integer in [0, {top}]; got {value!r}.")
    if not 0 <= value <= top:
        raise DiffffdError(f"`{name}` must be an integer in [0, {top}]; got {value!r}.")
    return int(value)


def _check_bool_dither(value) -> None:
    if not isinstance(value, bool | np.bool_):
        raise DiffffdError(f"`dither` must be 'ordered', True or False; got {value!r}.")


@dataclass(frozen=True)
class FilmOptions:
    """How :func:`write_animation` writes the film (the frames come from a
    :class:`~diffffd._animate.RenderSettings`).

    Attributes:
        fps: frames per second (GIF durations, MP4 rate), positive and finite.
        resume: reuse the finished frames of an interrupted run of the same scene.
        frames_dir: where the PNG frames and manifest go for GIF/MP4 output; ``None``:
            ``<path>.frames`` next to the output.
        keep_frames: keep the frames folder after a successful GIF/MP4.
        dither: how GIF pixels get their palette colours: ``"ordered"`` (default) adds an
            8 x 8 Bayer threshold pattern of the palette's colour spacing (at most 32 levels)
            before the exact nearest colour, to the colours the palette does not hold (smooth gradients do not band, and a still region stays the same
            from frame to frame: the pattern is fixed to the pixel grid); ``False``: the
            nearest colour alone (bands on gradients); ``True``: Pillow's Floyd-Steinberg
            (least banding, but still regions shimmer between frames).
        crf: x264 constant rate factor for MP4, ``0`` (lossless) to ``51``; 18 is visually
            lossless.
        png_compression: zlib level ``0``-``9`` of the PNG frames (1: fast, 9: small).

    Raises:
        DiffffdError: a value out of range (the message names the field).

    Examples:
        >>> from diffffd._io.film import FilmOptions
        >>> FilmOptions(fps=12, crf=23)  # doctest: +NORMALIZE_WHITESPACE
        FilmOptions(fps=12.0, resume=False, frames_dir=None, keep_frames=False,
                    dither='ordered', crf=23, png_compression=1)
        >>> FilmOptions(fps=0)
        Traceback (most recent call last):
        ...
        diffffd._errors.DiffffdError: `fps` must be positive and finite; got 0.
    """

    fps: float | int = 24.0
    resume: bool = False
    frames_dir: str | os.PathLike | None = None
    keep_frames: bool = False
    dither: bool | str = "ordered"
    crf: int = 18
    png_compression: int = 1

    def __post_init__(self):
        object.__setattr__(self, "fps", _check_fps(self.fps))
        if not (isinstance(self.dither, str) and self.dither == "ordered"):
            _check_bool_dither(self.dither)
            object.__setattr__(self, "dither", bool(self.dither))
        for name in ("resume", "keep_frames"):
            value = getattr(self, name)
            if not isinstance(value, bool | np.bool_):
                raise DiffffdError(f"`{name}` must be True or False; got {value!r}.")
            object.__setattr__(self, name, bool(value))
        d = self.frames_dir
        if d is not None and not isinstance(d, str | os.PathLike):
            raise DiffffdError(f"`frames_dir` must be a folder path or None; got {d!r}.")
        object.__setattr__(self, "crf", _check_level(self.crf, "crf", 51))
        object.__setattr__(
            self, "png_compression", _check_level(self.png_compression, "png_compression", 9)
        )


def output_kind(path: str | os.PathLike) -> str:
    """``"gif"``, ``"mp4"`` or ``"png"`` (a frames folder) from an output path.

    A path ending in ``/``, an existing folder, or a name without a suffix is a folder.

    Raises:
        FileFormatError: another suffix (e.g. ``.png``, ``.avi``).
    """
    text = os.fspath(path)
    p = Path(text)
    suffix = p.suffix.lower()
    if suffix == ".gif":
        return "gif"
    if suffix == ".mp4":
        return "mp4"
    if text.endswith(("/", os.sep)) or p.is_dir() or suffix == "":
        return "png"
    raise FileFormatError(
        f"cannot tell the animation format of {text!r}: use a .gif or .mp4 file, or a folder "
        "(ending in '/') for PNG frames."
    )


# --- hashing -----------------------------------------------------------------------------------


def _feed(h, name: str, value: ArrayInput | None) -> None:
    h.update(name.encode() + b"\0")
    if value is None:
        h.update(b"none\0")
        return
    a = np.ascontiguousarray(np.asarray(value))
    h.update(f"{a.dtype.str}{a.shape}\0".encode())
    h.update(a.tobytes())


@settings_keywords("render", RenderSettings)
def scene_hash(
    surface: Surface,
    image: Float[ArrayLike, "Hs Ws *C"] | ArrayInput,
    poses: PoseBatch,
    render: RenderSettings,
    *,
    png_compression: int = 1,
) -> str:
    """SHA-256 (hex) of everything the frames of an animation depend on (module docstring).

    ``render`` is what :func:`write_animation` renders with: every field of it enters the hash
    (``shape=None`` as the image's shape, ``"source"`` as the image, ``vmap=None`` and the
    batch size as they resolve on this machine).
    """
    import jax
    import jax.numpy as jnp

    from diffffd._animate import effective_batch_size, use_vmap

    render = _check_render(render)
    image = np.asarray(image)
    shape = tuple(image.shape[:2]) if render.shape is None else render.shape
    background = background_of(render, image)
    h = hashlib.sha256()
    h.update(f"{_FRAMES_FORMAT}/{_FRAMES_VERSION}\0".encode())
    mesh = surface.mesh
    for name in ("points", "triangles", "tension", "normal", "layers"):
        _feed(h, f"mesh.{name}", getattr(mesh, name))
    _feed(h, "mesh.interpolating", np.asarray(mesh.interpolating, np.int64))
    _feed(h, "levels", np.int64(surface.levels))
    _feed(h, "image", image)
    for name in ("times", "points", "tension", "normal"):
        _feed(h, f"poses.{name}", np.asarray(getattr(poses, name), np.float64))
    _feed(h, "shape", np.asarray(tuple(shape)[:2], np.int64))
    _feed(h, "background", None if background is None else np.asarray(background, np.float64))
    _feed(h, "antialias", np.asarray(repr(render.antialias)))
    vmapped = use_vmap() if render.vmap is None else render.vmap
    batching = [effective_batch_size(render.batch_size), len(jax.devices()), int(vmapped)]
    _feed(h, "batch", np.asarray(batching))
    _feed(h, "png_compression", np.int64(png_compression))
    _feed(h, "jax", np.asarray(f"{jax.__version__} {jnp.dtype(jnp.result_type(float))}"))
    return h.hexdigest()


# --- atomic files ------------------------------------------------------------------------------


def _write_bytes(path: Path, data: bytes) -> None:
    write_bytes_atomic(path, data, fsync=False, error=FileFormatError)


# --- frames folder -----------------------------------------------------------------------------


def _frame_name(i: int, n_frames: int) -> str:
    return f"frame_{i:0{max(5, len(str(n_frames - 1)))}d}.png"


def _to_uint8(frame: np.ndarray) -> np.ndarray:
    a = np.asarray(frame, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise ImageError("a rendered frame has NaN or infinite values; check the poses.")
    return np.round(np.clip(a, 0.0, 1.0) * 255.0).astype(np.uint8)


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    crc = zlib.crc32(kind + body) & 0xFFFFFFFF
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", crc)


def _png_bytes(levels: np.ndarray, compress_level: int) -> bytes:
    """An 8-bit PNG of ``(H, W)`` or ``(H, W, C)`` uint8 levels (gray, gray + alpha, RGB,
    RGBA): the "Up" filter on every row and zlib at ``compress_level`` -- as small as Pillow's
    adaptive filters on rendered frames at about half the time, and the same bytes for the
    same frame on every run."""
    a = levels if levels.ndim == 3 else levels[..., None]
    h, w, c = a.shape
    rows = a.reshape(h, w * c)
    up = rows.copy()
    up[1:] -= rows[:-1]  # modulo 256
    raw = np.concatenate([np.full((h, 1), 2, np.uint8), up], axis=1).tobytes()
    ihdr = struct.pack(">IIBBBBB", w, h, 8, {1: 0, 2: 4, 3: 2, 4: 6}[c], 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _png_chunk(b"IHDR", ihdr)
        + _png_chunk(b"IDAT", zlib.compress(raw, compress_level))
        + _png_chunk(b"IEND", b"")
    )


def _read_frame(path: Path) -> np.ndarray:
    """A frame PNG as ``(H, W, C)`` uint8 (C = 1, 2, 3 or 4)."""
    from PIL import Image

    with Image.open(path) as im:
        im.load()
        a = np.asarray(im)
    return a[..., None] if a.ndim == 2 else a


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class _Manifest:
    def __init__(self, folder: Path, digest: str, n_frames: int):
        self.path = folder / MANIFEST
        self.digest = digest
        self.n_frames = n_frames
        self.frames: dict[str, str] = {}

    def save(self) -> None:
        doc = {
            "format": _FRAMES_FORMAT,
            "version": _FRAMES_VERSION,
            "scene_hash": self.digest,
            "n_frames": self.n_frames,
            "frames": dict(sorted(self.frames.items())),
        }
        _write_bytes(self.path, (json.dumps(doc, indent=1) + "\n").encode())

    def load_finished(self) -> None:
        """Take over the finished frames of an existing manifest (resume)."""
        try:
            doc = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise FileFormatError(f"{self.path}: not a readable frames manifest ({exc}).") from None
        if not isinstance(doc, dict) or doc.get("format") != _FRAMES_FORMAT:
            raise FileFormatError(
                f'{self.path}: $.format: expected "{_FRAMES_FORMAT}"; this is not a diffffd '
                "frames manifest."
            )
        if str(doc.get("version", "")).split(".")[0] != _FRAMES_VERSION.split(".")[0]:
            raise FileFormatError(
                f"{self.path}: $.version: unsupported frames manifest version "
                f"{doc.get('version')!r}; expected {_FRAMES_VERSION}."
            )
        frames = doc.get("frames")
        if not isinstance(frames, dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in frames.items()
        ):
            raise FileFormatError(f"{self.path}: $.frames: expected an object of file hashes.")
        if doc.get("scene_hash") != self.digest or doc.get("n_frames") != self.n_frames:
            raise ResumeError(
                f"cannot resume into {self.path.parent}: its frames belong to a different scene "
                f"or settings (manifest hash {str(doc.get('scene_hash'))[:12]}..., "
                f"{doc.get('n_frames')} frames; this render {self.digest[:12]}..., "
                f"{self.n_frames} frames). Delete the folder, choose another one, or render "
                "without resume to overwrite it."
            )
        names = {_frame_name(i, self.n_frames) for i in range(self.n_frames)}
        for name, digest in frames.items():
            f = self.path.parent / name
            if name in names and f.is_file() and _sha256(f.read_bytes()) == digest:
                self.frames[name] = digest


def _clear_frames(folder: Path) -> None:
    """Remove this module's files (frame PNGs, manifest) from ``folder``."""
    for f in folder.iterdir():
        if f.is_file() and (_FRAME_RE.match(f.name) or f.name == MANIFEST):
            f.unlink()


# --- assembling ---------------------------------------------------------------------------------


def gif_durations(n_frames: int, fps: float) -> list[int]:
    """Per-frame GIF durations in ms: whole hundredths of a second adding up to ``n / fps``."""
    ticks = np.round(100.0 * np.arange(n_frames + 1) / fps).astype(np.int64)
    return [int(10 * d) for d in np.diff(ticks)]


def _rgb_alpha(a: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """``(H, W, 3)`` colour and ``(H, W)`` alpha (or None) of a ``(H, W, C)`` uint8 frame."""
    c = a.shape[2]
    colour = np.repeat(a[..., :1], 3, axis=2) if c in (1, 2) else a[..., :3]
    alpha = a[..., -1] if c in (2, 4) else None
    return np.ascontiguousarray(colour), alpha


def _global_palette(files: list[Path], has_alpha: bool) -> np.ndarray:
    """A median-cut palette refined by 8 k-means passes: ``(P, 3)`` uint8 of distinct
    colours, ``P <= 256`` (255 with alpha), from up to 16 frames spread over the animation (opaque pixels only), at most
    ``2**18`` pixels sampled with a fixed stride."""
    from PIL import Image

    pick = np.unique(np.linspace(0, len(files) - 1, min(len(files), _PALETTE_FRAMES)).round())
    pixels = []
    for i in pick.astype(int):
        colour, alpha = _rgb_alpha(_read_frame(files[i]))
        px = colour.reshape(-1, 3)
        if alpha is not None:
            px = px[alpha.reshape(-1) >= 128]
        pixels.append(px)
    px = np.concatenate(pixels)
    if px.shape[0] == 0:
        px = np.zeros((1, 3), np.uint8)
    step = max(1, -(-px.shape[0] // _PALETTE_PIXELS))
    px = np.ascontiguousarray(px[::step])
    q = Image.fromarray(px[:, None, :], mode="RGB").quantize(
        colors=255 if has_alpha else 256,
        method=Image.Quantize.MEDIANCUT,
        kmeans=8,  # k-means passes refine the median cut (less banding: experiments/README)
        dither=Image.Dither.NONE,
    )
    used = int(np.asarray(q).max()) + 1
    pal = np.asarray(q.getpalette()[: 3 * used], np.uint8).reshape(-1, 3)
    _, first = np.unique(pal, axis=0, return_index=True)
    return pal[np.sort(first)]


def _bayer(n: int = 8) -> np.ndarray:
    """The ``n x n`` Bayer threshold matrix, values ``(k + 1/2) / n**2 - 1/2`` in (-1/2, 1/2)."""
    m = np.zeros((1, 1))
    while m.shape[0] < n:
        m = np.block([[4 * m, 4 * m + 2], [4 * m + 3, 4 * m + 1]])
    return (m + 0.5) / m.size - 0.5


def _colour_spacing(colours: np.ndarray) -> float:
    """The median distance (RGB levels) from a palette colour to its nearest other one."""
    from scipy.spatial import cKDTree

    if colours.shape[0] < 2:
        return 0.0
    d, _ = cKDTree(colours.astype(np.float64)).query(colours.astype(np.float64), k=2)
    return float(np.median(d[:, 1]))


#: The ordered dither's largest amplitude (RGB levels): a palette of a few far-apart colours
#: (a flat picture) would otherwise be dithered between them.
_MAX_DITHER = 32.0


def _ordered_dither(colour: np.ndarray, amplitude: float) -> np.ndarray:
    """``colour`` ``(H, W, 3)`` uint8 plus the 8 x 8 Bayer pattern times ``amplitude``
    (RGB levels, the same offset on the three channels), rounded and clipped to uint8."""
    h, w = colour.shape[:2]
    b = _bayer(8)
    t = np.stack([b, b.T, b[::-1, ::-1]], axis=-1)  # decorrelated channels
    t = np.tile(t, (-(-h // 8), -(-w // 8), 1))[:h, :w]
    out = colour.astype(np.float64) + amplitude * t
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


class _NearestColour:
    """Exact nearest-palette-colour mapping (squared RGB distance), memoised per colour in a
    table over all 2**24 colours, so later frames mostly look their colours up."""

    def __init__(self, colours: np.ndarray):
        from scipy.spatial import cKDTree

        self.tree = cKDTree(colours.astype(np.float64))
        self.table = np.full(1 << 24, -1, np.int16)

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        c = rgb.astype(np.int32)
        code = (c[..., 0] << 16) | (c[..., 1] << 8) | c[..., 2]
        idx = self.table[code]
        missing = idx < 0
        if missing.any():
            new = np.unique(code[missing])
            query = np.stack([new >> 16, (new >> 8) & 255, new & 255], axis=1)
            self.table[new] = self.tree.query(query.astype(np.float64))[1]
            idx = self.table[code]
        return idx.astype(np.uint8)


def _stored_palette(colours: np.ndarray) -> list[int]:
    """``colours`` extended to 256 distinct entries (so Pillow keeps every index as is)."""
    n = colours.shape[0]
    taken = {tuple(c) for c in colours.tolist()}
    filler = []
    k = 0
    while len(filler) < 256 - n:
        c = (k & 255, (k >> 8) & 255, 255 - ((k >> 16) & 255))
        if c not in taken:
            filler.append(c)
        k += 1
    stored = np.concatenate([colours, np.asarray(filler, np.uint8).reshape(-1, 3)])
    return stored.astype(np.uint8).ravel().tolist()


def _write_gif(
    target: Path,
    files: list[Path],
    fps: float,
    *,
    dither: bool | str,
    progress: bool,
) -> None:
    from PIL import Image
    from tqdm.auto import tqdm

    first = _read_frame(files[0])
    has_alpha = first.shape[2] in (2, 4)
    colours = _global_palette(files, has_alpha)
    used = colours.shape[0]
    stored = _stored_palette(colours)
    amplitude = min(_colour_spacing(colours), _MAX_DITHER) if dither == "ordered" else 0.0
    if dither is True:
        # Pillow's Floyd-Steinberg against the palette (entries past `used` copy entry 0).
        pal_img = Image.new("P", (1, 1))
        pal_img.putpalette(
            np.concatenate([colours, np.repeat(colours[:1], 256 - used, 0)]).ravel().tolist()
        )
    else:
        nearest = _NearestColour(colours)

    def indexed():
        for f in tqdm(files, disable=not progress, unit="frame", desc="gif", leave=False):
            colour, alpha = _rgb_alpha(_read_frame(f))
            if dither is True:
                rgb = Image.fromarray(colour, mode="RGB")
                q = rgb.quantize(palette=pal_img, dither=Image.Dither.FLOYDSTEINBERG)
                idx = np.array(q)
                idx[idx >= used] = 0
            else:
                idx = nearest(colour)
                if amplitude:  # colours the palette holds exactly stay (a flat grey on black)
                    inexact = np.any(colours[idx] != colour, axis=-1)
                    idx = np.where(inexact, nearest(_ordered_dither(colour, amplitude)), idx)
            if has_alpha:
                idx[alpha < 128] = 255
            im = Image.fromarray(idx, mode="P")
            im.putpalette(stored)
            yield im

    frames = indexed()
    head = next(frames)
    extra = {"transparency": 255, "disposal": 2} if has_alpha else {}
    with atomic_path(target, error=FileFormatError) as tmp:
        # `palette` makes it the global colour table, written once (no local tables).
        head.save(
            tmp,
            format="GIF",
            save_all=True,
            append_images=frames,
            duration=gif_durations(len(files), fps),
            loop=0,
            optimize=False,
            palette=bytes(stored),
            **extra,
        )


def _pad_colour(background: Any, channels: int) -> np.ndarray | None:
    """The uint8 RGB a background colour shows as in an MP4 (alpha over black); ``None`` for a
    backdrop image (padding repeats the edge then)."""
    if background is None:
        return np.zeros(3, np.uint8)
    bg = np.asarray(background, np.float64)
    if bg.ndim >= 2:
        return None
    bg = np.broadcast_to(bg, (channels,)).astype(np.float64)
    level = np.round(np.clip(bg, 0.0, 1.0) * 255.0)
    colour = np.repeat(level[:1], 3) if channels in (1, 2) else level[:3]
    if channels in (2, 4):
        colour = np.round(colour * (level[-1] / 255.0))
    return colour.astype(np.uint8)


def _write_mp4(
    target: Path,
    files: list[Path],
    fps: float,
    *,
    crf: int,
    progress: bool,
    pad: np.ndarray | None = None,
) -> None:
    import imageio_ffmpeg
    from tqdm.auto import tqdm

    h, w = _read_frame(files[0]).shape[:2]
    size = (w + w % 2, h + h % 2)
    with atomic_path(target, suffix=".tmp.mp4", error=FileFormatError) as tmp:
        writer = imageio_ffmpeg.write_frames(
            str(tmp),
            size,
            pix_fmt_in="rgb24",
            pix_fmt_out="yuv420p",
            fps=fps,
            codec="libx264",
            quality=None,
            macro_block_size=1,
            ffmpeg_log_level="error",
            output_params=[
                "-crf",
                str(crf),
                "-f",
                "mp4",
                "-map_metadata",
                "-1",
                "-fflags",
                "+bitexact",
                "-flags:v",
                "+bitexact",
            ],
        )
        with warnings.catch_warnings():
            # imageio-ffmpeg starts ffmpeg with subprocess (fork + exec at once), which JAX's
            # fork hook warns about; exec follows immediately, so no JAX state is used.
            warnings.filterwarnings("ignore", message=r"os\.fork\(\)", category=RuntimeWarning)
            writer.send(None)
        try:
            for f in tqdm(files, disable=not progress, unit="frame", desc="mp4", leave=False):
                colour, alpha = _rgb_alpha(_read_frame(f))
                if alpha is not None:  # composite over black
                    colour = np.round(colour * (alpha[..., None] / 255.0)).astype(np.uint8)
                if colour.shape[:2] != (h, w):
                    raise ImageError(f"{f}: frame size {colour.shape[:2]} differs from {(h, w)}.")
                widths = ((0, h % 2), (0, w % 2), (0, 0))
                if pad is None:
                    colour = np.pad(colour, widths, mode="edge")
                else:
                    full = np.empty((h + h % 2, w + w % 2, 3), np.uint8)
                    full[...] = pad
                    full[:h, :w] = colour
                    colour = full
                writer.send(np.ascontiguousarray(colour).tobytes())
        finally:
            writer.close()


# --- the writer ---------------------------------------------------------------------------------


def _check_render(render: object) -> RenderSettings:
    if not isinstance(render, RenderSettings):
        raise DiffffdError(
            f"`render` must be a diffffd RenderSettings; got {type(render).__name__}."
        )
    return render


def _check_film(film: object) -> FilmOptions:
    if film is None:
        return FilmOptions()
    if not isinstance(film, FilmOptions):
        raise DiffffdError(f"`film` must be a diffffd FilmOptions; got {type(film).__name__}.")
    return film


@settings_keywords("render", RenderSettings)
@settings_keywords("film", FilmOptions)
def write_animation(
    path: str | os.PathLike,
    surface: Surface,
    image: Float[ArrayLike, "Hs Ws *C"] | ArrayInput,
    poses: PoseBatch | object,
    *,
    render: RenderSettings | None = None,
    film: FilmOptions | None = None,
    progress: bool = True,
    on_frame: Callable[[int], None] | None = None,
) -> AnimationResult:
    """Render an animation and write it as GIF, MP4 or PNG frames (see the module docstring).

    Args:
        path: ``*.gif``, ``*.mp4``, or a folder for PNG frames (:func:`output_kind`).
        surface: the :class:`~diffffd._surface.Surface` to deform.
        image: source ``(Hs, Ws)`` or ``(Hs, Ws, C)`` float image in [0, 1].
        poses: the ``T`` frames' poses (:class:`~diffffd._keyframes.PoseBatch`).
        render: how the frames are rendered (output shape, background, antialiasing, batch
            size, vmap): a :class:`~diffffd._animate.RenderSettings`, as
            :func:`diffffd._animate.render_frames`; default ``RenderSettings()``.
        film: how the film is written (frame rate, resume, frames folder, GIF dithering, MP4
            quality, PNG compression): a :class:`FilmOptions`; default ``FilmOptions()``.
        progress: show tqdm progress bars (on stderr).
        on_frame: called with the frame index after each frame is on disk (and in the
            manifest); an exception raised there stops the render, resumably.

    The fields of ``render`` and ``film`` given as keywords (``fps=``, ``shape=``, ...), as
    before, still work but are deprecated.

    Returns:
        An :class:`AnimationResult`.

    Raises:
        FileFormatError: unknown output suffix, missing parent folder, broken manifest.
        ResumeError: ``film.resume`` and the frames folder holds another scene's frames.
        KeyframeError, ImageError, DiffffdError: bad poses, image or settings.

    Examples:
        A three-frame GIF of a 16 x 16 gradient sliding right:

        >>> import tempfile
        >>> from pathlib import Path
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Surface, poses_at, write_animation
        >>> from diffffd._animate import RenderSettings
        >>> from diffffd._io.film import FilmOptions
        >>> points = np.array([[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]])
        >>> mesh = ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> image = np.linspace(0, 1, 16 * 16, dtype=np.float32).reshape(16, 16)
        >>> poses = poses_at(mesh, lambda t: (points + [t, 0.0], None, None), [0.0, 1.0, 2.0])
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     result = write_animation(
        ...         Path(folder) / "slide.gif", Surface(mesh, levels=1), image, poses,
        ...         render=RenderSettings(background=1.0), film=FilmOptions(fps=2),
        ...         progress=False,
        ...     )
        ...     print(result.kind, result.n_frames, result.path.name, result.path.is_file())
        gif 3 slide.gif True
    """
    path = Path(path)
    kind = output_kind(path)
    render = _check_render(RenderSettings() if render is None else render)
    film = _check_film(film)
    if not isinstance(poses, PoseBatch):
        raise KeyframeError(
            "`poses` must be a diffffd.PoseBatch (from Keyframes.sample or poses_at); got "
            f"{type(poses).__name__}."
        )
    n = len(poses)
    if n == 0:
        raise DiffffdError("`poses` holds no frames; sample at least one time.")
    image_np = np.asarray(image)
    digest = scene_hash(surface, image_np, poses, render, png_compression=film.png_compression)
    from diffffd._animate import render_frames

    def frames(todo):
        return render_frames(surface, image, poses, render=render, indices=todo, progress=progress)

    channels = 1 if image_np.ndim == 2 else image_np.shape[2]
    shape = tuple(image_np.shape[:2]) if render.shape is None else render.shape[:2]
    pad = _pad_colour(background_of(render, image_np), channels) if kind == "mp4" else None
    return write_frames(
        path,
        frames,
        FrameJob(n, digest, shape, pad),
        film=film,
        progress=progress,
        on_frame=on_frame,
    )


@dataclasses.dataclass(frozen=True)
class FrameJob:
    """What :func:`write_frames` needs to know of a film besides its frames: the frame count,
    the hash of everything the frames depend on, the frame ``shape`` ``(H, W)`` and the MP4
    padding colour (uint8 RGB, or ``None`` to repeat the edge)."""

    n_frames: int
    digest: str
    shape: tuple[int, ...]
    pad: Any = None


def write_frames(
    path: str | os.PathLike,
    frames: Callable[[list[int]], Any],
    job: FrameJob,
    *,
    film: FilmOptions | None = None,
    progress: bool = True,
    on_frame: Callable[[int], None] | None = None,
) -> AnimationResult:
    """Write a film of ``job.n_frames`` frames as GIF, MP4 or PNG frames, resumably (the
    module docstring): ``frames(indices)`` yields ``(index, frame)`` for the frames still to
    render (frames as :func:`~diffffd._animate.render_frames` gives them).

    Used by :func:`write_animation` (one picture) and the puppet films.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import numpy as np
        >>> def frames(todo):
        ...     return ((i, np.full((4, 4), i / 2.0)) for i in todo)
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     result = write_frames(Path(folder) / "f", frames, FrameJob(3, "x", (4, 4)),
        ...                           progress=False)
        ...     sorted(p.name for p in result.path.iterdir())[:2]
        ['frame_00000.png', 'frame_00001.png']
    """
    path = Path(path)
    kind = output_kind(path)
    film = _check_film(film)
    n, digest = job.n_frames, job.digest
    folder = _frames_folder(path, kind, film.frames_dir)
    manifest = _Manifest(folder, digest, n)
    if film.resume and (folder / MANIFEST).is_file():
        manifest.load_finished()
    rendered = _render_frames_into(manifest, frames, film, on_frame=on_frame)
    result = AnimationResult(path, kind, n, rendered, n - rendered, folder, digest)
    if kind == "png":
        return result
    files = [folder / _frame_name(i, n) for i in range(n)]
    if kind == "gif":
        _write_gif(path, files, film.fps, dither=film.dither, progress=progress)
    else:
        _write_mp4(path, files, film.fps, crf=film.crf, progress=progress, pad=job.pad)
        h, w = job.shape[:2]
        if h % 2 or w % 2:
            result = dataclasses.replace(result, padded=(h + h % 2, w + w % 2))
    if film.keep_frames:
        return result
    _clear_frames(folder)
    try:
        folder.rmdir()
    except OSError:  # the folder holds other files too: leave them
        pass
    return dataclasses.replace(result, frames_dir=None)


def _frames_folder(path: Path, kind: str, frames_dir: str | os.PathLike | None) -> Path:
    """The folder of the PNG frames (checked: its parent exists, it is not a file)."""
    if kind == "png":
        folder = path
    else:
        check_output(path, what=f"a .{kind} animation", error=FileFormatError)
        folder = (
            Path(frames_dir) if frames_dir is not None else path.with_name(path.name + ".frames")
        )
    check_output(folder, folder=True, what="the PNG frames folder", error=FileFormatError)
    return folder


def _render_frames_into(
    manifest: _Manifest,
    render_todo: Callable[[list[int]], Any],
    film: FilmOptions,
    *,
    on_frame: Callable[[int], None] | None,
) -> int:
    """Render the frames missing from ``manifest`` into its folder, each one saved before
    the next; returns how many were rendered.

    The manifest is rewritten at most every :data:`_MANIFEST_EVERY_S` seconds, and at the end
    or when the render stops (an exception, Ctrl-C): rewriting it after every frame made a
    long film quadratic (4 000 frames: 174 s of 314 in manifest writes). A frame written but
    not yet listed is rendered again on resume, never trusted unlisted."""
    folder, n = manifest.path.parent, manifest.n_frames
    # Start the frames iterator (validates poses, image and options) before touching files.
    names = [_frame_name(i, n) for i in range(n)]
    todo = [i for i in range(n) if names[i] not in manifest.frames]
    frames = render_todo(todo)
    folder.mkdir(exist_ok=True)
    if not manifest.frames:
        _clear_frames(folder)
    manifest.save()
    saved_at, unsaved = time.monotonic(), False
    try:
        for i, frame in frames:
            data = _png_bytes(_to_uint8(frame), film.png_compression)
            _write_bytes(folder / names[i], data)
            manifest.frames[names[i]] = _sha256(data)
            unsaved = True
            if time.monotonic() - saved_at >= _MANIFEST_EVERY_S:
                manifest.save()
                saved_at, unsaved = time.monotonic(), False
            if on_frame is not None:
                on_frame(i)
    finally:
        if unsaved:
            manifest.save()
    return len(todo)


#: At most this often (seconds) the frames manifest is rewritten during a render.
_MANIFEST_EVERY_S = 1.0
