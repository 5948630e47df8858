"""Where the editor may read and write: one root folder, and the files it wrote itself.

The editor's server takes paths from the page (save, open, export, fit target). It works
inside one **root folder** (the scene's folder, or ``diffffd edit --root DIR``):

- a relative path is taken from the root (never from the server's working directory);
- a path that leaves the root (``..``, an absolute path elsewhere, a symbolic link that points
  out), or that names a dot-file or passes through a dot-folder, is refused with one message
  that says nothing about what lies outside (whether a file exists there or not);
- reading needs a regular file (a FIFO, a device or a folder is refused before it is
  opened; files are opened with ``O_NONBLOCK`` and checked again with ``fstat``);
- overwriting a file that this editor did not write (in this session, or the scene it was
  started on) needs the page's confirmation (``overwrite: true``);
- an export goes only into a new folder, or into one that holds a diffffd frames manifest
  (``manifest.json`` with ``"format": "diffffd-frames"``).

Recovery files (:func:`recovery_files`): each run writes its own ``OUT.recovery.json``; a file
of that name left by an earlier run (a crash, ``kill -9``) is first moved aside to
``OUT.recovery-YYYYmmdd-HHMMSS.json``, which the page offers until it is restored or discarded.
"""

from __future__ import annotations

import json
import os
import stat
import time
from pathlib import Path

from diffffd._editor.document import EditorError

__all__ = ["Root", "recovery_files", "check_regular"]

#: Bytes read at most from a frames manifest (to tell whether a folder is diffffd's).
MAX_READ_BYTES = 1 << 20


class Root:
    """The editor's root folder and the files it wrote (see the module docstring).

    Args:
        folder: the root folder (made absolute, symbolic links resolved).
        own: files the editor may overwrite without asking (the scene it was started on).
    """

    def __init__(self, folder, own=()):
        self.folder = Path(os.path.realpath(folder))
        self.written: set[Path] = set()
        for p in own:
            self.written.add(Path(os.path.realpath(p)))

    def resolve(self, path, *, what: str) -> Path:
        """``path`` (relative: from the root) as an absolute path inside the root, or
        :class:`EditorError`. Only the path's text is looked at before it is known to be
        inside the root."""
        text = str(path).strip()
        if not text:
            raise EditorError(f"give a {what} path (inside {self.folder}).")
        p = Path(text).expanduser()
        p = p if p.is_absolute() else self.folder / p
        full = Path(os.path.realpath(p))  # symbolic links followed, `..` folded
        if full in self.written:  # e.g. the -o scene named on the command line
            return full
        try:
            rel = full.relative_to(self.folder)
        except ValueError:
            raise EditorError(
                f"{text!r} is outside the editor's folder {self.folder}; the editor reads and "
                "writes only inside it (start `diffffd edit --root DIR` to work elsewhere)."
            ) from None
        if any(part.startswith(".") for part in rel.parts):
            raise EditorError(
                f"{text!r} names a hidden file or folder (a name starting with '.'); the "
                "editor does not read or write those."
            )
        return full

    def show(self, path: Path) -> str:
        """``path`` as the page shows it: relative to the root."""
        try:
            return Path(path).relative_to(self.folder).as_posix()
        except ValueError:
            return str(path)

    def for_reading(self, path, *, what: str) -> Path:
        """A regular file inside the root (checked by :func:`check_regular`)."""
        full = self.resolve(path, what=what)
        try:
            st = os.stat(full)
        except FileNotFoundError:
            raise EditorError(f"{self.show(full)}: no such file in {self.folder}.") from None
        except OSError as exc:
            raise EditorError(f"{self.show(full)}: cannot be read ({exc.strerror}).") from None
        if not stat.S_ISREG(st.st_mode):
            raise EditorError(
                f"{self.show(full)} is not a regular file (a folder, pipe or device); "
                f"the editor opens only {what} files."
            )
        return check_regular(full)

    def for_writing(self, path, *, what: str, overwrite: bool) -> tuple[Path, bool]:
        """``(path, needs confirmation)``: a file path inside the root whose folder exists; a
        file there that the editor did not write needs ``overwrite``."""
        full = self.resolve(path, what=what)
        if not full.parent.is_dir():
            raise EditorError(
                f"{self.show(full)}: the folder {self.show(full.parent)} does not exist; "
                "make it first or save elsewhere."
            )
        try:
            st = os.lstat(full)
        except FileNotFoundError:
            return full, False
        if not stat.S_ISREG(st.st_mode):
            raise EditorError(f"{self.show(full)} exists and is not a regular file.")
        return full, not (overwrite or full in self.written)

    def check_export(self, path, *, kind: str, overwrite: bool) -> tuple[Path, Path, bool, bool]:
        """``(output, frames folder, frames folder is new, needs confirmation)`` of an export.

        The frames folder (the output itself for PNG frames, ``OUT.frames`` next to a GIF/MP4)
        must be new or hold a diffffd frames manifest; an existing GIF/MP4 the editor did not
        write needs ``overwrite``.
        """
        full = self.resolve(path, what="export")
        if not full.parent.is_dir():
            raise EditorError(
                f"{self.show(full)}: the folder {self.show(full.parent)} does not exist."
            )
        frames = full if kind == "png" else full.with_name(full.name + ".frames")
        confirm = False
        if kind != "png" and os.path.lexists(full):
            if not stat.S_ISREG(os.lstat(full).st_mode):
                raise EditorError(f"{self.show(full)} exists and is not a regular file.")
            confirm = not (overwrite or full in self.written)
        new = not os.path.lexists(frames)
        if not new:
            if not frames.is_dir() or frames.is_symlink():
                raise EditorError(f"{self.show(frames)} exists and is not a folder.")
            if not _is_frames_folder(frames):
                raise EditorError(
                    f"{self.show(frames)} exists and is not a diffffd frames folder (no "
                    "diffffd manifest.json); export into a new folder instead."
                )
        return full, frames, new, confirm


def _is_frames_folder(folder: Path) -> bool:
    manifest = folder / "manifest.json"
    try:
        st = os.lstat(manifest)
        if not stat.S_ISREG(st.st_mode) or st.st_size > MAX_READ_BYTES:
            return False
        doc = json.loads(manifest.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return False
    return isinstance(doc, dict) and doc.get("format") == "diffffd-frames"


def check_regular(path: Path) -> Path:
    """``path`` once it is opened without blocking and ``fstat`` says it is a regular file (a
    FIFO swapped in after :meth:`Root.for_reading` is refused here, not waited on)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as exc:
        raise EditorError(f"{path.name}: cannot be read ({exc.strerror}).") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise EditorError(f"{path.name} is not a regular file.")
    finally:
        os.close(fd)
    return path


def recovery_files(output: Path) -> tuple[Path, list[Path]]:
    """``(this run's recovery file, earlier runs' files, newest first)`` for scene ``output``.

    A file at this run's name (left by a run that did not end cleanly) is moved aside first,
    so nothing this run writes replaces it.
    """
    output = Path(output)
    stem = output.name[: -len(output.suffix)] if output.suffix else output.name
    own = output.with_name(stem + ".recovery.json")
    if os.path.lexists(own):
        stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(os.lstat(own).st_mtime))
        aside = own.with_name(f"{stem}.recovery-{stamp}.json")
        i = 1
        while os.path.lexists(aside):
            i += 1
            aside = own.with_name(f"{stem}.recovery-{stamp}-{i}.json")
        os.replace(own, aside)
    found = [p for p in output.parent.glob(f"{_glob_escape(stem)}.recovery-*.json") if p.is_file()]
    found.sort(key=lambda p: (p.stat().st_mtime, p.name), reverse=True)
    return own, found


def _glob_escape(text: str) -> str:
    return "".join(f"[{c}]" if c in "*?[" else c for c in text)
