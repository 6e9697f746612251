"""The paper's coefficient solve, kept as the reference: cvxpy on the primal L1 problem, default solver."""

from __future__ import annotations

import cvxpy as cp
import numpy as np

from mosvla_jax.errors import SolverError
from mosvla_jax.skills.solvers.result import SolveResult, solve_each_on_host


def solve_one_cvxpy(G: np.ndarray, y: np.ndarray, cvxpy_solver: str | None = None) -> tuple[np.ndarray, int]:
    """One L1 fit: G (n, k), y (n,) -> (alpha (k,), solver iterations or -1 if unreported).

    Raises SolverError if cvxpy fails or reports a non-optimal status.
    """
    a = cp.Variable(G.shape[1])
    problem = cp.Problem(cp.Minimize(cp.norm1(y - G @ a)))
    try:
        problem.solve(solver=cvxpy_solver)
    except cp.SolverError as err:
        raise SolverError(f"cvxpy failed ({err})") from None
    if problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or a.value is None:
        raise SolverError(f"cvxpy returned status {problem.status!r}")
    iterations = problem.solver_stats.num_iters
    return np.asarray(a.value, np.float64), -1 if iterations is None else int(iterations)


def solve_cvxpy(
    basis: np.ndarray, targets: np.ndarray, mask: np.ndarray | None = None, cvxpy_solver: str | None = None
) -> SolveResult:
    """L1 fits as the paper does them: one cvxpy problem per dataset, on the host in float64.

    Args:
      basis: (datasets, m, k, d_a); targets: (datasets, m, d_a); mask: optional (datasets, m) bool.
      cvxpy_solver: a cvxpy solver name, or None for cvxpy's default (CLARABEL for this LP).
    Returns:
      SolveResult of numpy arrays; coefficients (datasets, k) float64.
    """
    return solve_each_on_host(
        basis, targets, mask, lambda G, y: solve_one_cvxpy(G, y, cvxpy_solver), "cvxpy", fallback="highs"
    )
