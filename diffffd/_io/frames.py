"""Reading films: a video file, an animated GIF or a folder of numbered pictures as frames.

:func:`read_film` returns a :class:`Film`: the frames as one ``(F, H, W, C)`` float32 array in
[0, 1] (C = 1 grey, 3 colour; an alpha channel is dropped, since a film's frames are opaque)
and the frame rate where the file records one.

- **Video** (``.mp4 .mov .avi .mkv .webm .m4v .mpg .mpeg``): decoded by the ffmpeg binary that
  ``imageio-ffmpeg`` ships (``imageio_ffmpeg.read_frames``, RGB, 8 bits), its frame rate from
  the container.
- **Animated GIF** (``.gif``): every frame as Pillow composes it, the frame rate from the
  median frame duration.
- **A folder**: the pictures in it (PNG, JPEG, TIFF, BMP, WebP; :func:`read_image`), ordered
  by the number in their names (``frame_2.png`` before ``frame_10.png``); no frame rate.

A file that cannot be decoded, pictures of different sizes, a folder without pictures or with
a picture whose name has no number raise :class:`~diffffd._errors.ImageError` naming the file.
Grey and colour pictures mixed in one folder are all read as colour; a film whose every frame
is grey (a grey GIF, a video of a grey film, which ffmpeg decodes as RGB) as one channel.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from jaxtyping import Float

from diffffd._errors import ImageError
from diffffd._io.images import read_image
from diffffd._keyframes import MAX_FRAMES

__all__ = ["Film", "read_film", "VIDEO_SUFFIXES", "PICTURE_SUFFIXES"]

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")
PICTURE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp")


@dataclass(frozen=True, eq=False)
class Film:
    """The frames of a film, and its frame rate.

    Attributes:
        frames: ``(F, H, W, C)`` float32 in [0, 1], ``C`` 1 (grey) or 3 (colour).
        fps: frames per second, or ``None`` where the source records none (a folder).
        source: the path read, or ``None``.
        names: the frame files of a folder, in order (empty for a video or GIF).

    Examples:
        >>> import numpy as np
        >>> film = Film(np.zeros((3, 4, 5, 1), np.float32), fps=12.0)
        >>> len(film), film.shape
        (3, (4, 5))
    """

    frames: Float[np.ndarray, "F H W C"]
    fps: float | None = None
    source: Path | None = None
    names: tuple[str, ...] = ()

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` of every frame."""
        return tuple(int(v) for v in self.frames.shape[1:3])


def read_film(path: str | os.PathLike, *, max_frames: int = MAX_FRAMES) -> Film:
    """Read a video file, an animated GIF or a folder of numbered pictures (module docstring).

    Args:
        path: the film.
        max_frames: refuse films of more frames than this.

    Returns:
        A :class:`Film`.

    Raises:
        FileNotFoundError: no such file or folder.
        ImageError: a file that cannot be decoded, frames of different sizes, an unknown
            suffix, a folder without numbered pictures, more than ``max_frames`` frames.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import numpy as np
        >>> from diffffd import write_image
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     for i in (1, 2, 10):
        ...         _ = write_image(Path(folder) / f"f{i}.png", np.full((4, 6), i / 10))
        ...     film = read_film(folder)
        >>> film.frames.shape, film.names, film.fps
        ((3, 4, 6, 1), ('f1.png', 'f2.png', 'f10.png'), None)
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"film not found: {path}")
    if path.is_dir():
        return _read_folder(path, max_frames)
    suffix = path.suffix.lower()
    if suffix == ".gif":
        frames, fps = _read_gif(path, max_frames)
    elif suffix in VIDEO_SUFFIXES:
        frames, fps = _read_video(path, max_frames)
    else:
        raise ImageError(
            f"{path}: {suffix or 'no suffix'} is not a film; give a video "
            f"({', '.join(VIDEO_SUFFIXES)}), an animated .gif or a folder of numbered pictures."
        )
    return Film(_stack(frames, [f"{path} frame {i}" for i in range(len(frames))]), fps, path)


def _too_many(path: Path, n: int, max_frames: int) -> None:
    if n > max_frames:
        raise ImageError(f"{path}: more than {max_frames} frames; give a shorter film.")


def _opaque(a: np.ndarray) -> np.ndarray:
    """``(H, W, C)`` with C 1 or 3: alpha dropped, grey kept as one channel."""
    if a.ndim == 2:
        return a[:, :, None]
    if a.shape[2] in (2, 4):
        return a[:, :, :-1]
    return a


def _stack(frames: list[np.ndarray], names: list[str]) -> np.ndarray:
    if not frames:
        raise ImageError(f"{names[0] if names else 'the film'}: no frames.")
    frames = [_opaque(np.asarray(f, np.float32)) for f in frames]
    shape = frames[0].shape[:2]
    for f, name in zip(frames, names, strict=True):
        if f.shape[:2] != shape:
            raise ImageError(
                f"{name} is {f.shape[1]}x{f.shape[0]} pixels but the first frame is "
                f"{shape[1]}x{shape[0]}; every frame of a film must have the same size."
            )
    if any(f.shape[2] == 3 for f in frames):
        frames = [np.repeat(f, 3, axis=2) if f.shape[2] == 1 else f for f in frames]
    out = np.stack(frames)
    if out.shape[3] == 3 and (out[..., :1] == out[..., 1:]).all():
        out = np.ascontiguousarray(out[..., :1])  # grey in every frame: one channel
    return out


def _frame_number(name: str) -> int | None:
    found = re.findall(r"\d+", Path(name).stem)
    return int(found[-1]) if found else None


def _read_folder(path: Path, max_frames: int) -> Film:
    files = sorted(
        p for p in path.iterdir() if p.is_file() and p.suffix.lower() in PICTURE_SUFFIXES
    )
    if not files:
        raise ImageError(
            f"{path}: the folder holds no pictures ({', '.join(PICTURE_SUFFIXES)}); a film folder "
            "holds numbered frames such as frame_0001.png."
        )
    numbered = []
    for p in files:
        k = _frame_number(p.name)
        if k is None:
            raise ImageError(
                f"{p}: a film folder's pictures must be numbered (frame_0001.png, ...); this "
                "name has no number. Move it out of the folder or rename it."
            )
        numbered.append((k, p))
    numbered.sort()
    for (a, pa), (b, pb) in zip(numbered, numbered[1:], strict=False):
        if a == b:
            raise ImageError(f"{pa} and {pb} have the same frame number {a}; rename one.")
    _too_many(path, len(numbered), max_frames)
    frames = [read_image(p) for _, p in numbered]
    names = [str(p) for _, p in numbered]
    return Film(_stack(frames, names), None, path, tuple(p.name for _, p in numbered))


def _read_gif(path: Path, max_frames: int) -> tuple[list[np.ndarray], float | None]:
    from PIL import Image, ImageSequence, UnidentifiedImageError

    frames, durations = [], []
    try:
        with Image.open(path) as im:
            for frame in ImageSequence.Iterator(im):
                durations.append(frame.info.get("duration", 0) or 0)
                mode = "RGBA" if frame.mode in ("RGBA", "PA", "LA") else "RGB"
                if frame.mode == "L":
                    mode = "L"
                frames.append(np.asarray(frame.convert(mode), np.float32) / 255.0)
                _too_many(path, len(frames), max_frames)
    except ImageError:
        raise
    except UnidentifiedImageError:
        raise ImageError(f"{path}: not a GIF file Pillow can identify.") from None
    except (OSError, SyntaxError, ValueError, EOFError) as exc:
        raise ImageError(f"{path}: corrupt or truncated GIF ({exc}).") from None
    positive = [d for d in durations if d > 0]
    fps = 1000.0 / float(np.median(positive)) if positive else None
    return frames, fps


def _read_video(path: Path, max_frames: int) -> tuple[list[np.ndarray], float | None]:
    import imageio_ffmpeg

    frames = []
    try:
        reader = imageio_ffmpeg.read_frames(str(path), pix_fmt="rgb24")
        meta = next(reader)
        w, h = meta["size"]
        for raw in reader:
            frames.append(np.frombuffer(raw, np.uint8).reshape(h, w, 3).astype(np.float32) / 255)
            _too_many(path, len(frames), max_frames)
        reader.close()
    except ImageError:
        raise
    except (OSError, RuntimeError, StopIteration, ValueError, KeyError) as exc:
        text = " ".join(str(exc).split())[:200]
        raise ImageError(f"{path}: cannot decode the video ({text}).") from None
    if not frames:
        raise ImageError(f"{path}: the video has no frames.")
    fps = meta.get("fps")
    fps = float(fps) if fps and np.isfinite(fps) and fps > 0 else None
    return frames, fps
