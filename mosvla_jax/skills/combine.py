"""A policy from basis functions: pi(s) = sum_i alpha[i] * g_i(s)."""

from typing import Any

from mosvla_jax.skills.solvers.problem import array_module


def combine(coefficients: Any, basis: Any) -> Any:
    """Combine basis outputs with one scalar coefficient per basis function, shared by all action dims.

    Numpy inputs stay in numpy (evaluation and rollouts call this with ever-changing row counts, and a jax
    einsum outside jit compiles once per shape); any jax input, traced or not, gives a jax result.

    Args:
      coefficients: (..., k), broadcast against the leading axes of `basis`, e.g. (B, k) per sample or (k,).
      basis: (..., k, d_a) basis functions evaluated at each sample.
    Returns:
      Actions (..., d_a).
    """
    return array_module(coefficients, basis).einsum("...k,...kd->...d", coefficients, basis)
