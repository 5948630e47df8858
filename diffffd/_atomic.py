"""Atomic file writes: a temporary file in the target's folder, then :func:`os.replace`.

Also the checks every command runs on its outputs before any work (:func:`check_output`),
several outputs written all or none (:class:`OutputSet`), and one-line messages for
operating-system errors (:func:`os_error_message`).

On any failure the temporary file is removed and an existing target is left untouched, so no
reader ever sees a half-written file. The file gets the permissions a plain ``open()`` would
give (``0o666`` minus the umask), not ``mkstemp``'s ``0o600``.
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from diffffd._errors import DiffffdError, OutputError

__all__ = [
    "atomic_path",
    "write_bytes_atomic",
    "check_output",
    "OutputSet",
    "os_error_message",
]

_ERRNO_WORDS = {
    errno.EACCES: "permission denied",
    errno.EPERM: "permission denied",
    errno.EROFS: "read-only file system",
    errno.ENOSPC: "no space left on the device (disk full)",
    errno.EDQUOT: "disk quota exceeded",
    errno.EISDIR: "it is a folder",
    errno.ENOTDIR: "a part of the path is not a folder",
    errno.EBUSY: "the path is busy (a mount point or a folder in use)",
    errno.ENAMETOOLONG: "the file name is too long",
    errno.ENOENT: "no such file or folder",
}


def os_error_message(exc: OSError, path: str | os.PathLike | None = None) -> str:
    """One line for an :class:`OSError` while writing: what failed and why, in words."""
    where = exc.filename if exc.filename is not None else path
    why = _ERRNO_WORDS.get(exc.errno or -1, exc.strerror or str(exc))
    return f"cannot write {where}: {why}." if where is not None else f"cannot write: {why}."


def _probe_writable(folder: Path, target: Path, error: type[DiffffdError] = OutputError) -> None:
    """Create and remove a file in ``folder``: the only test that sees read-only mounts and
    permissions (``os.access`` says yes to root on a read-only bind mount)."""
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{target.name}.", suffix=".probe")
    except OSError as exc:
        raise error(
            f"cannot write {target}: folder {folder}: "
            f"{_ERRNO_WORDS.get(exc.errno or -1, exc.strerror or str(exc))}; choose another "
            "folder."
        ) from None
    os.close(fd)
    os.unlink(tmp)


def check_output(
    path: str | os.PathLike,
    *,
    suffixes: Sequence[str] | None = None,
    what: str = "the output",
    folder: bool = False,
    option: str | None = None,
    error: type[DiffffdError] = OutputError,
) -> Path:
    """Check, before any work, that ``path`` can be written; return it as a :class:`Path`.

    A file output (``folder=False``): the path is not a folder (nor ends in ``/``), its suffix
    is one of ``suffixes`` (lower case, with the dot; ``None``: any), its folder exists and a
    file can be created there. A folder output (``folder=True``): an existing path is a
    folder, and the folder or its parent is writable.

    Args:
        what: what is written there, for the message (``"a mesh file (JSON)"``).
        option: the command-line option that named the path (``"-o"``), for the message.
        error: the exception type (a writer's own, e.g. ``ImageError``).

    Raises:
        OutputError: (or ``error``) the message names the path (and the option) and the fix.
    """
    text = os.fspath(path)
    p = Path(text)
    by = f"{option} {text}" if option else text
    if folder:
        if p.exists() and not p.is_dir():
            raise error(f"{by}: exists and is not a folder; {what} is a folder.")
        probe = p if p.is_dir() else p.parent
        if not probe.is_dir():
            raise error(
                f"{by}: folder {probe} does not exist; create it before writing {what} there."
            )
        _probe_writable(probe, p, error)
        return p
    if text.endswith(("/", os.sep)) or p.is_dir():
        hint = f" such as {p / ('out' + suffixes[0])}" if suffixes else ""
        raise error(f"{by}: is a folder; {what} is a file: give a file name{hint}.")
    if suffixes is not None:
        allowed = tuple(x.lower() for x in suffixes)
        if p.suffix.lower() not in allowed:
            got = f"the suffix {p.suffix!r}" if p.suffix else "no suffix"
            raise error(
                f"{by}: {got} does not match {what}; use a name ending in {', '.join(allowed)}."
            )
    parent = p.parent
    if not parent.exists():
        raise error(f"{by}: folder {parent} does not exist; create it before writing {p}.")
    if not parent.is_dir():
        raise error(f"{by}: {parent} is not a folder.")
    _probe_writable(parent, p, error)
    return p


class OutputSet:
    """Several outputs written all or none.

    :meth:`stage` gives, for a final path, a temporary path in the same folder with the same
    suffix (so writers that pick the format from the suffix work); write there. On leaving
    the ``with`` block without an exception every staged file replaces its target
    (:func:`os.replace`); on any exception (including ``KeyboardInterrupt``) every staged file
    and :meth:`scratch` folder is removed and no target is touched.
    """

    def __init__(self):
        self._staged: list[tuple[Path, Path]] = []
        self._scratch: list[Path] = []

    def __enter__(self) -> OutputSet:
        return self

    def stage(self, path: str | os.PathLike) -> Path:
        path = Path(path)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
        os.close(fd)
        self._staged.append((Path(tmp), path))
        return Path(tmp)

    def scratch(self, folder: str | os.PathLike) -> Path:
        """A temporary folder inside ``folder``, removed when the block ends."""
        d = Path(tempfile.mkdtemp(dir=folder, prefix=".diffffd-scratch."))
        self._scratch.append(d)
        return d

    def __exit__(self, kind, exc, tb) -> None:
        try:
            if kind is None:
                mode = _file_mode()
                for tmp, target in self._staged:
                    os.chmod(tmp, mode)
                    os.replace(tmp, target)
                self._staged = []
        finally:
            for tmp, _ in self._staged:
                try:
                    os.unlink(tmp)
                except FileNotFoundError:
                    pass
            for d in self._scratch:
                shutil.rmtree(d, ignore_errors=True)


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
