"""The compiled solvers of the nonlinear fits (docs/method.md §Solvers).

Fits with ``"lm"`` or ``"gn"`` by name run on the host (:mod:`diffffd._fit.sparse`) unless
``linear_solver="cg"``; this module solves the others: ``"bfgs"``, optimistix instances, and
``linear_solver="cg"`` (matrix-free, for problems whose normal equations should not be formed).

``optx.LevenbergMarquardt`` (``"lm"``, default), ``optx.GaussNewton`` (``"gn"``) or ``optx.BFGS``
(``"bfgs"``, on ``cost / 2``), or any optimistix solver instance passed in
:class:`~diffffd._fit.options.SolverOptions`. Least-squares steps use a matrix-free linear solver
-- CG on the normal equations (``lx.Normal(lx.CG)``), whose Jacobian products are JAX
JVPs/VJPs, so the residuals x parameters Jacobian is never stored. CG is truncated (an inexact Newton step:
reaching ``cg_steps`` is not a failure; the trust region of LM judges the step). LM and GN also
stop on MINPACK's step test (the next proposed step is shorter than ``atol``). Before solving,
the objective is multiplied by a constant that makes the mean diagonal of ``J^T J`` one
(estimated with four random probes), so the solvers' scale-dependent defaults (LM's initial
damping, BFGS's initial Hessian) fit any image size or weight.

:func:`solve` is one ``eqx.filter_jit`` program per problem structure and shapes: the solver
instance and the problem's arrays are arguments, so a second fit with the same shapes (another
frame, another image, another pyramid level when padded) reuses the compiled program.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx

from diffffd._fit.compiled import (
    _half_cost,
    _jacobian_gain,
    _Problem,
    _report,
    _weighted_residuals,
)
from diffffd._fit.options import SolverOptions
from diffffd._fit.report import finish, result_of  # noqa: F401 (their home before)


class _TruncatedCG(lx.AbstractLinearSolver):
    """``lx.Normal(lx.CG)`` whose ``max_steps`` is a truncation, not a failure.

    An inexact (truncated-CG) Gauss-Newton / Levenberg-Marquardt step: the nonlinear solver
    judges the step, so stopping CG early is not an error. Other failures pass through.
    """

    inner: lx.AbstractLinearSolver

    def init(self, operator, options):
        return self.inner.init(operator, options)

    def compute(self, state, vector, options):
        sol, result, stats = self.inner.compute(state, vector, options)
        result = lx.RESULTS.where(
            result == lx.RESULTS.max_steps_reached, lx.RESULTS.successful, result
        )
        return sol, result, stats

    def transpose(self, state, options):
        return self.inner.transpose(state, options)

    def conj(self, state, options):
        return self.inner.conj(state, options)

    def assume_full_rank(self):
        return self.inner.assume_full_rank()


def _cg(cg_steps: int, dtype) -> lx.AbstractLinearSolver:
    tol = 1e-6 if dtype == jnp.float64 else 1e-4
    return _TruncatedCG(
        lx.Normal(lx.CG(rtol=tol, atol=0.0, norm=optx.two_norm, max_steps=cg_steps))
    )


def _step_small(solver, y, state):
    """MINPACK's ``xtol`` test: the step the solver proposes next is below ``atol``.

    After rejected steps, Levenberg-Marquardt proposes ever shorter steps from the best point
    so far; once the proposal is shorter than ``atol`` (max norm, parameter units: pixels of
    displacement, log-tension, radians) no step the model trusts can improve the fit, and the
    solve has converged at the last accepted point. (optimistix's own Cauchy test only looks
    at *accepted* steps, so near a kink of the bilinear objective it would wait for a tiny
    step to be accepted by chance.)
    """
    diff = jax.tree_util.tree_map(lambda a, b: a - b, state.y_eval, y)
    return jnp.invert(state.first_step) & (solver.norm(diff) < solver.atol)


class _LevenbergMarquardt(optx.LevenbergMarquardt):
    """``optx.LevenbergMarquardt`` that also stops on MINPACK's step test (:func:`_step_small`)."""

    def terminate(self, fn, y, args, options, state, tags):
        terminate, result = super().terminate(fn, y, args, options, state, tags)
        return terminate | _step_small(self, y, state), result


class _GaussNewton(optx.GaussNewton):
    """``optx.GaussNewton`` that also stops when its (full) step is below ``atol``."""

    def terminate(self, fn, y, args, options, state, tags):
        terminate, result = super().terminate(fn, y, args, options, state, tags)
        return terminate | _step_small(self, y, state), result


def make_solver(options: SolverOptions, *, rtol, atol, cg_steps, dtype):
    """The optimistix solver for ``options`` (an instance in ``options.method`` is used as is).

    ``rtol``, ``atol``, ``cg_steps`` are the resolved defaults of the calling fit. ``"lm"`` and
    ``"gn"`` come here only with ``linear_solver="cg"`` (otherwise they run on the host,
    ``SolverOptions.on_host``), so their linear solver is the truncated CG.
    """
    if not isinstance(options.method, str):
        return options.method
    name = options.method
    rtol = rtol if options.rtol is None else options.rtol
    atol = atol if options.atol is None else options.atol
    cg_steps = cg_steps if options.cg_steps is None else options.cg_steps
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    ls = _cg(cg_steps, dtype)
    if name == "lm":
        return _LevenbergMarquardt(rtol=rtol, atol=atol, linear_solver=ls)
    return _GaussNewton(rtol=rtol, atol=atol, linear_solver=ls)


TRACES = {"solve": 0}  # how often :func:`solve` was traced (each trace is one compilation)


@eqx.filter_jit
def solve(solver, y0, problem: _Problem, max_steps: int):
    """One nonlinear solve: ``(y, result, steps, raw norms, cost)``, compiled per shapes."""
    TRACES["solve"] += 1  # runs while tracing only
    gain = jax.lax.stop_gradient(_jacobian_gain(y0, problem))
    problem = eqx.tree_at(lambda p: p.gain, problem, gain.astype(problem.gain.dtype))
    if isinstance(solver, optx.AbstractMinimiser):
        sol = optx.minimise(_half_cost, solver, y0, problem, max_steps=max_steps, throw=False)
    else:
        sol = optx.least_squares(
            _weighted_residuals, solver, y0, problem, max_steps=max_steps, throw=False
        )
    norms, cost = _report(sol.value, problem)
    return sol.value, sol.result, sol.stats["num_steps"], norms, cost
