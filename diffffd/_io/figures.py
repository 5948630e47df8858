"""Writing matplotlib figures to files, atomically."""

from __future__ import annotations

import os
from pathlib import Path

from diffffd._atomic import atomic_path
from diffffd._errors import ImageError

__all__ = ["save_figure"]

_FORMATS = {".png": "png", ".pdf": "pdf", ".svg": "svg", ".jpg": "jpg", ".jpeg": "jpg"}


def save_figure(fig, path: str | os.PathLike, *, dpi: float | None = None) -> Path:
    """Write the matplotlib figure ``fig`` to ``path`` (format from the suffix), atomically.

    (Argument order as in ``fig.savefig(path)``.) Suffixes: png, pdf, svg, jpg/jpeg.

    The figure is rendered to a temporary file in the target's folder, which then replaces
    the target; if rendering fails nothing is left behind and an existing file is untouched.

    Returns:
        The path written.

    Raises:
        ImageError: unknown suffix or missing folder.
    """
    path = Path(path)
    fmt = _FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise ImageError(
            f"cannot tell the figure format from the suffix of {path}; use one of "
            f"{sorted(_FORMATS)}."
        )
    with atomic_path(path, error=ImageError) as tmp:
        fig.savefig(tmp, format=fmt, dpi=dpi)
    return path
