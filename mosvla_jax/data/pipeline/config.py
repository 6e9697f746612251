"""What the data pipeline reads from a run's `config.data`: one `PipelineConfig`, built in one place."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from ml_collections import ConfigDict

from mosvla_jax.errors import InvalidInputError


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """The pipeline's settings.

    data_dir: TFDS data_dir. datasets: (name, weight) pairs. image_size: model resolution. batch_size: batch
    per process. shuffle_buffer: frames in the shuffle buffer. augment: OpenVLA's image augmentation.
    on_bad_data: "error" | "skip". seed: file order, mixture sampling, shuffling and augmentation.
    process_index / process_count: this process's share of the files. num_parallel_reads: files read at once.
    statistics_cache: folder for cached statistics; "" = next to each dataset (or the user cache if read-only).
    """

    data_dir: str
    datasets: tuple[tuple[str, float], ...]
    image_size: int
    batch_size: int
    shuffle_buffer: int = 10_000
    augment: bool = False
    on_bad_data: str = "error"
    seed: int = 0
    process_index: int = 0
    process_count: int = 1
    num_parallel_reads: int = 4
    statistics_cache: str = ""

    @classmethod
    def from_config(
        cls, config: ConfigDict, names: Sequence[str], process_index: int = 0, process_count: int = 1
    ) -> PipelineConfig:
        """The pipeline over datasets `names` of a run config (`config.data`, `config.model.image_size`,
        `config.seed`); the batch per process is config.train.batch_size / process_count, and a dataset's
        weight is its `config.data.datasets[name].weight` (0 for a name the config does not list)."""
        data = config.data
        if config.train.batch_size % process_count:
            raise InvalidInputError(
                f"config.train.batch_size={config.train.batch_size} does not split over {process_count} processes"
            )
        weights = {name: float(entry.weight) for name, entry in data.datasets.items()}
        return cls(
            data_dir=str(data.data_dir),
            datasets=tuple((name, weights.get(name, 0.0)) for name in names),
            image_size=int(config.model.image_size),
            batch_size=config.train.batch_size // process_count,
            shuffle_buffer=int(data.shuffle_buffer),
            augment=bool(data.augment),
            on_bad_data=str(data.on_bad_data),
            seed=int(config.seed),
            process_index=process_index,
            process_count=process_count,
            num_parallel_reads=int(data.num_parallel_reads),
            statistics_cache=str(data.statistics_cache),
        )

    def single(self, name: str) -> PipelineConfig:
        """The same settings over dataset `name` alone, read whole by one process (statistics, calibration
        samples, the in-memory cache)."""
        return dataclasses.replace(self, datasets=((name, 1.0),), process_index=0, process_count=1)
