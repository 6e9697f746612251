"""Random inputs with the structure of the real training batches, for timing models without a dataset."""

from __future__ import annotations

import numpy as np
from ml_collections import ConfigDict

from mosvla_jax.data.batch import Batch


def random_batch(config: ConfigDict, batch_size: int, num_datasets: int, seed: int = 0) -> Batch:
    """A model Batch of random values: images (B, S, S, 3) uint8 with S = config.model.image_size, tokens
    (B, L) int32 (bos = 1 first, random ids, zero padding), token_mask (B, L) bool (random lengths 4 .. L),
    actions (B, d_a) float32, dataset_id (B,) int32 in [0, num_datasets), with L = config.data.max_prompt_tokens.
    """
    rng = np.random.default_rng(seed)
    S, L, B = config.model.image_size, config.data.max_prompt_tokens, batch_size
    lengths = rng.integers(min(4, L), L + 1, size=B)
    token_mask = np.arange(L)[None, :] < lengths[:, None]
    tokens = rng.integers(4, config.data.tokenizer_vocab_size, size=(B, L)).astype(np.int32)
    tokens[:, 0] = 1
    tokens[~token_mask] = 0
    return Batch(
        images=rng.integers(0, 256, size=(B, S, S, 3), dtype=np.uint8),
        tokens=tokens,
        token_mask=token_mask,
        actions=rng.normal(size=(B, config.model.action_dim)).astype(np.float32),
        dataset_id=rng.integers(0, num_datasets, size=B).astype(np.int32),
    )


def random_coefficients(num_datasets: int, num_basis: int, seed: int = 0) -> np.ndarray:
    """A random coefficient table (num_datasets, num_basis) of N(0, 1) float32 values."""
    return np.random.default_rng(seed).normal(size=(num_datasets, num_basis)).astype(np.float32)
