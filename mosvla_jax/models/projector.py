"""OpenVLA's fused-backbone projector: a 3-layer GELU MLP from patch features to the LLM width, Flax NNX.

Names match OpenVLA's `projector.fc1/fc2/fc3` (Flax kernels are the transposed torch weights).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from mosvla_jax.models.llama import compute_dtype


class Projector(nnx.Module):
    """fc1 (in_dim -> hidden), GELU, fc2 (hidden -> out_dim), GELU, fc3 (out_dim -> out_dim); exact GELU.

    Args:
      in_dim: fused vision feature width (sum of the featurizer widths).
      hidden: `config.model.projector_hidden` (4 * in_dim in OpenVLA).
      out_dim: LLM width.
      dtype: compute dtype name; parameters are float32.
    """

    def __init__(self, in_dim: int, hidden: int, out_dim: int, *, dtype: str = "float32", rngs: nnx.Rngs):
        kw = dict(dtype=compute_dtype(dtype), param_dtype=jnp.float32, rngs=rngs)
        self.fc1 = nnx.Linear(in_dim, hidden, **kw)
        self.fc2 = nnx.Linear(hidden, out_dim, **kw)
        self.fc3 = nnx.Linear(out_dim, out_dim, **kw)

    def __call__(self, x: jax.Array) -> jax.Array:
        """Project features (..., in_dim) -> (..., out_dim)."""
        x = jax.nn.gelu(self.fc1(x), approximate=False)
        x = jax.nn.gelu(self.fc2(x), approximate=False)
        return self.fc3(x)
