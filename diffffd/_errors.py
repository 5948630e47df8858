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


class FitWarning(UserWarning):
    """A fit ran, but its input looks wrong (e.g. the mesh does not lie over the image).

    Issued by :func:`diffffd.fit_image` (and :func:`diffffd.fit` with an image term); the same
    plain-words line is in :attr:`diffffd.FitResult.warnings`.

    Examples:
        >>> import warnings
        >>> import numpy as np
        >>> import diffffd
        >>> image = np.random.default_rng(0).random((16, 16))
        >>> mesh = diffffd.ControlMesh(  # mostly right of and below the 16x16 image
        ...     [[10.0, 10.0], [40.0, 10.0], [10.0, 40.0], [40.0, 40.0]], [[0, 1, 3], [0, 3, 2]]
        ... )
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always", diffffd.FitWarning)
        ...     r = diffffd.fit_image(diffffd.Surface(mesh, levels=1), image, image, levels=1,
        ...                           max_steps=1, progress=False)
        >>> [w for w in caught if issubclass(w.category, diffffd.FitWarning)] != []
        True
        >>> "off the image" in r.warnings[0]
        True
    """
