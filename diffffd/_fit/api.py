"""The fitting entry points (docs/method.md §Fitting).

:func:`fit` is the general form -- a surface, data terms (:class:`LandmarkTerm`,
:class:`PoseTerm`, :class:`ImageTerm`), unknowns, regularisation and a solver -- and
:func:`fit_landmarks`, :func:`fit_pose` and :func:`fit_image` are thin wrappers that build its
terms. Settings are small immutable objects (:mod:`diffffd._fit.options`); each of their fields
may also be given as a keyword (``smoothness=1e-3``, ``free=...``, ``max_steps=50``).

How a fit is solved:

- positions only, quadratic terms (landmarks/pose + smoothness): one sparse linear
  least-squares solve on the host (:mod:`diffffd._fit.linear`), no compilation;
- otherwise a nonlinear solve, for landmark and pose fits started from the linear solution:
  with ``"lm"``/``"gn"`` on the host, float64, on sparse normal equations, nothing compiled
  (:mod:`diffffd._fit.sparse`); with ``"bfgs"``, an optimistix solver or
  ``linear_solver="cg"`` a compiled optimistix solve (:mod:`diffffd._fit.solve`);
- with an image term, coarse to fine over a Gaussian pyramid (:mod:`diffffd._fit.image`).

Every fit returns a :class:`FitResult`: ``success`` is False, with a message that names the
stage (pyramid level) and what to change, when a solve did not succeed (step limit, divergence,
non-finite values). Nothing is printed; a tqdm bar over the pyramid levels shows the progress of
image fits (``progress=False`` hides it).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from jaxtyping import Real

from diffffd._errors import FitError
from diffffd._fit.image import fit_pyramid
from diffffd._fit.observations import _landmark_observations, fit_observations, pose_observations
from diffffd._fit.options import (
    Pyramid,
    Regularisation,
    SolverOptions,
    Unknowns,
    as_solver_options,
    as_weight,
    merge_shorthands,
)
from diffffd._fit.problem import _Setup, check_surface
from diffffd._fit.report import FitResult
from diffffd._fit.terms import ImageTerm, LandmarkTerm, PoseTerm
from diffffd._surface import Surface
from diffffd._typing import AnyArray, ArrayInput

__all__ = ["fit", "fit_landmarks", "fit_pose", "fit_image"]


def fit(
    surface: Surface,
    terms: Sequence,  # of LandmarkTerm, PoseTerm, ImageTerm (checked below, with a message)
    *,
    unknowns: Unknowns | None = None,
    regularisation: Regularisation | None = None,
    solver: str | SolverOptions | object = "lm",
    pyramid: Pyramid | None = None,
    points0: Real[AnyArray, "n 2"] | ArrayInput | None = None,
    tension0: Real[AnyArray, " k"] | ArrayInput | None = None,
    normal0: Real[AnyArray, " k"] | ArrayInput | None = None,
    progress: bool | Callable[[int, int, str], None] = True,
    **options,
) -> FitResult:
    """Fit the control mesh of ``surface`` to data terms: the general form.

    Args:
        surface: the rest surface (its rest pose lives in the source image for image terms).
        terms: data terms: any landmark and pose terms, or one :class:`ImageTerm` with any
            landmark terms (fitted coarse to fine over ``pyramid``).
        unknowns: what may change (default: every control point, no tension or normal).
        regularisation: regulariser weights (default :class:`Regularisation()`).
        solver: ``"lm"``, ``"gn"``, ``"bfgs"``, an optimistix solver instance, or
            :class:`SolverOptions`.
        pyramid: pyramid levels of an image fit (default :class:`Pyramid()`).
        points0, tension0, normal0: start pose (default: the mesh's own values).
        progress: show a tqdm bar over pyramid levels (image fits); or a function
            ``progress(done, levels, message)``, called as each level starts and ends (an
            exception it raises stops the fit).
        **options: any field of the option objects by name (``smoothness``, ``free``,
            ``levels``, ``max_steps``, ...; see :func:`diffffd._fit.options.merge_shorthands`).

    Returns:
        A :class:`FitResult`.

    Raises:
        FitError: bad terms, shapes or weights; TypeError: an unknown keyword.

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> mesh = diffffd.ControlMesh(
        ...     [[0.0, 0.0], [20.0, 0.0], [0.0, 20.0], [20.0, 20.0]], [[0, 1, 3], [0, 3, 2]]
        ... )
        >>> surface = diffffd.Surface(mesh, levels=1)
        >>> term = diffffd.LandmarkTerm([[10.0, 10.0]], [[11.0, 10.0]])
        >>> r = diffffd.fit(surface, [term], regularisation=diffffd.Regularisation(smoothness=0))
        >>> r.success, r.message
        (True, 'linear: converged in 1 step')
    """
    surface = check_surface(surface)
    regularisation = Regularisation() if regularisation is None else regularisation
    unknowns = Unknowns() if unknowns is None else unknowns
    pyramid = Pyramid() if pyramid is None else pyramid
    for name, obj, cls in (
        ("regularisation", regularisation, Regularisation),
        ("unknowns", unknowns, Unknowns),
        ("pyramid", pyramid, Pyramid),
    ):
        if not isinstance(obj, cls):
            raise FitError(f"`{name}` must be a diffffd.{cls.__name__}; got {type(obj).__name__}.")
    regularisation, unknowns, options_, pyramid = merge_shorthands(
        "fit",
        options,
        regularisation=regularisation,
        unknowns=unknowns,
        solver=as_solver_options(solver),
        pyramid=pyramid,
    )
    terms = list(terms)
    if not terms:
        raise FitError("`terms` is empty; give at least one LandmarkTerm, PoseTerm or ImageTerm.")
    for i, t in enumerate(terms):
        if not isinstance(t, (LandmarkTerm, PoseTerm, ImageTerm)):
            raise FitError(
                f"`terms[{i}]` must be a LandmarkTerm, PoseTerm or ImageTerm; got "
                f"{type(t).__name__}."
            )
    setup = _Setup(surface, unknowns, points0, tension0, normal0)
    images = [t for t in terms if isinstance(t, ImageTerm)]
    if images:
        if len(images) > 1:
            raise FitError(f"one ImageTerm per fit; got {len(images)}.")
        if any(isinstance(t, PoseTerm) for t in terms):
            raise FitError("a PoseTerm cannot be combined with an ImageTerm; use landmarks.")
        landmarks = [t for t in terms if isinstance(t, LandmarkTerm)]
        return fit_pyramid(
            setup, images[0], landmarks, regularisation, pyramid, options_, progress=progress
        )
    obs, weights = [], []
    n_lm = n_pose = 0
    for t in terms:
        w = as_weight("weight", t.weight)
        if isinstance(t, LandmarkTerm):
            name = "landmarks" if n_lm == 0 else f"landmarks_{n_lm}"
            n_lm += 1
            obs.append(
                _landmark_observations(surface, t.source_points, t.target_points, t.weights, name)
            )
        else:
            name = "pose" if n_pose == 0 else f"pose_{n_pose}"
            n_pose += 1
            obs.append(pose_observations(surface, t.target_positions, t.vertices, t.weights, name))
        weights.append(w)
    from dataclasses import replace

    return replace(fit_observations(setup, obs, weights, regularisation, options_), surface=surface)


def fit_landmarks(
    surface: Surface,
    source_points: Real[AnyArray, "P 2"] | ArrayInput,
    target_points: Real[AnyArray, "P 2"] | ArrayInput,
    *,
    weights: Real[AnyArray, " P"] | ArrayInput | None = None,
    unknowns: Unknowns | None = None,
    regularisation: Regularisation | None = None,
    solver: str | SolverOptions | object = "lm",
    points0: Real[AnyArray, "n 2"] | ArrayInput | None = None,
    tension0: Real[AnyArray, " k"] | ArrayInput | None = None,
    normal0: Real[AnyArray, " k"] | ArrayInput | None = None,
    **options,
) -> FitResult:
    """Fit the control mesh so that deformed source landmarks hit target points.

    ``fit(surface, [LandmarkTerm(source_points, target_points, 1.0, weights)], ...)``.

    Args:
        surface: the rest surface.
        source_points, target_points, weights: the :class:`LandmarkTerm`'s fields (documented
            there).
        unknowns, regularisation, solver: the settings, as in :func:`fit` (:class:`Unknowns`,
            :class:`Regularisation`, :class:`SolverOptions` or a solver name; their fields
            and defaults are documented there).
        points0, tension0, normal0: start pose (default: the mesh's own values).
        **options: any field of the settings by name (``smoothness``, ``free``, ``max_steps``,
            ...), as in :func:`fit`.

    Positions-only fits with ``rigidity = foldover = 0`` are linear and solved in one sparse
    least-squares solve (float64, host); the others start from that solution: positions-only
    fits with ``rigidity > 0`` and ``foldover = 0`` by local-global iterations
    (``Regularisation.rigidity_model="arap"``), the rest by the nonlinear solver.

    Returns:
        A :class:`FitResult`; ``residuals["landmarks"]`` is the 2-norm of the landmark errors
        (pixels).

    Raises:
        FitError: bad shapes or weights, or a source landmark outside the rest surface (the
            message names the landmark index).

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> mesh = diffffd.ControlMesh(
        ...     [[0.0, 0.0], [20.0, 0.0], [0.0, 20.0], [20.0, 20.0], [10.0, 10.0]],
        ...     [[0, 1, 4], [1, 3, 4], [3, 2, 4], [2, 0, 4]],
        ...     interpolating=[4],
        ... )
        >>> surface = diffffd.Surface(mesh, levels=2)
        >>> r = diffffd.fit_landmarks(surface, [[10.0, 10.0]], [[12.0, 9.0]], smoothness=0.0)
        >>> r.success, r.steps
        (True, 1)
        >>> np.round(r.points[4], 6).tolist()  # the interpolating vertex is hit exactly
        [12.0, 9.0]
    """
    return fit(
        surface,
        [LandmarkTerm(source_points, target_points, 1.0, weights)],
        unknowns=unknowns,
        regularisation=regularisation,
        solver=solver,
        points0=points0,
        tension0=tension0,
        normal0=normal0,
        **options,
    )


def fit_pose(
    surface: Surface,
    target_positions: Real[AnyArray, "V 2"] | ArrayInput,
    *,
    vertices=None,
    weights: Real[AnyArray, " V"] | ArrayInput | None = None,
    unknowns: Unknowns | None = None,
    regularisation: Regularisation | None = None,
    solver: str | SolverOptions | object = "lm",
    points0: Real[AnyArray, "n 2"] | ArrayInput | None = None,
    tension0: Real[AnyArray, " k"] | ArrayInput | None = None,
    normal0: Real[AnyArray, " k"] | ArrayInput | None = None,
    **options,
) -> FitResult:
    """Fit the control mesh so that finest limit positions match a target pose.

    ``fit(surface, [PoseTerm(target_positions, vertices, 1.0, weights)], ...)``.

    Args:
        surface: the surface whose finest vertices are compared.
        target_positions, vertices, weights: the :class:`PoseTerm`'s fields (documented
            there).

    The other arguments are those of :func:`fit_landmarks` (``smoothness`` defaults to 0
    here: a full pose usually determines every control point).

    Returns:
        A :class:`FitResult` with ``residuals["pose"]`` in pixels.

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> mesh = diffffd.ControlMesh(
        ...     [[0.0, 0.0], [20.0, 0.0], [0.0, 20.0], [20.0, 20.0]], [[0, 1, 3], [0, 3, 2]]
        ... )
        >>> surface = diffffd.Surface(mesh, levels=1)
        >>> target = np.asarray(surface.rest) + [1.0, 0.5]  # the whole limit surface moved
        >>> r = diffffd.fit_pose(surface, target)
        >>> r.success, np.round(r.points - mesh.points, 6).tolist()
        (True, [[1.0, 0.5], [1.0, 0.5], [1.0, 0.5], [1.0, 0.5]])
    """
    if regularisation is None:
        regularisation = Regularisation(smoothness=0.0)
    return fit(
        surface,
        [PoseTerm(target_positions, vertices, 1.0, weights)],
        unknowns=unknowns,
        regularisation=regularisation,
        solver=solver,
        points0=points0,
        tension0=tension0,
        normal0=normal0,
        **options,
    )


def fit_image(
    surface: Surface,
    source: Real[AnyArray, "H W *C"] | ArrayInput,
    target: Real[AnyArray, "H2 W2 *C"] | ArrayInput,
    *,
    photometric: float | int = 1.0,
    penalty: str = "l2",
    penalty_scale: float | int | str = 0.05,
    pixel_weights: Real[AnyArray, "H W"] | ArrayInput | None = None,
    source_alpha: Real[AnyArray, "H W"] | ArrayInput | None = None,
    target_alpha: Real[AnyArray, "H2 W2"] | ArrayInput | None = None,
    mask: float | int = 1.0,
    landmarks=None,
    landmark_weight: float | int = 1e-3,
    image_gradient: str = "central",
    unknowns: Unknowns | None = None,
    regularisation: Regularisation | None = None,
    pyramid: Pyramid | None = None,
    solver: str | SolverOptions | object = "lm",
    points0: Real[AnyArray, "n 2"] | ArrayInput | None = None,
    tension0: Real[AnyArray, " k"] | ArrayInput | None = None,
    normal0: Real[AnyArray, " k"] | ArrayInput | None = None,
    progress: bool | Callable[[int, int, str], None] = True,
    **options,
) -> FitResult:
    """Register ``source`` onto ``target`` by deforming the control mesh (pull warp).

    ``fit(surface, [ImageTerm(source, target, ...), LandmarkTerm(...)], ...)``: the surface's
    rest pose lives in the source image; the photometric term (:class:`ImageTerm`) and the
    regularisers are minimised coarse to fine over a Gaussian pyramid (:class:`Pyramid`).

    Args:
        surface: rest surface in source pixel coordinates.
        source, target: float images ``(H, W)`` or ``(H, W, C)`` in [0, 1] (each in its own
            pixel grid).
        photometric: the :class:`ImageTerm`'s ``weight``.
        penalty, penalty_scale, pixel_weights: the :class:`ImageTerm`'s fields (documented
            there).
        source_alpha, target_alpha, mask, image_gradient: the :class:`ImageTerm`'s fields too.
        landmarks: optional ``(source_points (P, 2), target_points (P, 2))``: adds a
            :class:`LandmarkTerm` whose ``weight`` is ``landmark_weight``.
        unknowns, regularisation, pyramid, solver: the settings, as in :func:`fit`
            (:class:`Unknowns`, :class:`Regularisation` -- here by default
            ``smoothness=1e-4, foldover=1e-3`` --, :class:`Pyramid`, :class:`SolverOptions` or
            a solver name; their fields and this fit's defaults are documented there).
        points0, tension0, normal0: start pose (default: the mesh's own values).
        progress: as in :func:`fit`; the messages read ``"level 1 of 3 (24x24 px): solving"``
            as a level starts, then the level's report.
        **options: any field of the settings by name (``smoothness``, ``free``, ``levels``,
            ``max_steps``, ...), as in :func:`fit`.

    Returns:
        A :class:`FitResult` whose ``residuals`` are the finest level's (``"photometric"``:
        2-norm of the penalised intensity differences over object pixels and channels);
        :meth:`FitResult.field` gives its displacement field.

    Raises:
        FitError: bad images, shapes, weights, an object with no pixels, or landmarks outside
            the rest surface.

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> yy, xx = np.mgrid[0:24, 0:24]
        >>> source = 0.5 + 0.4 * np.sin(xx / 3.0) * np.cos(yy / 4.0)
        >>> target = 0.5 + 0.4 * np.sin((xx - 1.0) / 3.0) * np.cos(yy / 4.0)  # moved right 1 px
        >>> mesh = diffffd.ControlMesh(
        ...     [[-4.0, -4.0], [28.0, -4.0], [-4.0, 28.0], [28.0, 28.0]], [[0, 1, 3], [0, 3, 2]]
        ... )
        >>> r = diffffd.fit_image(diffffd.Surface(mesh, levels=1), source, target,
        ...                       levels=1, progress=False)
        >>> r.success, bool(np.allclose(r.points - mesh.points, [1.0, 0.0], atol=0.05))
        (True, True)
    """
    if regularisation is None:
        regularisation = Regularisation(smoothness=1e-4, foldover=1e-3)
    terms: list = [
        ImageTerm(
            source,
            target,
            weight=photometric,
            penalty=penalty,
            penalty_scale=penalty_scale,
            pixel_weights=pixel_weights,
            source_alpha=source_alpha,
            target_alpha=target_alpha,
            mask=mask,
            image_gradient=image_gradient,
        )
    ]
    if landmarks is not None:
        try:
            ls, lt = landmarks
        except (TypeError, ValueError):
            raise FitError(
                "`landmarks` must be a pair (source_points (P, 2), target_points (P, 2))."
            ) from None
        terms.append(LandmarkTerm(ls, lt, landmark_weight))
    return fit(
        surface,
        terms,
        unknowns=unknowns,
        regularisation=regularisation,
        solver=solver,
        pyramid=pyramid,
        points0=points0,
        tension0=tension0,
        normal0=normal0,
        progress=progress,
        **options,
    )
