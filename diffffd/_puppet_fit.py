"""Fitting a puppet's pose to a target picture: one part, a few, or the whole puppet.

The unknowns are the own pose points of the fitted parts at one time (canvas pixels; for a
bound part its own offset on top of its parent, :mod:`diffffd._rig`); every other part keeps
its pose at that time. The residuals are the composited frame (every part drawn in the
frame's draw order, bound parts on their parents, :class:`~diffffd.PuppetProgram`) minus the
target, per pixel and colour channel, divided by ``sqrt(H W)``: premultiplied colours
against an RGBA target, weighted by the smaller of the two alphas, or RGB over the (opaque)
background against an RGB target, weighted by the puppet's alpha. (Coverage has no gradient
in a push render: a pixel only one picture covers would pull the texture the wrong way, so
it does not count; the weights are constants of each step.) Plus a smoothness term
``sqrt(smoothness / E)`` times the difference of the displacements at the two ends of each
of the ``E`` control edges of every fitted part (a part whose own picture is flat there moves
with its neighbours). Levenberg-Marquardt (optimistix, matrix-free CG on the normal equations)
minimises the half sum of squares. The whole chain -- bindings, surfaces, push renders,
compositing -- is one differentiable JAX function, so a fit of a parent alone is driven by
its children's pixels as much as by its own.

The push render carries gradients through the texture inside each triangle, not through
its silhouette (:mod:`diffffd._render`): a part is found by its texture, so a flat-coloured
part is fitted only through the parts that follow it (or by its smoothness).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from diffffd._errors import FitError, FitWarning, ImageError
from diffffd._fit.solve import _cg, _LevenbergMarquardt
from diffffd._keyframes import Pose
from diffffd._puppet import Puppet, as_rgba, part_poses, puppet_times
from diffffd._rig import PuppetProgram, _background_rgba, composite
from diffffd._scene import Playback

__all__ = ["PuppetFitSettings", "PuppetFitResult", "fit_puppet"]

#: A fit whose cost fell below this fraction of its start has matched its target.
_VANISHED = 1e-10


@dataclasses.dataclass(frozen=True)
class PuppetFitSettings:
    """How :func:`fit_puppet` runs.

    Attributes:
        max_steps: Levenberg-Marquardt steps at most.
        smoothness: weight of the displacement differences along the fitted parts' control
            edges (against the mean squared pixel error).
        cg_steps: conjugate-gradient steps per linear solve.
        background: the colour behind the puppet (1, 3 or 4 straight values) for a target
            without alpha (``None``: the puppet's playback background, else black).
        antialias: samples per pixel axis of the renders.

    Examples:
        >>> PuppetFitSettings(max_steps=10).smoothness
        0.001
    """

    max_steps: int = 40
    smoothness: float = 1e-3
    cg_steps: int = 40
    background: Any = None
    antialias: int = 1

    def __post_init__(self):
        for name in ("max_steps", "cg_steps", "antialias"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise FitError(f"`{name}` must be a positive integer; got {v!r}.")
        s = self.smoothness
        if isinstance(s, bool) or not isinstance(s, int | float) or not 0 <= s < float("inf"):
            raise FitError(f"`smoothness` must be a finite number >= 0; got {s!r}.")


@dataclasses.dataclass(frozen=True)
class PuppetFitResult:
    """What :func:`fit_puppet` found.

    Attributes:
        puppet: the input puppet with each fitted part's pose keyed at ``time`` (a key
            already at ``time`` is replaced; the key's tension and normal are the part's pose
            there).
        points: per fitted part name, its fitted own pose points ``(n, 2)``.
        time: the time of the fitted pose (seconds).
        success: the solver converged and the cost went down.
        steps: solver steps taken.
        cost_start, cost: the half sum of squared residuals before and after.
        message: in plain words.

    Examples:
        >>> r = PuppetFitResult(None, {}, 0.0, True, 3, 1.0, 0.5, "converged in 3 steps")
        >>> r.cost < r.cost_start
        True
    """

    puppet: Any
    points: dict
    time: float
    success: bool
    steps: int
    cost_start: float
    cost: float
    message: str


class _Problem(eqx.Module):
    program: PuppetProgram
    base: tuple[jax.Array, ...]
    tension: tuple[jax.Array, ...]
    normal: tuple[jax.Array, ...]
    edges: tuple[jax.Array, ...]
    order: jax.Array
    background: jax.Array
    target: jax.Array
    smooth: jax.Array
    free: tuple[int, ...] = eqx.field(static=True)
    alpha: bool = eqx.field(static=True)
    antialias: int = eqx.field(static=True)


def _residuals(y, problem: _Problem):
    points = list(problem.base)
    for k, i in enumerate(problem.free):
        points[i] = problem.base[i] + y[k]
    _, fine = problem.program.control_points(points, problem.tension, problem.normal)
    layers = problem.program.layers(fine, antialias=problem.antialias)
    out = composite(layers, problem.order, problem.background)
    a = out[..., 3:]
    if problem.alpha:  # premultiplied colours where both pictures have coverage
        both = jax.lax.stop_gradient(jnp.minimum(a, problem.target[..., 3:]))
        diff = both * (out[..., :3] * a - problem.target[..., :3])
    else:  # over the opaque background, where the puppet has coverage
        diff = jax.lax.stop_gradient(a) * (out[..., :3] - problem.target)
    h, w = problem.program.shape
    image = diff.ravel() / np.sqrt(h * w)
    smooth = [
        (jnp.sqrt(problem.smooth / e.shape[0]) * (d[e[:, 0]] - d[e[:, 1]])).ravel()
        for d, e in zip(y, problem.edges, strict=True)
    ]
    return (image, *smooth)


@eqx.filter_jit
def _solve(y0, problem: _Problem, max_steps: int, cg_steps: int):
    dtype = problem.target.dtype
    tol = 1e-8 if dtype == jnp.float64 else 1e-5
    solver = _LevenbergMarquardt(rtol=tol, atol=1e-4, linear_solver=_cg(cg_steps, dtype))

    def fn(y, args):
        return _residuals(y, args)

    def cost(y):
        return 0.5 * sum(jnp.sum(r**2) for r in _residuals(y, problem))

    sol = optx.least_squares(fn, solver, y0, problem, max_steps=max_steps, throw=False)
    # Both costs in one (vmapped) trace of the frame: each trace is another copy of the
    # renders in the compiled program.
    ends = jax.tree.map(lambda a, b: jnp.stack([a, b]), y0, sol.value)
    c0, c1 = jax.vmap(cost)(ends)
    return sol.value, sol.result, sol.stats["num_steps"], c0, c1


def _target(target: Any, puppet: Puppet, background: Any) -> tuple[np.ndarray, bool, np.ndarray]:
    """The target as compared (premultiplied RGBA, or RGB), whether it has alpha, and the
    straight background the frame is composited over."""
    a = np.asarray(target)
    channels = a.shape[2] if a.ndim == 3 else 1
    rgba = as_rgba(a, "the target picture")
    if rgba.shape[:2] != puppet.shape:
        raise ImageError(
            f"the target picture is {rgba.shape[0]} x {rgba.shape[1]} pixels; the puppet's "
            f"canvas is {puppet.shape[0]} x {puppet.shape[1]}. Give a target of the canvas size."
        )
    if channels in (2, 4):
        pre = np.concatenate([rgba[..., :3] * rgba[..., 3:], rgba[..., 3:]], axis=-1)
        return pre, True, np.zeros(4)
    pb = puppet.playback
    if background is None and pb is not None:
        background = pb.background
    bg, opaque = _background_rgba(0.0 if background is None else background)
    if not opaque:
        raise ImageError(
            "a target without alpha is compared with the puppet over an opaque background; "
            "give an opaque `background` (e.g. 0.0 or three values) or a target with alpha."
        )
    return rgba[..., :3], False, bg


def _free_parts(puppet: Puppet, parts: Sequence[str] | str | None) -> tuple[int, ...]:
    if parts is None:
        return tuple(range(len(puppet.parts)))
    names = [parts] if isinstance(parts, str) else list(parts)
    if not names:
        raise FitError("`parts` is empty; name at least one part to fit (or None: all).")
    free = sorted({puppet.index(n) for n in names})
    return tuple(free)


def _edges(mesh) -> np.ndarray:
    t = np.asarray(mesh.triangles)
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0)


def fit_puppet(
    puppet: Puppet,
    target: Any,
    *,
    parts: Sequence[str] | str | None = None,
    time: float | None = None,
    settings: PuppetFitSettings | None = None,
    program: PuppetProgram | None = None,
) -> PuppetFitResult:
    """Fit the pose of ``parts`` (names; default every part) of ``puppet`` at ``time``
    (default its first frame time) so that the composited frame matches ``target`` (the
    canvas size, ``(H, W, C)`` in [0, 1]; see the module docstring).

    ``program``: a :class:`~diffffd.PuppetProgram` of ``puppet`` drawn over the whole canvas
    (default built here). A fit that does not converge or does not lower the cost warns
    (:class:`~diffffd.FitWarning`) and says so in its result.

    Examples:
        >>> import numpy as np
        >>> from diffffd import ControlMesh, Part, Pose, Puppet, fit_puppet, render_puppet
        >>> mesh = ControlMesh([[2, 2], [13, 2], [13, 13], [2, 13]], [[0, 1, 2], [0, 2, 3]])
        >>> yy, xx = np.mgrid[:16, :16] / 15.0
        >>> picture = np.dstack([xx, yy, 0.5 + 0 * xx])
        >>> moved = Part("a", mesh, picture, poses=[Pose(mesh.points + [0.5, -0.3], time=0.0)])
        >>> target = next(iter(render_puppet(Puppet([moved], (16, 16), levels=0), [0.0])))[1]
        >>> fit = fit_puppet(Puppet([Part("a", mesh, picture)], (16, 16), levels=0), target)
        >>> fit.success, np.round(fit.points["a"].mean(0) - mesh.points.mean(0), 1)
        (True, array([ 0.5, -0.3]))
    """
    if not isinstance(puppet, Puppet):
        raise FitError(f"`puppet` must be a diffffd.Puppet; got {type(puppet).__name__}.")
    settings = PuppetFitSettings() if settings is None else settings
    free = _free_parts(puppet, parts)
    t = float(puppet_times(puppet)[0]) if time is None else float(time)
    tgt, alpha, bg = _target(target, puppet, settings.background)
    program = PuppetProgram.build(puppet) if program is None else program
    dtype = jnp.result_type(float)
    method = (puppet.playback or Playback()).method
    poses = [part_poses(p, np.array([t]), method) for p in puppet.parts]
    problem = _Problem(
        program=program,
        base=tuple(jnp.asarray(pb.points[0], dtype) for pb in poses),
        tension=tuple(jnp.asarray(pb.tension[0], dtype) for pb in poses),
        normal=tuple(jnp.asarray(pb.normal[0], dtype) for pb in poses),
        edges=tuple(jnp.asarray(_edges(puppet.parts[i].mesh), jnp.int32) for i in free),
        order=jnp.asarray(puppet.order_at(t), jnp.int32),
        background=jnp.asarray(bg, dtype),
        target=jnp.asarray(tgt, dtype),
        smooth=jnp.asarray(settings.smoothness, dtype),
        free=free,
        alpha=alpha,
        antialias=settings.antialias,
    )
    y0 = tuple(jnp.zeros_like(problem.base[i]) for i in free)
    y, result, steps, c0, c1 = _solve(y0, problem, settings.max_steps, settings.cg_steps)
    c0, c1, steps = float(c0), float(c1), int(steps)
    converged = bool(result == optx.RESULTS.successful)
    finite = all(bool(np.isfinite(np.asarray(d)).all()) for d in y) and np.isfinite(c1)
    # A residual that vanished can leave the next linear solve 0/0 (its right-hand side is
    # zero): the point reached is the answer, not a failure.
    vanished = finite and c1 <= _VANISHED * c0
    ok = (converged or vanished) and finite and c1 < c0
    if ok:
        how = "converged" if converged else "the residual vanished"
        message = f"{how} in {steps} step{'s' if steps != 1 else ''}; cost {c0:.3g} -> {c1:.3g}"
    elif not finite:
        message = "the fit gave non-finite positions (check the target and the start pose)"
    elif result == optx.RESULTS.nonlinear_max_steps_reached:
        message = (
            f"stopped at max_steps={steps} without converging (cost {c0:.3g} -> {c1:.3g}); "
            "raise max_steps or start closer"
        )
    elif not converged:
        message = f"the solver failed after {steps} steps ({optx.RESULTS[result]})"
    else:
        message = f"the cost did not go down ({c0:.3g} -> {c1:.3g}): the start is as good"
    if not ok:
        import warnings

        warnings.warn(f"fit_puppet: {message}", FitWarning, stacklevel=2)
    fitted = {
        puppet.parts[i].name: np.asarray(problem.base[i] + d, np.float64)
        for i, d in zip(free, y, strict=True)
    }
    out = puppet
    for i in free:
        part = puppet.parts[i]
        key = Pose(
            fitted[part.name], np.asarray(poses[i].tension[0]), np.asarray(poses[i].normal[0]),
            time=t,
        )  # fmt: skip
        keys = [p for p in part.poses if p.time != t] + [key]
        out = out.replace_part(part.name, poses=sorted(keys, key=lambda p: p.time))
    return PuppetFitResult(out, fitted, t, ok, steps, c0, c1, message)
