"""Weighted mixture of datasets, sampled per frame as OpenVLA does (weight x size, normalised)."""

from __future__ import annotations

import numpy as np

from mosvla_jax.data.batch import Batch
from mosvla_jax.data.frame_set import FrameSet
from mosvla_jax.data.oxe.mixtures import mixture_probabilities as named_probabilities


def mixture_probabilities(sizes: list[int], weights: list[float]) -> np.ndarray:
    """p_i = w_i * n_i / sum_j w_j * n_j for dataset sizes n (transitions) and weights w, by position.
    Returns (D,). (The by-name form with OpenVLA's rules is mosvla_jax.data.oxe.mixtures.)"""
    names = [str(i) for i in range(len(sizes))]
    by_name = named_probabilities(list(zip(names, weights, strict=True)), dict(zip(names, sizes, strict=True)))
    return np.asarray([by_name[n] for n in names])


class MixtureSampler:
    """Draws training batches from several FrameSets.

    The batch of step t is a pure function of (seed, t), so the iterator position is just the step number
    and a restored run sees exactly the batches an uninterrupted one would.
    """

    def __init__(self, frame_sets: list[FrameSet], weights: list[float], batch_size: int, seed: int):
        self.frame_sets = frame_sets
        self.probabilities = mixture_probabilities([len(f) for f in frame_sets], weights)
        self.batch_size = batch_size
        self.seed = seed

    def batch(self, step: int) -> Batch:
        """The batch of training step `step`; its dataset_id indexes frame_sets."""
        rng = np.random.default_rng([self.seed, step])
        dataset_ids = rng.choice(len(self.frame_sets), size=self.batch_size, p=self.probabilities)
        parts = []
        for d in np.unique(dataset_ids):
            count = int((dataset_ids == d).sum())
            indices = rng.integers(len(self.frame_sets[d]), size=count)
            parts.append(self.frame_sets[d].batch(indices, int(d)))
        order = rng.permutation(self.batch_size)
        return Batch.concatenate(parts).take(order)
