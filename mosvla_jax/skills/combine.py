"""A policy from basis functions: pi(s) = sum_i alpha[i] * g_i(s)."""

import jax.numpy as jnp


def combine(coefficients: jnp.ndarray, basis: jnp.ndarray) -> jnp.ndarray:
    """Combine basis outputs with one scalar coefficient per basis function, shared by all action dims.

    Args:
      coefficients: (..., k), broadcast against the leading axes of `basis`, e.g. (B, k) per sample or (k,).
      basis: (..., k, d_a) basis functions evaluated at each sample.
    Returns:
      Actions (..., d_a).
    """
    return jnp.einsum("...k,...kd->...d", coefficients, basis)
