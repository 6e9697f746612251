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
from mosvla_jax.skills.solvers.result import SolveResult
from mosvla_jax.skills.solvers.validation import check_shapes, check_values, is_traced

SOLVERS = ("cvxpy", "highs", "irls", "lstsq")
HOST_SOLVERS = ("cvxpy", "highs")  # exact, float64, numpy on the host; cannot run under jax.jit


def solve_coefficients(basis: Any, targets: Any, mask: Any = None, *, solver: str = "highs",
                       warm_start: Any = None, iterations: int = DEFAULT_ITERATIONS,
                       pivots: int = DEFAULT_PIVOTS, ridge: float = DEFAULT_RIDGE,
                       check: bool = True) -> SolveResult:
    """Fit one coefficient vector per dataset: alpha = argmin_a sum_{valid s} ||y_s - sum_i a_i g_i(s)||_1.

    Args:
      basis: (datasets, m, k, d_a) basis outputs g_i(s), numpy or jax.
      targets: (datasets, m, d_a) actions y_s.
      mask: optional (datasets, m) bool, True for valid samples (ragged buffers, short demos); None = all.
      solver: one of SOLVERS. "highs" (exact LP, host), "cvxpy" (the paper's reference, host), "irls"
        (float32 on the basis' device, callable inside jax.jit), "lstsq" (ridge least squares, ablations).
      warm_start: optional (datasets, k) previous coefficients; "irls" starts from them, the others ignore it.
      iterations: "irls" reweighting iterations (static).
      pivots: "irls" most simplex pivots that finish the fit at an optimal vertex (static; 0 = none).
      ridge: "lstsq" ridge on the mean Gram.
      check: check values (empty masks, NaN/inf) when the arrays are concrete; under jit only shapes are
        checked, and "irls" gives a dataset with non-finite input zero coefficients and a NaN objective.
    Returns:
      SolveResult: coefficients (datasets, k) and per-dataset objective, relative_residual, iterations.
    Raises:
      InvalidInputError (a ValueError): unknown solver, wrong shapes, an empty mask for a dataset, NaN/inf
        in a valid sample of basis or targets; the message names the dataset and the array.
      SolverError: a host solver failed; the message names the dataset.
    """
    if solver not in SOLVERS:
        raise InvalidInputError(f"unknown coefficient solver {solver!r}; choose one of {', '.join(SOLVERS)}")
    check_shapes(basis, targets, mask, warm_start)
    traced = is_traced(basis, targets, mask, warm_start)
    if traced and solver in HOST_SOLVERS:
        raise InvalidInputError(f"solver {solver!r} runs on the host and cannot be traced by jax.jit; "
                                "use solver='irls' (or 'lstsq') inside jit")
    if check and not traced:
        check_values(basis, targets, mask, warm_start)
    if solver in HOST_SOLVERS:
        host_mask = None if mask is None else np.asarray(mask) != 0
        if solver == "highs":
            return solve_highs(np.asarray(basis), np.asarray(targets), host_mask)
        return solve_cvxpy(np.asarray(basis), np.asarray(targets), host_mask)
    device_mask = None if mask is None else jnp.asarray(mask)
    if solver == "irls":
        return solve_irls(jnp.asarray(basis), jnp.asarray(targets), device_mask, warm_start, iterations, pivots)
    return solve_lstsq(jnp.asarray(basis), jnp.asarray(targets), device_mask, ridge)
