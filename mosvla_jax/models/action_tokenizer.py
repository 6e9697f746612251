"""OpenVLA's action tokenizer: each normalised action dimension becomes one of the last 256 token ids.

Facts (OpenVLA `prismatic/vla/action_tokenizer.py`):

- bins = linspace(min_action, max_action, n_bins) with n_bins = 256; bin_centers = midpoints of consecutive
  bins (255 of them);
- encode: a is clipped to [min_action, max_action], then id = vocab_size - digitize(a, bins) (numpy semantics:
  digitize(a) = i with bins[i-1] <= a < bins[i], so -1 -> 1 and 1 -> 256); ids lie in
  [vocab_size - n_bins, vocab_size - 1];
- decode: d = clip(vocab_size - id - 1, 0, n_bins - 2); action = bin_centers[d].

`vocab_size` is the *tokenizer's* vocabulary (32000 for OpenVLA's Llama-2 tokenizer), not the embedding table,
which OpenVLA pads to a multiple of 64 (32064): action ids are the last 256 ids of the tokenizer vocabulary.

Decoded actions are in the normalised space [-1, 1]. OpenVLA then undoes its BOUNDS_Q99 normalisation
(a = 0.5 (a + 1) (q99 - q01) + q01 on masked dims); that inverse lives with the statistics, in
`mosvla_jax.data.pipeline.statistics.unnormalize_bounds_q99`, and is left to the caller (models/ does not import data/).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class ActionTokenizer:
    """OpenVLA's uniform-bin action tokenizer (hashable, so it can be a static argument of `jax.jit`).

    Args:
      vocab_size: the tokenizer's vocabulary size (32000 for OpenVLA); action ids are the last `n_bins` ids.
      n_bins: number of bin edges (256).
      min_action, max_action: the clipping range of normalised actions.
    """

    vocab_size: int
    n_bins: int = 256
    min_action: float = -1.0
    max_action: float = 1.0

    def __post_init__(self):
        if self.n_bins < 2 or self.vocab_size < self.n_bins:
            raise ValueError(
                f"ActionTokenizer needs 2 <= n_bins <= vocab_size, got n_bins={self.n_bins}, "
                f"vocab_size={self.vocab_size}"
            )
        if not self.min_action < self.max_action:
            raise ValueError(f"ActionTokenizer needs min_action < max_action, got {self.min_action}, {self.max_action}")

    @property
    def bins(self) -> np.ndarray:
        """Bin edges (n_bins,) float64: linspace(min_action, max_action, n_bins)."""
        return np.linspace(self.min_action, self.max_action, self.n_bins)

    @property
    def bin_centers(self) -> np.ndarray:
        """Midpoints of consecutive bin edges, (n_bins - 1,) float64."""
        bins = self.bins
        return (bins[:-1] + bins[1:]) / 2.0

    @property
    def first_action_id(self) -> int:
        """Smallest action token id, vocab_size - n_bins (the encoding of max_action)."""
        return self.vocab_size - self.n_bins

    def encode(self, actions: np.ndarray | jax.Array) -> np.ndarray | jax.Array:
        """Token ids of actions (..., d) float -> (..., d) int32.

        A numpy input is binned in float64 with `np.digitize` (as OpenVLA does) and gives a numpy array; a jax
        input (also under jit) is binned with `jnp.digitize` against float32 edges and gives a jax array.
        """
        if not isinstance(actions, jax.Array):  # tracers are jax.Arrays too
            a = np.clip(np.asarray(actions, np.float64), self.min_action, self.max_action)
            return (self.vocab_size - np.digitize(a, self.bins)).astype(np.int32)
        a = jnp.clip(jnp.asarray(actions, jnp.float32), self.min_action, self.max_action)
        bins = jnp.asarray(self.bins, jnp.float32)
        return (self.vocab_size - jnp.digitize(a, bins)).astype(jnp.int32)

    def decode(self, ids: np.ndarray | jax.Array) -> jax.Array:
        """Actions of token ids (..., d) int -> (..., d) float32 bin centres in [min_action, max_action].

        Ids outside the action range are clipped to the nearest end bin, as OpenVLA does. Uses jnp (jit-able).
        """
        d = self.vocab_size - jnp.asarray(ids, jnp.int32)
        d = jnp.clip(d - 1, 0, self.n_bins - 2)
        return jnp.asarray(self.bin_centers, jnp.float32)[d]
