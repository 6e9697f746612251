"""The MoS-VLA basis head: an MLP-ResNet from the flattened action hidden states to k basis actions, Flax NNX.

Layer names follow OpenVLA-OFT's `MLPResNet` (layer_norm1, fc1, blocks, layer_norm2, fc2).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from mosvla_jax.models.llama import compute_dtype
from mosvla_jax.models.vit import LayerNorm32


class ResidualBlock(nnx.Module):
    """Pre-LN residual block: x + relu(fc(norm(x))); takes and returns (..., dim)."""

    def __init__(self, dim: int, *, dtype: Any, rngs: nnx.Rngs):
        self.norm = LayerNorm32(dim, epsilon=1e-5, rngs=rngs)
        self.fc = nnx.Linear(dim, dim, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        """Apply the block to x (..., dim) -> (..., dim)."""
        return x + jax.nn.relu(self.fc(self.norm(x)))


class BasisHead(nnx.Module):
    """MLP-ResNet mapping features (B, in_dim) to basis functions (B, num_basis, action_dim).

    LayerNorm, Linear -> hidden, ReLU; `num_blocks` pre-LN residual blocks; LayerNorm, Linear ->
    num_basis * action_dim, reshaped so that row i is basis function g_i(s), a full action.

    Args:
      in_dim: input feature width (d_a * llm width: the flattened placeholder hidden states).
      cfg: `config.model.head` (num_basis, hidden, num_blocks).
      action_dim: d_a.
      dtype: compute dtype name; parameters are float32 and the output is float32.
    """

    def __init__(self, in_dim: int, cfg: Any, action_dim: int, *, dtype: str = "float32", rngs: nnx.Rngs):
        if cfg.num_basis < 1 or cfg.num_blocks < 0:
            raise ValueError(
                f"config.model.head needs num_basis >= 1 and num_blocks >= 0, got {cfg.num_basis} and {cfg.num_blocks}"
            )
        dt = compute_dtype(dtype)
        self.num_basis, self.action_dim = int(cfg.num_basis), int(action_dim)
        self.layer_norm1 = LayerNorm32(in_dim, epsilon=1e-5, rngs=rngs)
        self.fc1 = nnx.Linear(in_dim, cfg.hidden, dtype=dt, param_dtype=jnp.float32, rngs=rngs)
        self.blocks = nnx.List([ResidualBlock(cfg.hidden, dtype=dt, rngs=rngs) for _ in range(cfg.num_blocks)])
        self.layer_norm2 = LayerNorm32(cfg.hidden, epsilon=1e-5, rngs=rngs)
        self.fc2 = nnx.Linear(
            cfg.hidden, self.num_basis * self.action_dim, dtype=dt, param_dtype=jnp.float32, rngs=rngs
        )

    def __call__(self, x: jax.Array) -> jax.Array:
        """Map features (B, in_dim) -> basis (B, num_basis, action_dim), float32."""
        x = jax.nn.relu(self.fc1(self.layer_norm1(x)))
        for block in self.blocks:
            x = block(x)
        out = self.fc2(self.layer_norm2(x)).astype(jnp.float32)
        return out.reshape((*x.shape[:-1], self.num_basis, self.action_dim))
