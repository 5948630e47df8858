"""Exception types of diffffd.

Every error raised for bad user input is a :class:`ValueError` subclass, so
``except ValueError`` catches all of them; the subclasses let callers tell the
layers apart. Messages name the offending element (vertex, triangle, JSON path,
key) and, where there is a common one, the fix.
"""

from __future__ import annotations

__all__ = [
    "DiffffdError",
    "MeshError",
    "GhostError",
    "ImageError",
    "FileFormatError",
    "KeyframeError",
    "FitError",
    "ResumeError",
    "PinError",
]


class DiffffdError(ValueError):
    """Base class of every diffffd input error."""


class MeshError(DiffffdError):
    """An invalid control mesh: shapes, NaN, indices, manifoldness, orientation, tags.

    ``vertex`` / ``triangle`` hold the offending control vertex or control triangle index when
    the error is about one (else ``None``), so callers need not parse the message.
    """

    def __init__(self, message: str, *, vertex: int | None = None, triangle: int | None = None):
        super().__init__(message)
        self.vertex = vertex
        self.triangle = triangle


class GhostError(MeshError):
    """Ghost points for an interpolating vertex cannot be built (names the vertex)."""


class ImageError(DiffffdError):
    """An image that cannot be read, is corrupt, truncated, too large or of the wrong shape."""


class FileFormatError(DiffffdError):
    """A malformed mesh or scene file; the message carries the JSON path (``$.triangles[12]``)."""


class KeyframeError(DiffffdError):
    """Keyframes out of order, duplicated, or not matching the mesh."""


class ResumeError(DiffffdError):
    """A frames folder cannot be resumed: its manifest belongs to another scene or settings."""


class FitError(DiffffdError):
    """Bad input to a fit (landmarks outside the surface, mismatched shapes)."""


class PinError(DiffffdError):
    """Bad input to :class:`diffffd.Pins`: pin indices, stiffness, targets or an unpinned part.

    ``vertex`` holds the offending control vertex when the error is about one (else ``None``).
    """

    def __init__(self, message: str, *, vertex: int | None = None):
        super().__init__(message)
        self.vertex = vertex


class OutputError(DiffffdError):
    """An output that cannot be written: a missing or read-only folder, a folder where a file
    is wanted, a suffix that does not match what is written, or an operating-system error while
    writing (permission denied, read-only file system, disk full)."""


class FoldWarning(UserWarning):
    """A pose folds the surface over itself (inverted finest triangles); it still renders.

    Issued by ``diffffd render`` and ``show`` (one line on stderr) and by
    :func:`diffffd._animate.render_scene`; see :meth:`diffffd.Surface.folds`.
    """
