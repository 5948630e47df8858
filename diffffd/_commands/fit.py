"""The ``diffffd fit`` job and the editor's Fit: a scene's mesh fitted so that its image,
deformed, matches a target picture (and landmark pairs), and the fit's files.

One policy for both front ends: an alpha channel is split off and used as the images'
coverage (``source_alpha`` / ``target_alpha``); a grey picture against a colour one is compared
in luminance; without a target picture, landmark pairs alone are fitted.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from diffffd._atomic import OutputSet
from diffffd._errors import FitError
from diffffd._fit import FitResult, RegisterSettings, fit_image, fit_landmarks, register
from diffffd._io.images import read_image, write_image
from diffffd._io.meshfile import save_scene
from diffffd._keyframes import Pose
from diffffd._scene import Scene
from diffffd._surface import Surface
from diffffd._typing import ArrayInput

__all__ = [
    "FitSettings",
    "fit_scene",
    "register_pictures",
    "write_fit",
    "fit_output_paths",
    "read_landmark_pairs",
    "split_alpha",
]


@dataclasses.dataclass(frozen=True)
class FitSettings:
    """The settings of a scene fit, as ``diffffd fit`` takes them (the same defaults in the
    editor); each field is the :func:`diffffd.fit_image` keyword of the same name
    (``levels``: pyramid levels).

    Examples:
        >>> FitSettings(max_steps=20).image_keywords()["max_steps"]
        20
    """

    levels: int = 3
    solver: str = "lm"
    max_steps: int | None = None
    smoothness: float = 1e-4
    rigidity: float = 0.0
    foldover: float = 1e-3
    penalty: str = "l2"
    penalty_scale: float | str = 0.05
    landmark_weight: float = 1e-3
    fit_tension: bool = False
    fit_normal: bool = False

    def image_keywords(self) -> dict:
        """The keywords of :func:`diffffd.fit_image` these settings stand for."""
        return dataclasses.asdict(self)


def split_alpha(image) -> tuple[np.ndarray, np.ndarray | None]:
    """``(colour (H, W, c), alpha (H, W) or None)`` of an image (grey+alpha, RGBA split).

    Examples:
        >>> colour, alpha = split_alpha(np.ones((4, 5, 4)))
        >>> colour.shape, alpha.shape
        ((4, 5, 3), (4, 5))
    """
    a = np.asarray(image, dtype=np.float64)
    if a.ndim == 2:
        return a[:, :, None], None
    if a.shape[2] in (2, 4):
        return a[:, :, :-1], a[:, :, -1]
    return a, None


def _luminance(x: np.ndarray) -> np.ndarray:
    from skimage.color import rgb2gray

    return rgb2gray(x) if x.shape[2] == 3 else x[:, :, 0]


def read_landmark_pairs(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """``(source (P, 2), target (P, 2))`` from a CSV of ``sx,sy,tx,ty`` rows (pixels; a header
    line, blank lines and ``#`` comments are allowed; ``;`` works as the separator too).

    Raises:
        FitError: a row that is not four finite numbers (naming the file and line), or no
            pairs at all.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     csv = Path(folder) / "pairs.csv"
        ...     _ = csv.write_text("sx,sy,tx,ty\\n1,2,3,4\\n")
        ...     src, dst = read_landmark_pairs(csv)
        >>> src.tolist(), dst.tolist()
        ([[1.0, 2.0]], [[3.0, 4.0]])
    """
    text = Path(path).read_text().splitlines()
    rows = []
    for i, line in enumerate(text, start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = [f.strip() for f in line.replace(";", ",").split(",")]
        try:
            vals = [float(f) for f in fields]
        except ValueError:
            if not rows and i == 1:
                continue  # a header line
            raise FitError(
                f"{path}:{i}: expected four numbers sx,sy,tx,ty; got {line!r}."
            ) from None
        if len(vals) != 4 or not np.all(np.isfinite(vals)):
            raise FitError(f"{path}:{i}: expected four finite numbers sx,sy,tx,ty; got {line!r}.")
        rows.append(vals)
    if not rows:
        raise FitError(f"{path}: no landmark pairs found.")
    a = np.asarray(rows, dtype=np.float64)
    return a[:, :2], a[:, 2:]


def _picture(image) -> np.ndarray:
    return np.asarray(read_image(image) if not hasattr(image, "shape") else image)


def fit_scene(
    scene: Scene,
    source,
    target=None,
    *,
    landmarks: tuple | None = None,
    settings: FitSettings | None = None,
    levels: int | None = None,
    progress: bool | Callable[[int, int, str], None] = True,
    pinned: Mapping[int, ArrayInput] | None = None,
) -> FitResult:
    """Fit the mesh of ``scene`` so that ``source`` deformed matches ``target`` (what ``diffffd
    fit`` and the editor's Fit do).

    Args:
        scene: the scene whose mesh (rest pose on ``source``) is fitted.
        source, target: pictures (arrays in [0, 1] or paths); ``target=None`` fits the
            ``landmarks`` alone.
        landmarks: optional ``(source_points (P, 2), target_points (P, 2))``.
        settings: :class:`FitSettings` (default: ``diffffd fit``'s defaults).
        levels: subdivision levels (default: the scene's).
        progress: a bar (``True``), none, or a callback ``(done, total, message)``.
        pinned: control points held fixed, ``{vertex: (x, y)}`` (the editor's pins, at their
            posed positions): constraints, not data; every other point starts at rest.

    Returns:
        The :class:`~diffffd.FitResult`; its ``surface`` is the surface fitted.

    Raises:
        FitError: no target and no landmarks; a pinned vertex that does not exist, or every
            point pinned; others as :func:`diffffd.fit_image`.

    Examples:
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Scene
        >>> points = np.array([[0, 0], [15, 0], [15, 15], [0, 15], [7.5, 7.5]])
        >>> mesh = ControlMesh(points, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        >>> pairs = (np.array([[7.5, 7.5]]), np.array([[8.5, 7.5]]))
        >>> result = fit_scene(Scene(mesh, levels=1), None, landmarks=pairs)
        >>> result.points.shape
        (5, 2)
    """
    settings = FitSettings() if settings is None else settings
    surface = Surface(scene.mesh, levels=scene.levels if levels is None else levels)
    held = _held(scene.mesh, pinned)
    if target is None:
        if landmarks is None or len(landmarks[0]) == 0:
            raise FitError("give a target picture, or landmark pairs, to fit.")
        return fit_landmarks(surface, landmarks[0], landmarks[1], **held)
    src, src_alpha = split_alpha(_picture(source))
    tgt, tgt_alpha = split_alpha(_picture(target))
    if src.shape[2] != tgt.shape[2]:  # grey against colour: compare luminance
        src, tgt = _luminance(src), _luminance(tgt)
    return fit_image(
        surface,
        src,
        tgt,
        source_alpha=src_alpha,
        target_alpha=tgt_alpha,
        landmarks=landmarks if landmarks is not None and len(landmarks[0]) else None,
        progress=progress,
        **held,
        **settings.image_keywords(),
    )


def _held(mesh, pinned) -> dict:
    """The ``free``/``points0`` keywords of a fit that holds ``pinned`` points fixed."""
    if not pinned:
        return {}
    n = mesh.n_points
    points0 = np.array(mesh.points, dtype=np.float64)
    for v, xy in pinned.items():
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or not 0 <= v < n:
            raise FitError(f"pinned vertex {v!r} does not exist; the mesh has {n} points.")
        xy = np.asarray(xy, dtype=np.float64)
        if xy.shape != (2,) or not np.isfinite(xy).all():
            raise FitError(f"pinned vertex {v}: its position must be two finite numbers (x, y).")
        points0[int(v)] = xy
    free = np.ones(n, dtype=bool)
    free[[int(v) for v in pinned]] = False
    if not free.any():
        raise FitError("every control point is pinned: unpin some points to fit them.")
    return {"free": free, "points0": points0}


def register_pictures(source, target, *, settings: RegisterSettings | None = None) -> FitResult:
    """``diffffd fit`` without ``--mesh``: :func:`diffffd.register` of two pictures (arrays in
    [0, 1] or paths; an alpha channel is dropped, a grey picture against a colour one is
    compared in luminance). The result carries its own mesh (``result.surface.mesh``).

    Examples:
        >>> import numpy as np
        >>> yy, xx = np.mgrid[0:64, 0:64]
        >>> a = 0.5 + 0.4 * np.sin(xx / 3.0) * np.cos(yy / 4.0)
        >>> b = 0.5 + 0.4 * np.sin((xx - 1.0) / 3.0) * np.cos(yy / 4.0)
        >>> register_pictures(a, b).success
        True
    """
    src, _ = split_alpha(_picture(source))
    tgt, _ = split_alpha(_picture(target))
    if src.shape[2] != tgt.shape[2]:
        src, tgt = _luminance(src)[:, :, None], _luminance(tgt)[:, :, None]
    return register(src, tgt, settings=settings)


def fit_output_paths(path: str | os.PathLike) -> tuple[Path, Path, Path]:
    """``(scene, warped, diff)``: the fitted scene and the pictures written beside it
    (``OUT_STEM.warped.png``, ``OUT_STEM.diff.png``).

    Examples:
        >>> [p.name for p in fit_output_paths("out/fitted.json")]
        ['fitted.json', 'fitted.warped.png', 'fitted.diff.png']
    """
    out = Path(path)
    stem = out.with_suffix("")
    return out, Path(f"{stem}.warped.png"), Path(f"{stem}.diff.png")


DIFF_GAIN = 4.0  # OUT_STEM.diff.png is |warped - target| times this, clipped at 1 (readable)


def _warped_on_host(field, picture: np.ndarray) -> np.ndarray:
    """The source ``picture`` pulled onto the target grid through ``field``'s inverse map
    (bilinear, border extended; 0 off the deformed surface): the picture :func:`diffffd.render`
    draws of the fit, on the host (NumPy/SciPy: a registration's files need no JAX)."""
    from scipy.ndimage import map_coordinates

    h, w = field.target_valid.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    sx = xx + field.target_to_source[..., 0]
    sy = yy + field.target_to_source[..., 1]
    pic = picture if picture.ndim == 3 else picture[:, :, None]
    out = np.stack(
        [
            map_coordinates(pic[..., c], [sy, sx], order=1, mode="nearest")
            for c in range(pic.shape[2])
        ],
        axis=-1,
    )
    out = np.where(field.target_valid[..., None], out, 0.0)
    return out[..., 0] if picture.ndim == 2 else out


def _difference(warped: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``|warped - target|`` times :data:`DIFF_GAIN`, clipped to ``[0, 1]`` (grey where the
    channel counts differ)."""
    wc, _ = split_alpha(warped)
    tc, _ = split_alpha(target)
    if wc.shape[2] != tc.shape[2]:
        wc, tc = wc.mean(axis=2, keepdims=True), tc.mean(axis=2, keepdims=True)
    diff = np.clip(DIFF_GAIN * np.abs(wc - tc), 0.0, 1.0)
    return diff[:, :, 0] if diff.shape[2] == 1 else diff


def write_fit(
    path: str | os.PathLike,
    scene: Scene | None,
    result: FitResult,
    *,
    source: str | os.PathLike,
    target,
    field: str | os.PathLike | None = None,
    settings: FitSettings | None = None,
) -> list[Path]:
    """Write a fit's files, all or none: the fitted scene ``path`` (the rest mesh, ``source``
    as its image, the rest pose at time 0 and the fitted pose at time 1, the fit report in
    ``metadata["fit"]``), the warped source and its difference to the target beside it
    (:func:`fit_output_paths`), and optionally the dense displacement field (``.npz``).

    Args:
        path: the fitted scene (``.json``).
        scene: the scene that was fitted (its metadata is kept), or None (a registration
            without a mesh); the fitted scene's rest mesh is ``result.surface.mesh`` (the
            scene's mesh, or the mesh :func:`diffffd.register` made).
        result: the :class:`~diffffd.FitResult` of :func:`fit_scene`.
        source: the source picture's file (the fitted scene's image).
        target: the target picture (array or path), for the difference image.
        field: optional ``.npz`` path of the displacement field.
        settings: the :class:`FitSettings` of the fit (its pyramid levels, solver and penalty
            go into ``metadata["fit"]`` beside ``result.report()`` and the two pictures' paths).

    Returns:
        The paths written.
    """
    out, warped_path, diff_path = fit_output_paths(path)
    surface = result.surface
    picture = _picture(source)
    tgt = _picture(target)
    settings = FitSettings() if settings is None else settings
    report = {
        "source": str(Path(source).resolve()),
        "target": str(Path(target).resolve()) if not hasattr(target, "shape") else None,
        "levels": settings.levels,
        "solver": settings.solver,
        "penalty": settings.penalty,
    }
    metadata = {} if scene is None else scene.metadata
    fitted = Scene(
        mesh=surface.mesh,
        image=Path(source).resolve(),
        levels=surface.levels,
        poses=(Pose(time=0.0), Pose(result.points, result.tension, result.normal, time=1.0)),
        metadata={**metadata, "fit": {**result.report(), **report}},
    )
    dense = None
    if scene is None:  # a registration: everything on the host, no JAX
        dense = result.field(picture.shape[:2], target_shape=tgt.shape[:2])
        warped = _warped_on_host(dense, picture)
    else:
        from diffffd._render import render

        finest = surface.evaluate(result.points, tension=result.tension, normal=result.normal)
        warped = np.asarray(render(surface, finest, picture, shape=tgt.shape[:2]))
    warped = np.clip(np.nan_to_num(warped), 0.0, 1.0)
    written = [out, warped_path, diff_path]
    with OutputSet() as outputs:
        save_scene(outputs.stage(out), fitted)
        write_image(outputs.stage(warped_path), warped)
        write_image(outputs.stage(diff_path), _difference(warped, tgt))
        if field is not None:
            (result.field() if dense is None else dense).save(outputs.stage(field))
            written.append(Path(field))
    return written
