"""Where training batches and calibration buffers come from: the data pipeline, cached in memory or streamed.

config.data.source:
  "memory"  every training split is materialised from the pipeline into RAM (small data: the generated labs,
            the Bridge sample); the batch of step t is a pure function of (seed, t), so a resumed run sees
            exactly the same batches.
  "stream"  the pipeline's batches as they come (Open X-Embodiment scale): frames are mixed, shuffled, decoded
            and augmented on the fly. The stream is deterministic for a seed, so a resumed run starts it at the
            restored step (the frames before are read and shuffled again, but their images are not decoded)
            and then sees exactly the batches an uninterrupted run would.
Both give Batches, calibration buffers as (FrameSet, (indices, mask)), and the datasets' statistics (the
`TrainingData` protocol, which `train(config, data=...)` also accepts from elsewhere).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
from ml_collections import ConfigDict
from tqdm import tqdm

from mosvla_jax.data.batch import Batch
from mosvla_jax.data.frame_set import FrameSet
from mosvla_jax.data.loading import dataset_names, dataset_statistics_for, load_split, prompt_encoder
from mosvla_jax.data.mixture import MixtureSampler
from mosvla_jax.data.pipeline.config import PipelineConfig
from mosvla_jax.data.pipeline.frames import augment_images
from mosvla_jax.data.samples import calibration_buffer, calibration_indices
from mosvla_jax.errors import InvalidInputError

SOURCES = ("memory", "stream")
_AUGMENT_STREAM = 1  # keeps the augmentation seeds apart from the batch sampler's (seed, step) stream


class TrainingData(Protocol):
    """What the training loop reads. names: the D training datasets. statistics: {name: OpenVLA-format
    statistics}. frame_sets / buffers: per dataset, a FrameSet and its calibration buffer (indices (m,), mask
    (m,) bool); None for a dataset another process calibrates. batch(step): {key: (B_local, ...)} of step
    `step`: the global batch, or for a process-local source this process's rows."""

    @property
    def names(self) -> list[str]: ...

    @property
    def statistics(self) -> dict[str, Any]: ...

    @property
    def frame_sets(self) -> Sequence[FrameSet | None]: ...

    @property
    def buffers(self) -> Sequence[tuple[np.ndarray, np.ndarray] | None]: ...

    def batch(self, step: int) -> Batch: ...


class InMemoryData:
    """Training labs loaded into memory; batch(step) is a pure function of (seed, step)."""

    process_local = False  # every process computes the same global batch

    def __init__(self, config: ConfigDict, names: list[str]):
        self.names = names
        self.statistics = dataset_statistics_for(config, names)  # saved with checkpoints, normalised or not
        self.frame_sets = load_split(config, names, "train", self.statistics)
        self.sampler = MixtureSampler(
            self.frame_sets, [config.data.datasets[n].weight for n in names], config.train.batch_size, config.seed
        )
        self.buffers = [calibration_indices(f, config.calibration.buffer_size, config.seed) for f in self.frame_sets]
        self.augment = bool(config.data.augment)

    def batch(self, step: int) -> Batch:
        """The global batch of training step `step`; with config.data.augment its images get OpenVLA's
        augmentation (the stream's op), seeded by (seed, step), so a resumed run sees the same pixels."""
        batch = self.sampler.batch(step)
        if self.augment:
            seeds = np.random.default_rng([self.sampler.seed, step, _AUGMENT_STREAM]).integers(
                0, 2**62, size=(len(batch), 2)
            )
            batch = batch.replace(images=augment_images(batch.images, seeds))
        return batch


class StreamData:
    """Training batches from the streaming mixture (this process's share of the files); calibration buffers
    read once, each from its whole dataset, for the datasets this process calibrates.

    Args:
      config: the run config; names: training datasets; process_index / process_count: this process's share.
      hosted: indices of the datasets whose buffers to read (default: all with one process or on-device
        calibration, else the paper's split d % process_count == process_index); the others are None.
      start_step: the first step whose batch will be asked (a resumed run's step): the stream starts there
        without decoding the batches before it (`build_mixture(start_batch=...)`).
    """

    process_local = True  # batch(step) holds this process's rows of the global batch

    def __init__(
        self,
        config: ConfigDict,
        names: list[str],
        process_index: int = 0,
        process_count: int = 1,
        hosted: list[int] | None = None,
        start_step: int = 0,
    ):
        from mosvla_jax.data.pipeline.batches import BatchIterator, build_mixture
        from mosvla_jax.training.distributed import hosted_datasets

        self.names = names
        pipeline = PipelineConfig.from_config(config, names, process_index, process_count)
        self.mixture = build_mixture(pipeline, start_batch=start_step)
        self.statistics = self.mixture.statistics
        encoder = prompt_encoder(config)
        self.iterator = BatchIterator(self.mixture, encoder)
        statistics = self.mixture.statistics if config.data.normalize_actions else {}
        if hosted is None:
            everywhere = process_count == 1 or config.calibration.on_device
            hosted = (
                list(range(len(names))) if everywhere else hosted_datasets(len(names), process_index, process_count)
            )
        self.frame_sets: list[FrameSet | None] = [None] * len(names)
        self.buffers: list[tuple[np.ndarray, np.ndarray] | None] = [None] * len(names)
        for d in hosted:  # a buffer samples its whole dataset, whichever process reads it
            self.frame_sets[d], self.buffers[d] = calibration_buffer(
                pipeline.single(names[d]),
                names[d],
                config.calibration.buffer_size,
                config.seed,
                encoder,
                statistics.get(names[d]),
            )
        self._next_step = start_step

    def batch(self, step: int) -> Batch:
        """The batch of training step `step` (this process's part); steps must be asked in order from
        `start_step` on (a later step than the next is reached by reading the batches in between)."""
        if step < self._next_step:
            raise ValueError(f"the data stream is at step {self._next_step}; it cannot go back to {step}")
        if step > self._next_step:
            for _ in tqdm(range(step - self._next_step), desc="replaying the data stream", unit="batch"):
                next(self.iterator)
        self._next_step = step + 1
        return next(self.iterator).replace(proprio=None)  # no model reads proprio yet


def make_training_data(
    config: ConfigDict, process_index: int = 0, process_count: int = 1, start_step: int = 0
) -> InMemoryData | StreamData:
    """The training data of a run, from `config.data.source` ("memory" or "stream"), whose first batch asked
    will be that of `start_step` (a resumed run's step; the memory source can start anywhere)."""
    source = config.data.source
    if source not in SOURCES:
        raise InvalidInputError(f"config.data.source={source!r}; use one of {SOURCES}")
    names = dataset_names(config.data, held_out=False)
    if source == "memory":
        return InMemoryData(config, names)
    return StreamData(config, names, process_index, process_count, start_step=start_step)
