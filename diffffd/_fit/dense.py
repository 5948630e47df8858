"""Small nonlinear fits on the host: Levenberg-Marquardt / Gauss-Newton with a dense Jacobian
(docs/method.md §Solvers).

Landmark and pose fits with tension, normal, rigidity or the fold-over barrier have few
parameters (two per free control point, one per fitted tag) and few residuals. For them the
iteration runs on the host in NumPy float64 around *one* small compiled function, the raveled
residual and its forward-mode Jacobian at ``y`` (``jax.jacfwd``): it traces and compiles in a
fraction of the time of a whole optimistix solve (whose trace holds the loop, the linear solver
and the termination logic), and it is cached per problem structure like any jitted function.

The iteration is MINPACK's Levenberg-Marquardt with Marquardt's diagonal scaling
(``J^T J + lambda diag(J^T J)``) and Nielsen's damping update; ``"gn"`` takes full Gauss-Newton
steps (``lambda = 0``, a tiny ridge for rank deficiency). It stops when the step is below
``atol + rtol * |y|`` (max norm, parameter units) or the cost no longer decreases by more than
``rtol`` relatively, and reports optimistix ``RESULTS`` (``nonlinear_max_steps_reached`` at the
step limit, ``nonfinite`` for NaN/inf) so results read the same as the compiled solvers'.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.flatten_util import ravel_pytree

from diffffd._fit.problem import _Problem, _report, _weighted_residuals

__all__ = ["DENSE_LIMIT", "dense_solve"]

DENSE_LIMIT = 4_000_000  # residuals x parameters: a dense Jacobian up to ~32 MB in float64

TRACES = {"dense": 0}


@eqx.filter_jit
def _residual_and_jacobian(flat, problem: _Problem, unravel):
    TRACES["dense"] += 1  # runs while tracing only

    def f(v):
        r = _weighted_residuals(unravel(v), problem)
        return jnp.concatenate([jnp.ravel(x) for x in jax.tree_util.tree_leaves(r)])

    return f(flat), jax.jacfwd(f)(flat)


@eqx.filter_jit
def _norms(y, problem: _Problem):
    return _report(y, problem)


def dense_solve(y0: dict, problem: _Problem, *, method: str, max_steps: int, rtol, atol):
    """``(y, result, steps, norms, cost)`` like :func:`diffffd._fit.solve.solve`."""
    flat0, unravel = ravel_pytree(y0)
    dtype = flat0.dtype

    def evaluate(x):
        r, J = _residual_and_jacobian(jnp.asarray(x, dtype), problem, unravel)
        return np.asarray(r, np.float64), np.asarray(J, np.float64)

    x = np.asarray(flat0, np.float64)
    r, J = evaluate(x)
    cost = float(r @ r)
    result = optx.RESULTS.successful
    lam, nu = None, 2.0
    steps = 0
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(J)) and np.all(np.isfinite(x))):
        result = optx.RESULTS.nonfinite
    else:
        result = optx.RESULTS.nonlinear_max_steps_reached
        while steps < max_steps:
            steps += 1
            H = J.T @ J
            g = J.T @ r
            d = np.maximum(np.diag(H), 1e-12 * max(float(np.max(np.diag(H), initial=0.0)), 1e-300))
            if lam is None:
                lam = 1e-3 if method == "lm" else 0.0
            A = H + (lam * np.diag(d) if method == "lm" else 1e-12 * np.diag(d))
            try:
                dx = -np.linalg.solve(A, g)
            except np.linalg.LinAlgError:
                dx = -np.linalg.lstsq(A, g, rcond=None)[0]
            small = np.max(np.abs(dx), initial=0.0) <= atol + rtol * np.max(np.abs(x), initial=0.0)
            x_new = x + dx
            r_new, J_new = evaluate(x_new)
            if not (np.all(np.isfinite(r_new)) and np.all(np.isfinite(J_new))):
                if method != "lm":
                    result = optx.RESULTS.nonfinite
                    break
                lam, nu = lam * nu, nu * 2.0  # treat as a rejected step
                continue
            cost_new = float(r_new @ r_new)
            predicted = -(2.0 * g @ dx + dx @ H @ dx)
            rho = (cost - cost_new) / predicted if predicted > 0 else -1.0
            accepted = method != "lm" or rho > 0
            if accepted:
                decrease = cost - cost_new
                x, r, J, cost = x_new, r_new, J_new, cost_new
                if method == "lm":
                    lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                    nu = 2.0
                if small or (0 <= decrease <= rtol * cost and small):
                    result = optx.RESULTS.successful
                    break
            else:
                lam, nu = lam * nu, nu * 2.0
                if small:  # MINPACK's xtol: even the damped step is below atol
                    result = optx.RESULTS.successful
                    break
            if cost == 0.0:
                result = optx.RESULTS.successful
                break
    y = unravel(jnp.asarray(x, dtype))
    norms, total = _norms(y, problem)
    return y, result, steps, norms, total
