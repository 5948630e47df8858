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
    "LayerWarning",
]


class DiffffdError(ValueError):
    """Base class of every diffffd input error.

    Examples:
        >>> import diffffd
        >>> issubclass(diffffd.DiffffdError, ValueError), issubclass(diffffd.MeshError, diffffd.DiffffdError)
        (True, True)
        >>> try:
        ...     diffffd.ControlMesh([[0, 0], [1, 0], [0, 1]], [[0, 1, 3]])
        ... except diffffd.DiffffdError as e:  # catches every diffffd input error
        ...     print(type(e).__name__)
        MeshError
    """


class MeshError(DiffffdError):
    """An invalid control mesh: shapes, NaN, indices, manifoldness, orientation, tags.

    ``vertex`` / ``triangle`` hold the offending control vertex or control triangle index when
    the error is about one (else ``None``), so callers need not parse the message.

    Raised by :class:`diffffd.ControlMesh`, the authoring functions (:func:`diffffd.cut`,
    :func:`diffffd.mesh_from_points`...) and :class:`diffffd.Surface`.

    Examples:
        >>> import diffffd
        >>> try:  # vertex 3 does not exist
        ...     diffffd.ControlMesh([[0, 0], [1, 0], [0, 1]], [[0, 1, 3]])
        ... except diffffd.MeshError as e:
        ...     print(e)
        triangle 0 = (0, 1, 3) has vertex index 3 outside [0, 3); ...
    """

    def __init__(self, message: str, *, vertex: int | None = None, triangle: int | None = None):
        super().__init__(message)
        self.vertex = vertex
        self.triangle = triangle


class GhostError(MeshError):
    """Ghost points for an interpolating vertex cannot be built (names the vertex).

    Raised by :class:`diffffd.Surface` (and what builds one); ``vertex`` and ``triangle`` name
    the tagged vertex and the control triangle, and the message names an edit that helps.

    Examples:
        >>> import diffffd
        >>> pts = [[0, 0], [10, 0], [10, 10], [0, 10], [5, 0.5]]  # 4 sits just above an edge
        >>> tri = [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]
        >>> mesh = diffffd.ControlMesh(pts, tri, interpolating=[4])
        >>> try:
        ...     diffffd.Surface(mesh, levels=1)
        ... except diffffd.GhostError as e:
        ...     print(e.vertex, e.triangle, isinstance(e, diffffd.MeshError))
        4 0 True
    """


class ImageError(DiffffdError):
    """An image that cannot be read, is corrupt, truncated, too large or of the wrong shape.

    Raised by :func:`diffffd.read_image`, :func:`diffffd.write_image`,
    :func:`diffffd.mesh_from_image` and the renderers.

    Examples:
        >>> import os, tempfile
        >>> import diffffd
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = os.path.join(folder, "notes.png")
        ...     with open(path, "w") as f:
        ...         _ = f.write("not a picture")
        ...     try:
        ...         diffffd.read_image(path)
        ...     except diffffd.ImageError as e:
        ...         print(str(e).split(": ", 1)[1])
        not an image file Pillow can identify.
    """


class FileFormatError(DiffffdError):
    """A malformed mesh or scene file; the message carries the JSON path (``$.triangles[12]``).

    Raised by :func:`diffffd.load_mesh`, :func:`diffffd.load_scene` and the writers.

    Examples:
        >>> import os, tempfile
        >>> import diffffd
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = os.path.join(folder, "mesh.json")
        ...     with open(path, "w") as f:
        ...         _ = f.write("{}")
        ...     try:
        ...         diffffd.load_mesh(path)
        ...     except diffffd.FileFormatError as e:
        ...         print(str(e).split(": ", 1)[1])
        $.format: missing...
    """


class KeyframeError(DiffffdError):
    """Keyframes out of order, duplicated, or not matching the mesh.

    Raised by the keyframe, scene and playback records and by the animation functions.

    Examples:
        >>> import diffffd
        >>> try:
        ...     diffffd.Playback(fps=0)
        ... except diffffd.KeyframeError as e:
        ...     print(e)
        playback `fps` must be a number in (0, 1000]; got 0.
    """


class ResumeError(DiffffdError):
    """A frames folder cannot be resumed: its manifest belongs to another scene or settings.

    Raised by :func:`diffffd.write_animation` (and ``diffffd animate --resume``) when resuming
    into a folder of another render; delete the folder, pick another, or render without resume.

    Examples:
        >>> import diffffd
        >>> issubclass(diffffd.ResumeError, diffffd.DiffffdError), issubclass(diffffd.ResumeError, ValueError)
        (True, True)
    """


class FitError(DiffffdError):
    """Bad input to a fit (landmarks outside the surface, mismatched shapes).

    Raised by the fits (:func:`diffffd.fit_landmarks`, :func:`diffffd.fit_image`...) and their
    settings records.

    Examples:
        >>> import diffffd
        >>> try:
        ...     diffffd.Regularisation(smoothness=-1)
        ... except diffffd.FitError as e:
        ...     print(e)
        `smoothness` must be a finite non-negative number; got -1.
    """


class PinError(DiffffdError):
    """Bad input to :class:`diffffd.Pins`: pin indices, stiffness, targets or an unpinned part.

    ``vertex`` holds the offending control vertex when the error is about one (else ``None``).

    Examples:
        >>> import diffffd
        >>> mesh = diffffd.ControlMesh([[0, 0], [10, 0], [0, 10]], [[0, 1, 2]])
        >>> try:
        ...     diffffd.Pins(mesh, [7])
        ... except diffffd.PinError as e:
        ...     print(e.vertex, "|", e)
        7 | `pins` entry 0 is vertex 7, which does not exist; valid vertices are 0..2.
    """

    def __init__(self, message: str, *, vertex: int | None = None):
        super().__init__(message)
        self.vertex = vertex


class OutputError(DiffffdError):
    """An output that cannot be written: a missing or read-only folder, a folder where a file
    is wanted, a suffix that does not match what is written, or an operating-system error while
    writing (permission denied, read-only file system, disk full).

    Raised by the command line (``diffffd render -o ...``, ``diffffd demo``) before any work
    is done, so that a long render does not fail at its end.

    Examples:
        >>> import diffffd
        >>> issubclass(diffffd.OutputError, diffffd.DiffffdError), issubclass(diffffd.OutputError, ValueError)
        (True, True)
    """


class BatchError(DiffffdError):
    """A batch that cannot run: a batch CSV that cannot be read (no header, a missing or
    unknown column, two rows writing the same output, no rows), Dask missing (``pip install
    'diffffd[batch]'``), or a scheduler that cannot be reached. A single bad row is not an
    error: it is reported in the batch's results and the other rows still run.

    Raised by :func:`diffffd.batch_fit`, :func:`diffffd.batch_animate` and ``diffffd fit
    --batch`` / ``diffffd animate --batch`` (exit 2) before any item runs.

    Examples:
        >>> import diffffd
        >>> issubclass(diffffd.BatchError, diffffd.DiffffdError), issubclass(diffffd.BatchError, ValueError)
        (True, True)
    """


class FoldWarning(UserWarning):
    """A pose folds the surface over itself (inverted finest triangles); it still renders.

    Issued by ``diffffd render`` and ``show`` (one line on stderr) and by
    :func:`diffffd._animate.render_scene`; see :meth:`diffffd.Surface.folds`.

    Examples:
        >>> import warnings
        >>> import diffffd
        >>> issubclass(diffffd.FoldWarning, UserWarning)
        True
        >>> with warnings.catch_warnings(record=True) as seen:
        ...     warnings.simplefilter("ignore", diffffd.FoldWarning)  # silence fold notices
        ...     warnings.warn("pose 3 folds 2 triangles", diffffd.FoldWarning)
        >>> seen
        []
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


class LayerWarning(UserWarning):
    """A layered picture holds something diffffd does not reproduce: a blend mode other than
    normal (the layer is composited as normal), an empty layer (no part is made of it), or a
    PNG in a layer folder that its order file does not list.

    Issued by :func:`diffffd.read_layers` and :func:`diffffd.puppet_from_layers`; the message
    names the layer and what is done with it.

    Examples:
        >>> import diffffd
        >>> issubclass(diffffd.LayerWarning, UserWarning)
        True
    """
