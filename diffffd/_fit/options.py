"""Settings of a fit, grouped as small immutable objects (docs/method.md §Fitting).

Settings that travel together are one object, the way diffrax passes ``SaveAt`` or a step-size
controller and optimistix keeps tolerances on the solver:

- :class:`Regularisation`: the weights of the smoothness, rigidity and fold-over terms;
- :class:`Unknowns`: which control points, tensions and normals the solver may change;
- :class:`Pyramid`: image pyramid and subdivision levels of an image fit;
- :class:`SolverOptions`: the nonlinear solver (a name or an optimistix solver instance), its
  step limit per pyramid level and tolerances.

Every fit function also accepts each field as a keyword (``smoothness=1e-3``, ``levels=2``,
``max_steps=50``, and the older spellings ``free``, ``fit_tension``, ``fit_normal``); a keyword
overrides the field of the object passed (:func:`merge_shorthands`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from diffffd._errors import FitError

__all__ = [
    "Regularisation",
    "Unknowns",
    "Pyramid",
    "SolverOptions",
    "as_weight",
    "merge_shorthands",
]

SOLVER_NAMES = ("lm", "gn", "bfgs")
RIGIDITY_MODELS = ("triangles", "arap")


def _is_optimistix_solver(m) -> bool:
    """Whether ``m`` is an optimistix least-squares solver or minimiser (without importing
    optimistix, nor JAX, when it was never imported: then ``m`` cannot be one)."""
    import sys

    if "optimistix" not in sys.modules:
        return False
    import optimistix as optx

    return isinstance(m, (optx.AbstractLeastSquaresSolver, optx.AbstractMinimiser))


def as_weight(name: str, value) -> float:
    """``value`` as a finite non-negative float, or a :class:`FitError` naming ``name``."""
    try:
        w = float(value)
    except (TypeError, ValueError):
        raise FitError(f"`{name}` must be a finite non-negative number; got {value!r}.") from None
    if not np.isfinite(w) or w < 0:
        raise FitError(f"`{name}` must be a finite non-negative number; got {value!r}.")
    return w


@dataclasses.dataclass(frozen=True)
class Regularisation:
    """Weights of the regularisers (docs/method.md §Fitting energies).

    Every fit function takes each field as a keyword too (``smoothness=1e-3``, ...). Without
    ``regularisation``, :func:`diffffd.fit` and :func:`diffffd.fit_landmarks` use
    ``Regularisation()``, :func:`diffffd.fit_pose` ``smoothness=0`` (a full pose usually
    determines every control point) and :func:`diffffd.fit_image` ``smoothness=1e-4,
    foldover=1e-3``.

    Attributes:
        smoothness: weight of the affine-precise Laplacian of the control displacement (px^2
            against the data term's mean squared error, e.g. the mean squared landmark error);
            ``0`` in a landmark fit gives the minimum-norm displacement.
        rigidity: weight of as-rigid-as-possible on the control triangles (nonlinear).
        foldover: weight of the fold-over barrier on finest triangles (nonlinear), active where
            a triangle keeps less than ``foldover_fraction`` of its rest area.
        foldover_fraction: the barrier's threshold, in (0, 1].
        rigidity_model: how ``rigidity`` is measured and minimised. Both models measure
            as-rigid-as-possible per control triangle (``sum_f area_f ||J_f - R_f||_F^2``).
            ``"arap"`` (default): landmark and pose fits with positions only and no fold-over
            barrier minimise it by :class:`diffffd.Pins`' local-global iterations
            (:mod:`diffffd._fit.arap`; milliseconds, no compilation); every other fit as
            ``"triangles"``: the nonlinear solver. Further models plug in here and in
            :func:`diffffd._fit.problem.regulariser_terms`.

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> mesh = diffffd.ControlMesh(
        ...     [[0.0, 0.0], [20.0, 0.0], [0.0, 20.0], [20.0, 20.0]], [[0, 1, 3], [0, 3, 2]]
        ... )
        >>> surface = diffffd.Surface(mesh, levels=1)
        >>> reg = diffffd.Regularisation(smoothness=1e-3, rigidity=1e-2)
        >>> reg.linear  # rigidity is not a quadratic term
        False
        >>> r = diffffd.fit_landmarks(surface, [[10.0, 10.0]], [[11.0, 10.0]], regularisation=reg)
        >>> r.success, r.message
        (True, 'arap: converged in ... steps')
    """

    smoothness: float | int = 1e-4
    rigidity: float | int = 0.0
    foldover: float | int = 0.0
    foldover_fraction: float | int = 0.2
    rigidity_model: str = "arap"

    def __post_init__(self):
        for name in ("smoothness", "rigidity", "foldover"):
            object.__setattr__(self, name, as_weight(name, getattr(self, name)))
        f = self.foldover_fraction
        if not isinstance(f, (int, float, np.floating)) or not 0 < float(f) <= 1:
            raise FitError(f"`foldover_fraction` must be in (0, 1]; got {f!r}.")
        object.__setattr__(self, "foldover_fraction", float(f))
        if self.rigidity_model not in RIGIDITY_MODELS:
            raise FitError(
                f"`rigidity_model` must be one of {RIGIDITY_MODELS}; got {self.rigidity_model!r}."
            )

    @property
    def linear(self) -> bool:
        """True when only quadratic terms remain (no rigidity, no fold-over barrier)."""
        return self.rigidity == 0 and self.foldover == 0


@dataclasses.dataclass(frozen=True, eq=False)
class Unknowns:
    """What the solver may change; everything else stays at its start value.

    The fit functions also take the fields as the keywords ``free`` (``points``),
    ``fit_tension`` (``tension``) and ``fit_normal`` (``normal``). Default: every control
    point, no tension or normal.

    Attributes:
        points: control points to fit: ``None`` (all), a bool mask ``(n,)`` or indices.
        tension: also fit the tension (in log space) of all (``True``) or the listed
            interpolating vertices.
        normal: also fit the normal (radians) of all (``True``) or the listed interpolating
            vertices.

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> mesh = diffffd.ControlMesh(
        ...     [[0.0, 0.0], [20.0, 0.0], [0.0, 20.0], [20.0, 20.0]], [[0, 1, 3], [0, 3, 2]]
        ... )
        >>> surface = diffffd.Surface(mesh, levels=1)
        >>> only_3 = diffffd.Unknowns(points=[3])
        >>> r = diffffd.fit_landmarks(surface, [[15.0, 15.0]], [[16.0, 15.0]], unknowns=only_3)
        >>> r.success, bool(np.all(r.points[:3] == mesh.points[:3]))  # the others stay
        (True, True)
    """

    points: Any = None
    tension: bool | Sequence[int] = False
    normal: bool | Sequence[int] = False


@dataclasses.dataclass(frozen=True)
class Pyramid:
    """Coarse-to-fine levels of an image fit (docs/method.md §Pyramids).

    The image fits also take the fields as keywords (``levels=2``, ``surface_levels``,
    ``pad``).

    Attributes:
        levels: Gaussian pyramid levels (1: no pyramid); level ``l`` is downscaled by ``2^l``.
        surface_levels: the subdivision level of each pyramid level, coarse to fine:
            ``"auto"`` (default) keeps the finest triangles about as many pixels wide at every
            level on the host solve (``max(L - l, 0)`` on level ``l``, downscaled ``2^l``, for a
            surface of ``L`` levels; a coarse level whose rest surface folds uses the surface
            itself) and the surface itself on every level of a compiled solve; ``None`` the
            surface itself on every level; or a tuple of levels.
        pad: for the compiled solve (``linear_solver="cg"``, ``"bfgs"`` or an optimistix
            solver; the default host solve compiles nothing and ignores it): pad every level's
            pixel rows and images to the finest level's sizes, so that one
            compiled solve serves every level (default; only where the levels share one
            surface). A fresh process then compiles one program instead of one per level (on
            a 2-core CPU, 256^2: a first run of 73 s instead of 193 s under load, see
            ``experiments/bench_fit_cold.py``), at the price of coarse steps as costly as fine
            ones (a warm fit 1.6x slower): set False for many fits of one size in one process.

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> yy, xx = np.mgrid[0:24, 0:24]
        >>> source = 0.5 + 0.4 * np.sin(xx / 3.0) * np.cos(yy / 4.0)
        >>> target = 0.5 + 0.4 * np.sin((xx - 1.0) / 3.0) * np.cos(yy / 4.0)
        >>> mesh = diffffd.ControlMesh(
        ...     [[-4.0, -4.0], [28.0, -4.0], [-4.0, 28.0], [28.0, 28.0]], [[0, 1, 3], [0, 3, 2]]
        ... )
        >>> pyramid = diffffd.Pyramid(levels=2, surface_levels=None)
        >>> r = diffffd.fit_image(diffffd.Surface(mesh, levels=1), source, target,
        ...                       pyramid=pyramid, progress=False)
        >>> r.success, [h["shape"] for h in r.history]  # coarse to fine
        (True, [(12, 12), (24, 24)])
    """

    levels: int = 3
    surface_levels: tuple[int, ...] | str | None = "auto"
    pad: bool = True

    def __post_init__(self):
        lv = self.levels
        if isinstance(lv, bool) or not isinstance(lv, (int, np.integer)) or lv < 1:
            raise FitError(f"`levels` must be a positive integer; got {lv!r}.")
        object.__setattr__(self, "levels", int(lv))
        if isinstance(self.surface_levels, str):
            if self.surface_levels != "auto":
                raise FitError(
                    "`surface_levels` must be 'auto', None or one subdivision level per pyramid "
                    f"level; got {self.surface_levels!r}."
                )
        elif self.surface_levels is not None:
            sl = tuple(int(v) for v in self.surface_levels)
            if len(sl) != self.levels:
                raise FitError(
                    f"`surface_levels` must give one subdivision level per pyramid level "
                    f"({self.levels}), coarse to fine; got {len(sl)}."
                )
            object.__setattr__(self, "surface_levels", sl)


@dataclasses.dataclass(frozen=True)
class SolverOptions:
    """The nonlinear solver and its limits.

    The fit functions take it as ``solver=`` (or just the ``method``: ``solver="gn"``), and its
    other fields as keywords (``max_steps=50``, ``rtol``, ``atol``, ``linear_solver``,
    ``cg_steps``).

    Attributes:
        method: ``"lm"`` (Levenberg-Marquardt, default), ``"gn"`` (Gauss-Newton), ``"bfgs"``,
            or an optimistix solver instance (an ``optx.AbstractLeastSquaresSolver`` or
            ``optx.AbstractMinimiser``, used as given: its own tolerances, norm and linear
            solver; ``rtol``, ``atol``, ``linear_solver`` and ``cg_steps`` are then ignored).
        max_steps: step limit of each solve (per pyramid level); ``None``: the fit's default
            (200 for landmarks and poses, 500 local-global iterations for
            ``rigidity_model="arap"``; for images 100 per level on the host, 30 compiled).
            Reaching it at the finest level gives ``success=False`` (coarse levels are warm
            starts; see ``FitResult.history``).
        rtol, atol: the stopping tolerances (relative cost decrease; largest parameter step,
            px); ``None``: the fit's default: ``1e-10`` for landmarks and poses (``1e-6`` on
            the compiled path in float32; ``atol`` ``1e-6`` px for the local-global
            iterations); for images ``rtol=1e-4`` and ``atol=1e-3`` px at the finest level,
            doubled per coarser level on the host.
        linear_solver: ``"auto"`` (default) or ``"qr"``: ``"lm"`` and ``"gn"`` run on the host
            (float64, sparse normal equations, direct solves, nothing compiled;
            :mod:`diffffd._fit.sparse`); ``"cg"``: the compiled optimistix solve with
            matrix-free truncated CG on the normal equations (:mod:`diffffd._fit.solve`).
        cg_steps: CG iterations per step of the compiled path; ``None``: 50 for landmarks and
            poses, 10 for images.

    Examples:
        >>> import numpy as np
        >>> import diffffd
        >>> mesh = diffffd.ControlMesh(
        ...     [[0.0, 0.0], [20.0, 0.0], [0.0, 20.0], [20.0, 20.0]], [[0, 1, 3], [0, 3, 2]]
        ... )
        >>> surface = diffffd.Surface(mesh, levels=1)
        >>> options = diffffd.SolverOptions("gn", max_steps=20)
        >>> options.name, options.on_host
        ('gn', True)
        >>> diffffd.SolverOptions(linear_solver="cg").on_host  # the compiled optimistix solve
        False
        >>> r = diffffd.fit_landmarks(surface, [[10.0, 10.0]], [[11.0, 10.0]], solver=options,
        ...                           foldover=1e-3)  # the barrier makes the fit nonlinear
        >>> r.success, r.history[-1]["stage"], r.steps <= 20
        (True, 'gn', True)
    """

    method: Any = "lm"
    max_steps: int | None = None
    rtol: float | None = None
    atol: float | None = None
    linear_solver: str = "auto"
    cg_steps: int | None = None

    def __post_init__(self):
        m = self.method
        if isinstance(m, str):
            if m not in SOLVER_NAMES:
                raise FitError(
                    f"`solver` must be one of {SOLVER_NAMES} or an optimistix solver; got {m!r}."
                )
        elif not _is_optimistix_solver(m):
            raise FitError(
                f"`solver` must be one of {SOLVER_NAMES}, an optimistix least-squares solver or "
                f"minimiser; got {type(m).__name__}."
            )
        ms = self.max_steps
        if ms is not None and (
            isinstance(ms, bool) or not isinstance(ms, (int, np.integer)) or ms < 1
        ):
            raise FitError(f"`max_steps` must be a positive integer; got {ms!r}.")
        if self.linear_solver not in ("auto", "qr", "cg"):
            raise FitError(
                f"`linear_solver` must be 'auto', 'qr' or 'cg'; got {self.linear_solver!r}."
            )
        cg = self.cg_steps
        if cg is not None and (
            isinstance(cg, bool) or not isinstance(cg, (int, np.integer)) or cg < 1
        ):
            raise FitError(f"`cg_steps` must be a positive integer; got {cg!r}.")

    @property
    def name(self) -> str:
        """The method's name (``"lm"``, ``"gn"``, ``"bfgs"``, or the optimistix class name)."""
        return self.method if isinstance(self.method, str) else type(self.method).__name__

    @property
    def on_host(self) -> bool:
        """Whether the fits run on the host (:mod:`diffffd._fit.sparse`): ``"lm"`` or ``"gn"``
        by name with any linear solver but ``"cg"``; else the compiled optimistix solve."""
        named = isinstance(self.method, str) and self.method in ("lm", "gn")
        return named and self.linear_solver != "cg"


# keyword -> (object, field)
_SHORTHANDS = {
    "smoothness": ("regularisation", "smoothness"),
    "rigidity": ("regularisation", "rigidity"),
    "foldover": ("regularisation", "foldover"),
    "foldover_fraction": ("regularisation", "foldover_fraction"),
    "rigidity_model": ("regularisation", "rigidity_model"),
    "free": ("unknowns", "points"),
    "fit_tension": ("unknowns", "tension"),
    "fit_normal": ("unknowns", "normal"),
    "levels": ("pyramid", "levels"),
    "surface_levels": ("pyramid", "surface_levels"),
    "pad": ("pyramid", "pad"),
    "max_steps": ("solver", "max_steps"),
    "rtol": ("solver", "rtol"),
    "atol": ("solver", "atol"),
    "linear_solver": ("solver", "linear_solver"),
    "cg_steps": ("solver", "cg_steps"),
}


def as_solver_options(solver) -> SolverOptions:
    """A :class:`SolverOptions` from a name, an optimistix solver or options."""
    if isinstance(solver, SolverOptions):
        return solver
    return SolverOptions(method=solver)


def merge_shorthands(
    function: str,
    shorthands: dict,
    *,
    regularisation: Regularisation,
    unknowns: Unknowns,
    solver: SolverOptions,
    pyramid: Pyramid | None = None,
) -> tuple[Regularisation, Unknowns, SolverOptions, Pyramid | None]:
    """Apply field keywords (``smoothness=...``, ``free=...``, ...) to the option objects."""
    groups = {
        "regularisation": regularisation,
        "unknowns": unknowns,
        "solver": solver,
        "pyramid": pyramid,
    }
    changes: dict[str, dict] = {k: {} for k in groups}
    for key, value in shorthands.items():
        if key not in _SHORTHANDS or (_SHORTHANDS[key][0] == "pyramid" and pyramid is None):
            known = sorted(k for k, (g, _) in _SHORTHANDS.items() if groups[g] is not None)
            raise TypeError(
                f"{function}() got an unexpected keyword argument {key!r}; the option keywords "
                f"are {', '.join(known)}."
            )
        group, field = _SHORTHANDS[key]
        changes[group][field] = value
    out = {
        g: (dataclasses.replace(obj, **changes[g]) if changes[g] else obj)
        for g, obj in groups.items()
    }
    return out["regularisation"], out["unknowns"], out["solver"], out["pyramid"]
