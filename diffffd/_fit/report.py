"""The result of a fit and its report in plain words (docs/method.md §Results).

:class:`FitResult` holds the fitted pose, one :class:`LevelReport`-like dict per stage (pyramid
level or linear/nonlinear stage) with the steps *of that stage*, and a message that says what
went wrong and what to change. :meth:`FitResult.report` is the JSON-ready summary the CLI
stores; :meth:`FitResult.summary` the lines it prints.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from jaxtyping import Float

from diffffd._errors import FitError, FitWarning
from diffffd._lazy import jax_loaded, lazy
from diffffd._mesh import ControlMesh

__all__ = [
    "FitResult",
    "FitWarning",
    "HOST_RESULTS",
    "HostResult",
    "Stage",
    "finish",
    "plain_message",
    "result_name",
    "result_of",
    "tree_finite",
]

# Imported on first use: a fit solved on the host reports without JAX (docs: no JAX on the
# host path).
jax, optx = lazy("jax"), lazy("optimistix")

_RESULT_NAMES = (
    "successful",
    "nonlinear_max_steps_reached",
    "nonfinite",
    "nonlinear_divergence",
    "singular",
)


class HostResult:
    """The outcome of a solve run on the host, by its optimistix name (``"successful"``,
    ``"nonfinite"``, ...): equal to the ``optx.RESULTS`` item of that name, so
    ``result.result == optx.RESULTS.successful`` reads the same for host and compiled fits,
    without importing optimistix (nor JAX) for a host fit.

    Examples:
        >>> HOST_RESULTS.successful == HostResult("successful"), HOST_RESULTS.nonfinite
        (True, RESULTS.nonfinite)
    """

    __slots__ = ("name",)

    def __init__(self, name: str):
        if name not in _RESULT_NAMES:
            raise ValueError(f"unknown solver outcome {name!r}; one of {_RESULT_NAMES}.")
        self.name = name

    def __eq__(self, other):
        if isinstance(other, HostResult):
            return self.name == other.name
        if type(other).__name__ == "EnumerationItem":  # an optimistix RESULTS item
            return bool(other == getattr(optx.RESULTS, self.name))
        return NotImplemented

    def __ne__(self, other):
        eq = self.__eq__(other)
        return eq if eq is NotImplemented else not eq

    def __hash__(self) -> int:
        return hash(self.name)

    def __repr__(self) -> str:
        return f"RESULTS.{self.name}"

    @property
    def item(self):
        """The ``optx.RESULTS`` item of this outcome (imports optimistix)."""
        return getattr(optx.RESULTS, self.name)


class _HostResults:
    """``HOST_RESULTS.successful``, ...: the :class:`HostResult` of each outcome."""

    def __getattr__(self, name: str) -> HostResult:
        if name.startswith("_"):
            raise AttributeError(name)
        return HostResult(name)


HOST_RESULTS = _HostResults()


def result_name(result) -> str:
    """The optimistix name of a solve's outcome (a :class:`HostResult` or an ``optx.RESULTS``
    item), ``"unknown"`` for another item.

    Examples:
        >>> result_name(HOST_RESULTS.nonfinite)
        'nonfinite'
    """
    if isinstance(result, HostResult):
        return result.name
    for name in _RESULT_NAMES:
        if bool(result == getattr(optx.RESULTS, name)):
            return name
    return "unknown"


def _leaves(tree) -> list:
    if jax_loaded():
        return jax.tree_util.tree_leaves(tree)
    if isinstance(tree, dict):
        return [x for v in tree.values() for x in _leaves(v)]
    if isinstance(tree, (tuple, list)):
        return [x for v in tree for x in _leaves(v)]
    return [] if tree is None else [tree]


def tree_finite(tree) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in _leaves(tree))


@dataclasses.dataclass(frozen=True)
class Stage:
    """One solve of a fit, as its messages name it.

    Attributes:
        where: the stage, e.g. ``"level 2 of 3 (48x48 px)"``, ``"linear"``, ``"lm"``.
        max_steps: its step limit.
        solver: the solver's name (``"lm"``, ``"arap (local-global)"``, an optimistix class).
    """

    where: str
    max_steps: int | None
    solver: str


def plain_message(result, stage: Stage) -> str:
    """What a non-successful optimistix result means, and what to change, in plain words."""
    where, max_steps, solver = stage.where, stage.max_steps, stage.solver
    name = result_name(result)
    if name == "nonlinear_max_steps_reached":
        return (
            f"{where}: stopped at the step limit (max_steps={max_steps}, the maximum number of "
            "steps per level) before converging. Raise `max_steps`, loosen `atol`/`rtol`, or "
            "start closer to the answer (more pyramid levels, landmarks)."
        )
    if name == "nonfinite":
        return (
            f"{where}: the fit became non-finite (NaN or inf). Check the start pose "
            "(`points0`, `tension0`, `normal0`) and the images for NaN; if the mesh folds, "
            "raise `foldover` or `smoothness`."
        )
    if name == "nonlinear_divergence":
        return (
            f"{where}: the {solver} solver diverged. Raise `smoothness` or `foldover`, use "
            "more pyramid levels, or try solver='lm'."
        )
    if name == "singular":
        return (
            f"{where}: the linear system of a step was singular (some parameters are not "
            "determined by the data). Raise `smoothness`, or fit fewer unknowns."
        )
    why = name if isinstance(result, HostResult) else optx.RESULTS[result]
    return f"{where}: the {solver} solver failed ({why})."


@dataclasses.dataclass(frozen=True, eq=False)
class FitResult:
    """The fitted pose and a report.

    Attributes:
        points: ``(n, 2)`` fitted control points (pixels), NumPy float64.
        tension: ``(k,)`` fitted tensions (the start values where not fitted).
        normal: ``(k,)`` fitted normals in radians.
        result: the outcome of the last solve: the optimistix ``RESULTS`` item of a compiled
            solve (``optx.RESULTS[result]`` is optimistix's own message), a
            :class:`HostResult` of a host solve (equal to the ``RESULTS`` item of its name).
            Linear fits give ``successful`` or ``nonfinite``.
        success: True only if every solve succeeded and everything is finite.
        steps: solver steps of the last (finest) solve; never more than its ``max_steps``
            (1 for a linear solve). ``steps_per_level`` has the others.
        residuals: final 2-norm of each term's *raw* residual (unweighted; pixels for
            landmarks, pose, smoothness, rigidity; intensity for photometric and mask).
        cost: final weighted objective ``sum_t weight_t mean_t rho(r_t)``.
        message: a short success note, or what failed (which level) and what to change.
        history: one dict per stage (pyramid level coarse to fine, or linear/nonlinear stage)
            with its ``steps`` (of that stage alone), ``cost``, ``message``, ``success``.
        warnings: plain-words warnings about the input (also issued as :class:`FitWarning`).
        surface: the surface the fit was made on (for :meth:`field`), or None.
        source_shape, target_shape: ``(H, W)`` of the images of an image fit, else None.

    ``surface.evaluate(r.points, tension=r.tension, normal=r.normal)`` is the fitted pose.

    Examples:
        >>> import diffffd
        >>> mesh = diffffd.ControlMesh(
        ...     [[0.0, 0.0], [20.0, 0.0], [0.0, 20.0], [20.0, 20.0]], [[0, 1, 3], [0, 3, 2]]
        ... )
        >>> r = diffffd.fit_landmarks(diffffd.Surface(mesh, levels=1), [[10.0, 10.0]],
        ...                           [[11.0, 10.0]])
        >>> r.success, r.steps_per_level
        (True, (1,))
        >>> print(r.summary().splitlines()[0])
        fit: linear: converged in 1 step
        >>> sorted(r.report())
        ['cost', 'history', 'message', 'residuals', 'steps', 'steps_per_level', 'success',
         'warnings']
        >>> r.mesh(mesh).points.shape  # the fitted control mesh
        (4, 2)
    """

    points: Float[np.ndarray, "n 2"]
    tension: Float[np.ndarray, " k"]
    normal: Float[np.ndarray, " k"]
    result: Any
    success: bool
    steps: int
    residuals: dict
    cost: float
    message: str
    history: tuple = ()
    warnings: tuple[str, ...] = ()
    surface: Any = None
    source_shape: tuple[int, int] | None = None
    target_shape: tuple[int, int] | None = None

    @property
    def steps_per_level(self) -> tuple[int, ...]:
        """Steps of each stage (pyramid levels coarse to fine), each within its limit."""
        return tuple(int(h["steps"]) for h in self.history) or (self.steps,)

    def mesh(self, mesh: ControlMesh | None = None) -> ControlMesh:
        """``mesh`` (default: the fitted surface's own mesh) with the fitted points, tensions
        and normals (validated; may raise :class:`~diffffd._errors.MeshError` if the fit folded
        a control triangle)."""
        if mesh is None:
            if self.surface is None:
                raise FitError(
                    "this FitResult holds no surface; pass the mesh that was fitted: "
                    "result.mesh(mesh)."
                )
            mesh = self.surface.mesh
        return mesh.replace(points=self.points, tension=self.tension, normal=self.normal)

    def field(self, shape: tuple[int, int] | None = None, *, target_shape=None):
        """The fit's dense displacement field on pixel grids (both directions).

        Args:
            shape: ``(H, W)`` source grid (default: the source image's, for image fits).
            target_shape: ``(H, W)`` target grid of the inverse map (default: the target
                image's, else ``shape``).

        Returns:
            A :class:`diffffd.DisplacementField`.
        """
        from diffffd._fit.field import displacement_field

        if self.surface is None:
            raise FitError(
                "this FitResult holds no surface (it was built by hand, not returned by a fit); "
                "call diffffd.displacement_field(surface, result.points, ...) with the surface "
                "the fit was made on."
            )
        shape = self.source_shape if shape is None else shape
        if shape is None:
            raise FitError(
                "`shape` is required for a fit without images (there is no source image to take "
                "the grid from): pass field(shape=(H, W))."
            )
        if target_shape is None:
            target_shape = self.target_shape if self.target_shape is not None else shape
        return displacement_field(
            self.surface,
            self.points,
            tension=self.tension,
            normal=self.normal,
            shape=shape,
            target_shape=target_shape,
        )

    def report(self) -> dict:
        """A JSON-ready summary: success, message, steps per level, cost, residuals, history."""

        def clean(v):
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            if isinstance(v, (tuple, list)):
                return [clean(x) for x in v]
            if isinstance(v, (np.floating, float)):
                return float(v)
            if isinstance(v, (np.integer, int)) and not isinstance(v, bool):
                return int(v)
            if isinstance(v, (bool, np.bool_)):
                return bool(v)
            return v if isinstance(v, (str, type(None))) else str(v)

        return clean(
            {
                "success": self.success,
                "message": self.message,
                "steps": self.steps,
                "steps_per_level": list(self.steps_per_level),
                "cost": self.cost,
                "residuals": self.residuals,
                "history": [dict(h) for h in self.history],
                "warnings": list(self.warnings),
            }
        )

    def summary(self) -> str:
        """Two or three lines a person can read: the outcome, steps per level, residuals."""
        res = ", ".join(f"{k} {v:.4g}" for k, v in self.residuals.items())
        steps = " + ".join(str(s) for s in self.steps_per_level)
        lines = [f"fit: {self.message}", f"steps per level: {steps}; residual norms: {res}"]
        lines += [f"warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def finish(setup, solved, history, stage: Stage) -> FitResult:
    """:class:`FitResult` of one nonlinear solve (``solved``: ``(y, result, steps, raw norms,
    cost)`` as the host and compiled solves return it)."""
    y, result, steps, norms, cost = solved
    norms = {k: float(v) for k, v in norms.items()}
    return result_of(setup.unpack(y), result, int(steps), norms, float(cost), history, stage)


def result_of(pose, result, steps, norms, cost, history, stage: Stage) -> FitResult:
    """:class:`FitResult` with a plain-words message (``pose``: ``(points, tension, normal)``;
    ``stage``: where the solve ran, e.g. a pyramid level)."""
    p, t, a = pose
    ok = result_name(result) == "successful"
    finite = tree_finite((p, t, a)) and all(np.isfinite(v) for v in norms.values())
    if ok and not finite:
        result = (
            HOST_RESULTS.nonfinite if isinstance(result, HostResult) else optx.RESULTS.nonfinite
        )
        ok = False
    if ok:
        message = f"{stage.where}: converged in {steps} step{'s' if steps != 1 else ''}"
    else:
        message = plain_message(result, stage)
    return FitResult(
        points=p,
        tension=t,
        normal=a,
        result=result,
        success=ok,
        steps=steps,
        residuals=norms,
        cost=cost,
        message=message,
        history=tuple(history),
    )
