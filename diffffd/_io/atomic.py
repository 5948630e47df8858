"""Atomic file writes: a temporary file in the target's folder, then :func:`os.replace`.

On any failure the temporary file is removed and an existing target is left untouched, so no
reader ever sees a half-written file. The file gets the permissions a plain ``open()`` would
give (``0o666`` minus the umask), not ``mkstemp``'s ``0o600``.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from diffffd._errors import DiffffdError

__all__ = ["atomic_path", "write_bytes_atomic"]


def _file_mode() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


@contextmanager
def atomic_path(
    path: str | os.PathLike, *, suffix: str = ".tmp", error: type[DiffffdError] = DiffffdError
) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it replaces ``path``.

    Raises:
        ``error``: the target's folder does not exist.
    """
    path = Path(path)
    if not path.parent.exists():
        raise error(f"folder {path.parent} does not exist; create it before writing {path}.")
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, _file_mode())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def write_bytes_atomic(
    path: str | os.PathLike,
    data: bytes,
    *,
    fsync: bool = True,
    error: type[DiffffdError] = DiffffdError,
) -> Path:
    """Write ``data`` to ``path`` atomically (fsynced before the rename unless ``fsync=False``,
    for files whose content is verified on reading anyway, such as hashed animation frames)."""
    with atomic_path(path, error=error) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            if fsync:
                fh.flush()
                os.fsync(fh.fileno())
    return Path(path)
