"""What every coefficient solver returns, and the L1 objective it is judged by."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mosvla_jax.errors import SolverError
from mosvla_jax.skills.solvers.problem import array_module, stack_rows


@dataclasses.dataclass(frozen=True)
class SolveResult:
    """Coefficients of one L1 fit per dataset, with per-dataset diagnostics.

    Host solvers ("cvxpy", "highs") return numpy float64 arrays; on-device solvers ("irls", "lstsq") return
    jax arrays on the basis' device. The class is a pytree (``solver`` is static), so a jitted function can
    return it.

    Attributes:
      coefficients: (datasets, k) the fitted alpha, never NaN.
      objective: (datasets,) sum over valid rows of |y - G alpha|.
      relative_residual: (datasets,) objective / ||y||_1 over the valid rows (0 when y is all zero).
      iterations: (datasets,) int: HiGHS or cvxpy iterations, IRLS iterations plus simplex pivots for
        "irls", 1 for "lstsq".
      solver: the solver's name.
    """

    coefficients: Any
    objective: Any
    relative_residual: Any
    iterations: Any
    solver: str


jax.tree_util.register_dataclass(
    SolveResult,
    data_fields=["coefficients", "objective", "relative_residual", "iterations"],
    meta_fields=["solver"],
)


def l1_objective(coefficients: Any, basis: Any, targets: Any, mask: Any = None) -> Any:
    """The least-absolute-error objective of given coefficients.

    Args:
      coefficients: (datasets, k).
      basis: (datasets, m, k, d_a) basis outputs.
      targets: (datasets, m, d_a) actions.
      mask: optional (datasets, m) bool, True for valid samples; invalid samples add nothing.
    Returns:
      (datasets,) sum over valid (sample, action dim) rows of |y - G alpha|, numpy for numpy input, jax
      otherwise.
    """
    xp = array_module(coefficients, basis, targets, mask)
    G, y, rows = stack_rows(basis, targets, mask, xp)
    residual = y - xp.einsum("dnk,dk->dn", G, coefficients)
    return xp.sum(xp.where(rows, xp.abs(residual), 0.0), axis=1)


def relative_residual(objective: Any, target_norm: Any) -> Any:
    """objective / target_norm elementwise, 0 where the targets are all zero (their best fit is exact).

    Args:
      objective, target_norm: (datasets,) arrays of the same module (numpy or jax).
    Returns:
      (datasets,) relative residual.
    """
    xp = array_module(objective, target_norm)
    return xp.where(target_norm > 0, objective / xp.where(target_norm > 0, target_norm, 1.0), 0.0)


def host_result(
    G: np.ndarray, y: np.ndarray, rows: np.ndarray, coefficients: np.ndarray, iterations: np.ndarray, solver: str
) -> SolveResult:
    """Package host-side coefficients with float64 diagnostics.

    Args:
      G: (datasets, n, k) stacked basis; y: (datasets, n) stacked targets; rows: (datasets, n) bool validity.
      coefficients: (datasets, k); iterations: (datasets,) int; solver: name.
    Returns:
      A SolveResult of numpy arrays.
    """
    residual = np.abs(y - np.einsum("dnk,dk->dn", G, coefficients))
    objective = np.where(rows, residual, 0.0).sum(axis=1)
    target_norm = np.where(rows, np.abs(y), 0.0).sum(axis=1)
    return SolveResult(
        coefficients=coefficients,
        objective=objective,
        relative_residual=relative_residual(objective, target_norm),
        iterations=np.asarray(iterations, np.int64),
        solver=solver,
    )


def solve_each_on_host(
    basis: np.ndarray,
    targets: np.ndarray,
    mask: np.ndarray | None,
    solve_one: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, int]],
    solver: str,
    fallback: str,
) -> SolveResult:
    """Run a host solver dataset by dataset in float64 and package the result.

    Args:
      basis: (datasets, m, k, d_a); targets: (datasets, m, d_a); mask: optional (datasets, m) bool.
      solve_one: (G (n, k), y (n,)) of one dataset's valid rows -> (alpha (k,), iterations).
      solver: this solver's name; fallback: the solver to suggest when one dataset fails.
    Returns:
      SolveResult of numpy arrays; coefficients (datasets, k) float64.
    Raises:
      SolverError naming the failing dataset.
    """
    G, y, rows = stack_rows(np.asarray(basis, np.float64), np.asarray(targets, np.float64), mask, np)
    coefficients = np.zeros((G.shape[0], G.shape[2]))
    iterations = np.zeros(G.shape[0], np.int64)
    for d in range(G.shape[0]):
        try:
            coefficients[d], iterations[d] = solve_one(G[d][rows[d]], y[d][rows[d]])
        except SolverError as err:
            raise SolverError(f"dataset {d}: {err}; try solver={fallback!r}") from None
    return host_result(G, y, rows, coefficients, iterations, solver)


def device_result(
    prediction: jax.Array, y: jax.Array, rows: jax.Array, coefficients: jax.Array, iterations: int, solver: str
) -> SolveResult:
    """Package on-device coefficients with diagnostics computed in their dtype (jit-compatible).

    Args:
      prediction: (datasets, n) G alpha; y: (datasets, n); rows: (datasets, n) bool; coefficients:
      (datasets, k); iterations: the static iteration count; solver: name.
    Returns:
      A SolveResult of jax arrays.
    """
    objective = jnp.sum(jnp.where(rows, jnp.abs(y - prediction), 0.0), axis=1)
    target_norm = jnp.sum(jnp.where(rows, jnp.abs(y), 0.0), axis=1)
    return SolveResult(
        coefficients=coefficients,
        objective=objective,
        relative_residual=relative_residual(objective, target_norm),
        iterations=jnp.full(coefficients.shape[:1], iterations, jnp.int32),
        solver=solver,
    )
