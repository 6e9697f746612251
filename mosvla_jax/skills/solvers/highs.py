"""Exact L1 fits on the host: HiGHS (through scipy's linprog) on the dual linear program.

The primal min_a ||y - G a||_1 has n + k variables; its dual, max_u y.u s.t. G^T u = 0 and -1 <= u <= 1, has
only k equality constraints and box bounds, which HiGHS solves several times faster than cvxpy solves the
primal. The primal coefficients are the equality constraints' multipliers: linprog minimises -y.u, whose
optimal value as a function of the right-hand side b of G^T u = b is max_a (a.b - ||y + G a||_1), so its
derivative at b = 0 (the marginals) is -alpha.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linprog

from mosvla_jax.errors import SolverError
from mosvla_jax.skills.solvers.problem import column_scales
from mosvla_jax.skills.solvers.result import SolveResult, solve_each_on_host

# Interior point with crossover (so the answer is still an exact vertex) and no presolve is ~1.5x faster than
# the default dual simplex on the paper's problem size; the default is the fallback.
_ATTEMPTS = (("highs-ipm", {"presolve": False}), ("highs", {}))


def solve_one_highs(G: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, int]:
    """One L1 fit: G (n, k) float64, y (n,) float64 -> (alpha (k,), HiGHS iterations).

    Columns and targets are rescaled to unit size first so that HiGHS' absolute tolerances are relative ones;
    all-zero columns are left out (their coefficient is 0). Raises SolverError if HiGHS fails.
    """
    k = G.shape[1]
    alpha = np.zeros(k)
    y_scale = np.mean(np.abs(y))
    live = np.flatnonzero(np.any(G != 0, axis=0))
    if y_scale == 0 or live.size == 0:
        return alpha, 0
    col = column_scales(G[:, live])
    Gs = G[:, live] / col
    for method, options in _ATTEMPTS:
        res = linprog(
            -y / y_scale, A_eq=Gs.T, b_eq=np.zeros(live.size), bounds=(-1.0, 1.0), method=method, options=options
        )
        if res.status == 0:
            break
    else:
        raise SolverError(f"HiGHS failed ({res.message})")
    alpha[live] = -res.eqlin.marginals * y_scale / col
    return alpha, int(res.nit)


def solve_highs(basis: np.ndarray, targets: np.ndarray, mask: np.ndarray | None = None) -> SolveResult:
    """Exact L1 fits, one HiGHS LP (the dual) per dataset, on the host in float64.

    Args:
      basis: (datasets, m, k, d_a); targets: (datasets, m, d_a); mask: optional (datasets, m) bool.
    Returns:
      SolveResult of numpy arrays; coefficients (datasets, k) float64.
    """
    return solve_each_on_host(basis, targets, mask, solve_one_highs, "highs", fallback="cvxpy")
