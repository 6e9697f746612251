"""Fitting one context's coefficients to its samples, and how well the fit explains them.

A fit is one of FITS:
  lad:        alpha = argmin sum |y - G a| (the paper's fit);
  lad_prior:  + prior_weight * ||alpha - mean of the training table||_1 (still an LP, k extra rows);
  lad_span:   alpha restricted to the affine span of the training table's rows;
  lad_span_prior: both: alpha in the span, pulled towards the table's mean (the span's centre) with
              prior_weight, so that span directions one demonstration does not determine stay at the centre;
  lstsq:      ridge least squares (the ablation against LAD).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.skills.combine import combine
from mosvla_jax.skills.solvers import SolveResult, affine_span, solve_coefficients
from mosvla_jax.skills.solvers.regularised import check_regularisation_values
from mosvla_jax.skills.solvers.validation import check_values

FITS = ("lad", "lad_prior", "lad_span", "lad_span_prior", "lstsq")


def fit_alpha(
    basis: np.ndarray,
    targets: np.ndarray,
    mask: np.ndarray,
    fit: str,
    table: np.ndarray,
    prior_weight: float,
    solver: str,
) -> tuple[np.ndarray, float]:
    """Fit one lab's coefficients.

    Args:
      basis: (n, k, d_a) basis outputs on the calibration samples; targets: (n, d_a); mask: (n,) bool.
      fit: one of FITS; table: (D, k) the run's training coefficient table (the prior's mean and the span);
      prior_weight: the pull of "lad_prior"; solver: the LAD solver ("highs", "cvxpy", "irls").
    Returns:
      alpha (k,) float32 and the fit's relative residual sum|y - G alpha| / sum|y| on the samples (high when
      the demonstration does not lie in the learned span).
    """
    if fit not in FITS:
        raise InvalidInputError(f"unknown fit {fit!r}; choose one of {FITS}")
    args: dict[str, Any] = dict(solver="lstsq" if fit == "lstsq" else solver)
    if fit in ("lad_prior", "lad_span_prior"):
        args.update(prior=table.mean(axis=0), prior_weight=float(prior_weight))
    if fit in ("lad_span", "lad_span_prior"):
        args.update(span=affine_span(table))
    if args["solver"] in JITTED_SOLVERS:  # masked padding rows to a power of two: a few shapes, a few compiles
        basis, targets, mask = _pad_rows(basis, targets, mask)
        check_values(basis[None], targets[None], mask[None])  # what the traced solve cannot check
        check_regularisation_values(args.get("prior"), args.get("span"))
        solve = compiled_solve(args["solver"], float(args.get("prior_weight", 0.0)))
        result = solve(basis[None], targets[None], mask[None], args.get("prior"), args.get("span"))
    else:
        result = solve_coefficients(basis[None], targets[None], mask[None], **args)
    return np.asarray(result.coefficients[0], np.float32), float(result.relative_residual[0])


@functools.cache
def compiled_solve(solver: str, prior_weight: float) -> Callable[..., SolveResult]:
    """jax.jit(solve_coefficients) for a jitted solver (JITTED_SOLVERS) and prior weight: (basis, targets, mask,
    prior or None, span or None) -> SolveResult, compiled once per input shape. One compiled call instead of the
    solver's operations dispatched one by one, which cost more than the solve itself on a short demonstration."""

    def solve(basis: Any, targets: Any, mask: Any, prior: Any, span: Any) -> SolveResult:
        return solve_coefficients(
            basis, targets, mask, solver=solver, prior=prior, prior_weight=prior_weight, span=span, check=False
        )

    return jax.jit(solve)


def unexplained_share(basis: np.ndarray, targets: np.ndarray, mask: np.ndarray, alpha: np.ndarray) -> float:
    """The span diagnostic of one fit: the share of the samples' spread that alpha leaves unexplained.

    sum |y - sum_i alpha_i g_i| / sum |y - median(y)| over the valid samples, the median taken per action
    dimension: 0 for an exact fit, 1 for a fit no better than the best constant action (an L1 analogue of
    1 - R^2). Unlike the solver's relative residual (divided by sum |y|), it does not depend on where a lab's
    actions sit (an inverted gripper reports 1 where another lab reports 0) or on its gain.

    Args:
      basis: (n, k, d_a); targets: (n, d_a); mask: (n,) bool; alpha: (k,).
    Returns:
      The share (a float >= 0; above 1 when a constant would fit better); 0 when the valid targets are constant
      and fitted exactly, inf when they are constant and not.
    """
    rows = np.asarray(mask, bool)
    y = np.asarray(targets, np.float64)[rows]
    error = np.abs(y - combine(np.asarray(alpha, np.float64), np.asarray(basis, np.float64)[rows]))
    spread = np.abs(y - np.median(y, axis=0)).sum()
    if spread == 0:
        return 0.0 if error.sum() == 0 else float("inf")
    return float(error.sum() / spread)


JITTED_SOLVERS = ("lstsq", "irls")  # compiled per input shape; every demonstration has its own length


def _pad_rows(basis: np.ndarray, targets: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pad (n, k, d_a), (n, d_a), (n,) with masked rows up to the next power of two (at least 16)."""
    n = len(mask)
    padded = max(16, 1 << max(n - 1, 0).bit_length())
    extra = padded - n
    return (
        np.concatenate([basis, np.zeros((extra, *basis.shape[1:]), basis.dtype)]),
        np.concatenate([targets, np.zeros((extra, *targets.shape[1:]), targets.dtype)]),
        np.concatenate([np.asarray(mask, bool), np.zeros(extra, bool)]),
    )
