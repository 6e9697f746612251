"""One entry point for every coefficient solver: solve_coefficients(basis, targets, mask, solver=name)."""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import numpy as np

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.skills.solvers.cvxpy_ref import solve_cvxpy
from mosvla_jax.skills.solvers.highs import solve_highs
from mosvla_jax.skills.solvers.irls import DEFAULT_ITERATIONS, DEFAULT_PIVOTS, solve_irls
from mosvla_jax.skills.solvers.lstsq import DEFAULT_RIDGE, solve_lstsq
from mosvla_jax.skills.solvers.regularised import (
    check_regularisation_shapes,
    check_regularisation_values,
    solve_regularised,
)
from mosvla_jax.skills.solvers.result import SolveResult
from mosvla_jax.skills.solvers.validation import check_shapes, check_values, is_traced

SOLVERS = ("cvxpy", "highs", "irls", "lstsq")
HOST_SOLVERS = ("cvxpy", "highs")  # exact, float64, numpy on the host; cannot run under jax.jit


def solve_coefficients(
    basis: Any,
    targets: Any,
    mask: Any = None,
    *,
    solver: str = "highs",
    warm_start: Any = None,
    prior: Any = None,
    prior_weight: float = 0.0,
    span: Any = None,
    iterations: int = DEFAULT_ITERATIONS,
    pivots: int = DEFAULT_PIVOTS,
    ridge: float = DEFAULT_RIDGE,
    check: bool = True,
) -> SolveResult:
    """Fit one coefficient vector per dataset: alpha = argmin_a sum_{valid s} ||y_s - sum_i a_i g_i(s)||_1.

    Optionally regularised (regularised.py): with prior_weight > 0 the objective gains
    prior_weight * ||a - prior||_1, and with a span alpha is restricted to mean + directions @ b.

    Args:
      basis: (datasets, m, k, d_a) basis outputs g_i(s), numpy or jax.
      targets: (datasets, m, d_a) actions y_s.
      mask: optional (datasets, m) bool, True for valid samples (ragged buffers, short demos); None = all.
      solver: one of SOLVERS. "highs" (exact LP, host), "cvxpy" (the paper's reference, host), "irls"
        (float32 on the basis' device, callable inside jax.jit), "lstsq" (ridge least squares, ablations).
      warm_start: optional (datasets, k) previous coefficients; "irls" starts from them, the others ignore it.
      prior: optional (datasets, k) or (k,) coefficients to pull towards; needed when prior_weight > 0.
      prior_weight: a concrete number >= 0 (static under jit); 0 (the default) is the plain fit. The penalty
        enters as k extra rows prior_weight * e_i with targets prior_weight * prior_i, which every solver
        fits like data rows: an L1 pull for "highs", "cvxpy" and "irls", a squared one
        (prior_weight^2 * ||a - prior||_2^2, the rows counted in its sample mean) for "lstsq".
      span: optional pair (mean (datasets, k) or (k,), directions (k, r)), e.g. affine_span(table): alpha =
        mean + directions @ b with b fitted (r unknowns). With a prior as well, the penalty still measures
        alpha - prior (pass prior=mean to pull towards the mean); "lstsq"'s ridge then acts on b.
      iterations: "irls" reweighting iterations (static).
      pivots: "irls" most simplex pivots that finish the fit at an optimal vertex (static; 0 = none).
      ridge: "lstsq" ridge on the mean Gram.
      check: check values (empty masks, NaN/inf) when the arrays are concrete; under jit only shapes are
        checked, and "irls" gives a dataset with non-finite input zero coefficients and a NaN objective.
    Returns:
      SolveResult: coefficients (datasets, k) and per-dataset objective, relative_residual, iterations. The
      objective and relative residual are those of the data rows only (the penalty is not included).
    Raises:
      InvalidInputError (a ValueError): unknown solver, wrong shapes, an empty mask for a dataset, NaN/inf
        in a valid sample of basis or targets or in prior/span, a bad prior_weight; the message names the
        dataset and the array.
      SolverError: a host solver failed; the message names the dataset.
    """
    if solver not in SOLVERS:
        raise InvalidInputError(f"unknown coefficient solver {solver!r}; choose one of {', '.join(SOLVERS)}")
    check_shapes(basis, targets, mask, warm_start)
    weight, span = check_regularisation_shapes(tuple(basis.shape), prior, prior_weight, span)
    traced = is_traced(basis, targets, mask, warm_start, prior, *(span or ()))
    if traced and solver in HOST_SOLVERS:
        raise InvalidInputError(
            f"solver {solver!r} runs on the host and cannot be traced by jax.jit; "
            "use solver='irls' (or 'lstsq') inside jit"
        )
    if check and not traced:
        check_values(basis, targets, mask, warm_start)
        check_regularisation_values(prior, span)

    def solve(basis: Any, targets: Any, mask: Any, warm_start: Any) -> SolveResult:
        return _solve_plain(basis, targets, mask, solver, warm_start, iterations, pivots, ridge)

    if weight == 0 and span is None:
        return solve(basis, targets, mask, warm_start)
    xp = np if solver in HOST_SOLVERS else jnp
    return solve_regularised(solve, solver, basis, targets, mask, warm_start, prior, weight, span, xp)


def _solve_plain(
    basis: Any, targets: Any, mask: Any, solver: str, warm_start: Any, iterations: int, pivots: int, ridge: float
) -> SolveResult:
    """The unregularised fit with checked input, dispatched to the solver."""
    if solver in HOST_SOLVERS:
        host_mask = None if mask is None else np.asarray(mask) != 0
        if solver == "highs":
            return solve_highs(np.asarray(basis), np.asarray(targets), host_mask)
        return solve_cvxpy(np.asarray(basis), np.asarray(targets), host_mask)
    device_mask = None if mask is None else jnp.asarray(mask)
    if solver == "irls":
        return solve_irls(jnp.asarray(basis), jnp.asarray(targets), device_mask, warm_start, iterations, pivots)
    return solve_lstsq(jnp.asarray(basis), jnp.asarray(targets), device_mask, ridge)
