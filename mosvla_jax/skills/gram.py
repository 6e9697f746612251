"""The Gram regulariser that keeps the learned basis functions close to orthonormal."""

import jax.numpy as jnp


def gram_matrix(basis: jnp.ndarray) -> jnp.ndarray:
    """Monte-Carlo inner products <g_i, g_j> = E_s[g_i(s)^T g_j(s)] over a batch.

    Args:
      basis: (B, k, d_a) basis outputs for B samples.
    Returns:
      (k, k) Gram matrix.
    """
    return jnp.einsum("bid,bjd->ij", basis, basis) / basis.shape[0]


def gram_loss(basis: jnp.ndarray) -> jnp.ndarray:
    """sum_ij (<g_i, g_j> - delta_ij)^2 for basis outputs (B, k, d_a); returns a scalar."""
    gram = gram_matrix(basis)
    return jnp.sum((gram - jnp.eye(gram.shape[0], dtype=gram.dtype)) ** 2)
