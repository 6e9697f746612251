"""Least-absolute-error coefficient solvers behind one entry point, solve_coefficients."""

from mosvla_jax.skills.solvers.api import HOST_SOLVERS, SOLVERS, solve_coefficients
from mosvla_jax.skills.solvers.cvxpy_ref import solve_cvxpy
from mosvla_jax.skills.solvers.highs import solve_highs
from mosvla_jax.skills.solvers.irls import solve_irls
from mosvla_jax.skills.solvers.lstsq import solve_lstsq
from mosvla_jax.skills.solvers.regularised import affine_span
from mosvla_jax.skills.solvers.result import SolveResult, l1_objective

__all__ = [
    "HOST_SOLVERS",
    "SOLVERS",
    "SolveResult",
    "affine_span",
    "l1_objective",
    "solve_coefficients",
    "solve_cvxpy",
    "solve_highs",
    "solve_irls",
    "solve_lstsq",
]
