"""Regularised L1 fits for every solver: an L1 pull towards a prior, and a restriction to an affine span.

Both options rewrite the problem and leave the solvers untouched:
  * prior: min_a sum_rows |y - G a| + w sum_i |a_i - prior_i| is still an L1 fit, over k extra rows w e_i
    with targets w prior_i. They are appended as ceil(k / d_a) extra samples per dataset (rows past k in the
    last one are zero and cost nothing).
  * span: a = mean + directions @ b, so the fit for b has basis G @ directions and targets y - G @ mean.
The prior rows are added first, so with a span the penalty still measures a - prior (not b).
"""

from __future__ import annotations

from collections.abc import Callable
from types import ModuleType
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.skills.solvers.problem import stack_rows
from mosvla_jax.skills.solvers.result import SolveResult, device_result, host_result
from mosvla_jax.skills.solvers.validation import is_traced

# (basis, targets, mask, warm_start) -> SolveResult of the rewritten problem
Solve = Callable[[Any, Any, Any, Any], SolveResult]

_HIGHEST = jax.lax.Precision.HIGHEST


def _einsum(xp: ModuleType, spec: str, *operands: Any) -> Any:
    return xp.einsum(spec, *operands, precision=_HIGHEST) if xp is jnp else xp.einsum(spec, *operands)


def _is_real(array: Any) -> bool:
    dtype = np.dtype(array.dtype)
    return bool(np.issubdtype(dtype, np.floating) or np.issubdtype(dtype, np.integer))


def _check_per_dataset(name: str, array: Any, datasets: int, k: int, hint: str) -> None:
    if not hasattr(array, "shape") or tuple(array.shape) not in ((datasets, k), (k,)) or not _is_real(array):
        got = f"shape {tuple(array.shape)}, dtype {array.dtype}" if hasattr(array, "shape") else type(array).__name__
        raise InvalidInputError(
            f"{name} must be a real array of shape (datasets, k) = {(datasets, k)} or (k,) = ({k},), {hint}; got {got}"
        )


def check_regularisation_shapes(
    basis_shape: tuple[int, ...], prior: Any, prior_weight: Any, span: Any
) -> tuple[float, tuple[Any, Any] | None]:
    """Raise InvalidInputError unless prior, prior_weight and span fit a basis of shape basis_shape.

    Args:
      basis_shape: (datasets, m, k, d_a), already checked.
      prior: None or (datasets, k) / (k,); prior_weight: a concrete number >= 0; span: None or a pair
        (mean (datasets, k) / (k,), directions (k, r)).
    Returns:
      (prior_weight as a float, span as a tuple or None).
    """
    datasets, _, k, _ = basis_shape
    if is_traced(prior_weight):
        raise InvalidInputError(
            "prior_weight must be a concrete number, not a traced value; under jax.jit pass "
            "it as a static argument (e.g. with functools.partial)"
        )
    if np.ndim(prior_weight) != 0 or not _is_real(np.asarray(prior_weight)):
        raise InvalidInputError(f"prior_weight must be one real number >= 0 (0 = plain fit); got {prior_weight!r}")
    weight = float(prior_weight)
    if not (np.isfinite(weight) and weight >= 0):
        raise InvalidInputError(f"prior_weight must be a finite number >= 0 (0 = plain fit); got {weight}")
    if prior is not None:
        _check_per_dataset("prior", prior, datasets, k, "the coefficients to pull towards")
    elif weight > 0:
        raise InvalidInputError(
            f"prior_weight = {weight} needs a prior: pass prior=(datasets, k) or (k,) "
            "coefficients to pull towards, or prior_weight=0"
        )
    if span is None:
        return weight, None
    if not isinstance(span, tuple | list) or len(span) != 2:
        raise InvalidInputError(
            "span must be a pair (mean, directions) with mean (datasets, k) or (k,) and "
            f"directions (k, r), e.g. affine_span(table); got {type(span).__name__}"
        )
    mean, directions = span
    _check_per_dataset("span mean", mean, datasets, k, "the point alpha = mean + directions @ b starts from")
    if not hasattr(directions, "shape") or directions.ndim != 2 or directions.shape[0] != k or not _is_real(directions):
        got = tuple(directions.shape) if hasattr(directions, "shape") else type(directions).__name__
        raise InvalidInputError(
            f"span directions must be a real array of shape (k, r) = ({k}, r), one column "
            f"per direction, e.g. from affine_span(table); got {got}"
        )
    return weight, (mean, directions)


def check_regularisation_values(prior: Any, span: tuple[Any, Any] | None) -> None:
    """Raise InvalidInputError for NaN/inf in prior or span; the arrays must be concrete, shapes checked."""
    named = [("prior", prior)] + ([] if span is None else [("span mean", span[0]), ("span directions", span[1])])
    for name, array in named:
        if array is not None and not np.all(np.isfinite(np.asarray(array))):
            raise InvalidInputError(f"{name} contains NaN or inf; pass finite values")


def add_prior_rows(
    basis: Any, targets: Any, mask: Any, prior: Any, weight: float, xp: ModuleType
) -> tuple[Any, Any, Any]:
    """Append the penalty rows weight * e_i (targets weight * prior_i) as p = ceil(k / d_a) valid samples.

    Args:
      basis: (datasets, m, k, d_a) float; targets: (datasets, m, d_a); mask: (datasets, m) bool or None;
      prior: (datasets, k) or (k,); weight: >= 0; xp: numpy or jax.numpy.
    Returns:
      basis (datasets, m + p, k, d_a), targets (datasets, m + p, d_a), mask (datasets, m + p) or None.
    """
    datasets, _, k, d_a = basis.shape
    p = -(-k // d_a)
    # Stacked row s * d_a + j of the new samples is penalty row i = s * d_a + j (zero for i >= k).
    rows = weight * xp.eye(p * d_a, k, dtype=basis.dtype).reshape(p, d_a, k).swapaxes(1, 2)
    prior = xp.broadcast_to(xp.asarray(prior, basis.dtype), (datasets, k))
    prior_targets = weight * xp.pad(prior, ((0, 0), (0, p * d_a - k))).reshape(datasets, p, d_a)
    basis = xp.concatenate([basis, xp.broadcast_to(rows, (datasets, p, k, d_a))], axis=1)
    targets = xp.concatenate([targets, prior_targets.astype(targets.dtype)], axis=1)
    if mask is not None:
        mask = xp.concatenate([xp.asarray(mask) != 0, xp.ones((datasets, p), bool)], axis=1)
    return basis, targets, mask


def restrict_to_span(
    basis: Any, targets: Any, warm_start: Any, mean: Any, directions: Any, xp: ModuleType
) -> tuple[Any, Any, Any]:
    """The fit for b in alpha = mean + directions @ b.

    Args:
      basis: (datasets, m, k, d_a); targets: (datasets, m, d_a); warm_start: (datasets, k) or None;
      mean: (datasets, k); directions: (k, r); xp: numpy or jax.numpy.
    Returns:
      basis (datasets, m, r, d_a), targets (datasets, m, d_a) and warm_start (datasets, r) or None (the
      least-squares b of the warm start).
    """
    new_basis = _einsum(xp, "dmkj,kr->dmrj", basis, directions)
    new_targets = targets - _einsum(xp, "dmkj,dk->dmj", basis, mean)
    if warm_start is not None:
        warm_start = (xp.asarray(warm_start, mean.dtype) - mean) @ xp.linalg.pinv(directions).T
    return new_basis, new_targets, warm_start


def _data_result(
    coefficients: Any, basis: Any, targets: Any, mask: Any, solved: SolveResult, xp: ModuleType
) -> SolveResult:
    """Diagnostics of coefficients (datasets, k) over the data rows only; NaN where the solver reported NaN."""
    if xp is np:
        G, y, rows = stack_rows(basis, targets, mask, np)
        result = host_result(G, y, rows, coefficients, solved.iterations, solved.solver)
    else:
        G, y, rows = stack_rows(basis, targets, mask, jnp)
        prediction = jnp.einsum("dnk,dk->dn", jnp.where(rows[..., None], G, 0.0), coefficients, precision=_HIGHEST)
        result = device_result(prediction, y, rows, coefficients, 1, solved.solver)
    flag = xp.where(xp.isfinite(solved.objective), 0.0, xp.nan).astype(result.objective.dtype)
    return SolveResult(
        coefficients=result.coefficients,
        objective=result.objective + flag,
        relative_residual=result.relative_residual + flag,
        iterations=solved.iterations,
        solver=solved.solver,
    )


def solve_regularised(
    solve: Solve,
    solver: str,
    basis: Any,
    targets: Any,
    mask: Any,
    warm_start: Any,
    prior: Any,
    weight: float,
    span: tuple[Any, Any] | None,
    xp: ModuleType,
) -> SolveResult:
    """Rewrite the problem for prior and span, solve it, and report alpha with data-row diagnostics.

    Args:
      solve: runs the chosen solver on (basis, targets, mask, warm_start) of the rewritten problem.
      solver: its name (reported when the span has no directions and nothing is solved).
      basis: (datasets, m, k, d_a); targets: (datasets, m, d_a); mask: (datasets, m) or None;
      warm_start: (datasets, k) or None; prior: (datasets, k) / (k,) or None; weight: >= 0 (0 = no prior
      rows); span: None or (mean (datasets, k) / (k,), directions (k, r)), shapes already checked;
      xp: numpy (host solvers, float64) or jax.numpy (device solvers, at least float32).
    Returns:
      SolveResult with coefficients (datasets, k); objective and relative_residual count the data rows only.
    """
    if xp is np:
        dtype = np.float64
        basis, targets = np.asarray(basis, dtype), np.asarray(targets, dtype)
    else:
        basis, targets = jnp.asarray(basis), jnp.asarray(targets)
        dtype = jnp.result_type(basis.dtype, targets.dtype, jnp.float32)
        basis, targets = basis.astype(dtype), targets.astype(dtype)
    if mask is not None:
        mask = xp.asarray(mask) != 0
    fit_basis, fit_targets, fit_mask, fit_start = basis, targets, mask, warm_start
    if weight > 0:
        fit_basis, fit_targets, fit_mask = add_prior_rows(basis, targets, mask, prior, weight, xp)
    if span is None:
        solved = solve(fit_basis, fit_targets, fit_mask, fit_start)
        coefficients = xp.asarray(solved.coefficients, dtype)
    else:
        datasets, k = basis.shape[0], basis.shape[2]
        mean = xp.broadcast_to(xp.asarray(span[0], dtype), (datasets, k))
        directions = xp.asarray(span[1], dtype)
        if directions.shape[1] == 0:  # a single point: nothing to fit
            solved = SolveResult(
                coefficients=mean,
                objective=xp.zeros(datasets, dtype),
                relative_residual=xp.zeros(datasets, dtype),
                iterations=xp.zeros(datasets, np.int32),
                solver=solver,
            )
            coefficients = mean
        else:
            fit_basis, fit_targets, fit_start = restrict_to_span(
                fit_basis, fit_targets, fit_start, mean, directions, xp
            )
            solved = solve(fit_basis, fit_targets, fit_mask, fit_start)
            coefficients = mean + _einsum(xp, "dr,kr->dk", xp.asarray(solved.coefficients, dtype), directions)
    return _data_result(coefficients, basis, targets, mask, solved, xp)


def affine_span(table: Any, rank: int | None = None, tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """The affine hull of a coefficient table's rows, for solve_coefficients(..., span=affine_span(table)).

    Args:
      table: (D, k) rows of coefficients, e.g. one fitted alpha per training task; numpy or concrete jax.
      rank: optional cap on the number of directions r.
      tol: singular values of the centred rows above tol * the largest are kept.
    Returns:
      (mean (k,), directions (k, r)) float64 numpy: the rows' mean and an orthonormal basis of the centred
      rows' span from their SVD, r <= min(D - 1, k, rank); r = 0 when the rows are all equal.
    """
    if is_traced(table):
        raise InvalidInputError(
            "affine_span needs a concrete table (its rank decides the output shape); call it outside jax.jit"
        )
    if not hasattr(table, "shape") or table.ndim != 2 or min(table.shape) == 0 or not _is_real(table):
        got = tuple(table.shape) if hasattr(table, "shape") else type(table).__name__
        raise InvalidInputError(
            f"affine_span's table must be a real array of shape (D, k), D, k >= 1, one row "
            f"of coefficients per task; got {got}"
        )
    if rank is not None and not (isinstance(rank, int | np.integer) and rank >= 0):
        raise InvalidInputError(f"affine_span's rank must be None or an int >= 0; got {rank!r}")
    if not (np.isfinite(tol) and tol >= 0):
        raise InvalidInputError(f"affine_span's tol must be a finite number >= 0; got {tol}")
    table = np.asarray(table, np.float64)
    if not np.all(np.isfinite(table)):
        raise InvalidInputError("affine_span's table contains NaN or inf; pass finite coefficients")
    mean = table.mean(axis=0)
    _, singular, vt = np.linalg.svd(table - mean, full_matrices=False)
    r = int(np.sum(singular > tol * singular[0])) if singular[0] > 0 else 0
    r = min(r, table.shape[0] - 1, table.shape[1] if rank is None else rank)
    return mean, vt[:r].T.copy()
