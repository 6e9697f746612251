"""Ridge least squares, the original function-encoder coefficient rule, kept for ablations.

As in the FunctionEncoder library, the Gram matrix and the right-hand side are Monte-Carlo inner products
(means over samples, sums over action dims), and the ridge is added to that mean Gram.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.skills.solvers.problem import stack_rows
from mosvla_jax.skills.solvers.result import SolveResult, device_result

DEFAULT_RIDGE = 1e-3  # the FunctionEncoder library's default for least squares

_HIGHEST = jax.lax.Precision.HIGHEST


@partial(jax.jit, static_argnames=("ridge",))
def _lstsq(basis: jax.Array, targets: jax.Array, mask: jax.Array, ridge: float) -> SolveResult:
    dtype = jnp.result_type(basis.dtype, targets.dtype, jnp.float32)
    G, y, rows = stack_rows(basis.astype(dtype), targets.astype(dtype), mask, jnp)
    G = jnp.where(rows[..., None], G, 0.0)
    y = jnp.where(rows, y, 0.0)
    samples = jnp.maximum(jnp.sum(mask, axis=1), 1).astype(dtype)[:, None, None]
    gram = jnp.einsum("dnk,dnl->dkl", G, G, precision=_HIGHEST) / samples
    rhs = jnp.einsum("dnk,dn->dk", G, y, precision=_HIGHEST)[..., None] / samples
    k = G.shape[-1]
    if ridge > 0:
        coefficients = jnp.linalg.solve(gram + ridge * jnp.eye(k, dtype=dtype), rhs)[..., 0]
    else:  # minimum-norm solution, defined for rank-deficient bases too
        coefficients = (jnp.linalg.pinv(gram, hermitian=True) @ rhs)[..., 0]
    prediction = jnp.einsum("dnk,dk->dn", G, coefficients, precision=_HIGHEST)
    return device_result(prediction, y, rows, coefficients, 1, "lstsq")


def solve_lstsq(
    basis: jax.Array, targets: jax.Array, mask: jax.Array | None = None, ridge: float = DEFAULT_RIDGE
) -> SolveResult:
    """Ridge least-squares coefficients (G^T G / m + ridge I)^-1 G^T y / m, m = valid samples; jit-compatible.

    Args:
      basis: (datasets, m, k, d_a); targets: (datasets, m, d_a); mask: optional (datasets, m) bool.
      ridge: >= 0, added to the mean Gram; 0 gives the minimum-norm least-squares solution.
    Returns:
      SolveResult of jax arrays in the inputs' float dtype (at least float32); coefficients (datasets, k).
    """
    if not ridge >= 0:
        raise InvalidInputError(f"ridge must be >= 0; got {ridge}")
    if mask is None:
        mask = jnp.ones(basis.shape[:2], bool)
    return _lstsq(jnp.asarray(basis), jnp.asarray(targets), jnp.asarray(mask) != 0, float(ridge))
