"""The mixture as a stream of model batches, and the host-side iterator that tokenises prompts.

Each batch is a `mosvla_jax.data.batch.Batch` (with proprio), the type every other source yields too, so the
train step cannot tell the sources apart.
"""

from __future__ import annotations

import dataclasses
from typing import Any, cast

import numpy as np

from mosvla_jax.data.batch import Batch
from mosvla_jax.data.damaged_files import data_loss_error
from mosvla_jax.data.oxe.mixtures import mixture_probabilities, unique_entries
from mosvla_jax.data.pipeline.config import PipelineConfig
from mosvla_jax.data.pipeline.frames import dataset_frames, decode_frames
from mosvla_jax.data.pipeline.trajectories import dataset_statistics, declared_image_size
from mosvla_jax.data.pipeline.validate import SkipCounter, pipeline_error
from mosvla_jax.data.prompts import PromptEncoder
from mosvla_jax.data.rlds import check_datasets
from mosvla_jax.data.tf_setup import tf
from mosvla_jax.errors import InvalidInputError

RAM_BUDGET_BYTES = 1 << 30  # tf.data autotuning memory budget, as OpenVLA sets


@dataclasses.dataclass
class Mixture:
    """A built mixture: the tf.data batches and what went into them.

    names: dataset names (index = dataset_id). probabilities: sampling probability per dataset. statistics:
    {name: statistics} (save these with checkpoints: actions are normalised with them). skips: bad-data counts.
    """

    dataset: tf.data.Dataset
    names: list[str]
    probabilities: np.ndarray
    statistics: dict[str, dict[str, Any]]
    skips: SkipCounter
    data_dir: str = ""  # where the datasets' files are (named in a damaged-file error)


def build_mixture(
    cfg: PipelineConfig,
    *,
    split: str = "train",
    progress: bool = True,
    specs: dict[str, Any] | None = None,
    start_batch: int = 0,
) -> Mixture:
    """Build the weighted per-frame mixture of `cfg.datasets` as a tf.data dataset of batches.

    `split` "train" repeats every dataset forever, shuffles and (if cfg.augment) augments; "val" reads each
    dataset once, in order, without augmentation. `specs` overrides the registry per dataset name.
    `start_batch` (train only) starts the stream at that batch, exactly where an uninterrupted stream would be
    (a resumed run). With on_bad_data="error" no frame is dropped after sampling, so the skipped frames are
    dropped before their images are decoded (and the augmentation seeds advanced to match), which is much cheaper
    than reading the batches; with "skip" a dropped image changes the count, so whole batches are skipped.
    """
    if not cfg.datasets:
        raise InvalidInputError("the mixture names no dataset; set config.data.mixture")
    counter = SkipCounter()
    cfg = dataclasses.replace(cfg, datasets=tuple(unique_entries(cfg.datasets)))  # first of duplicates kept
    names = [name for name, _ in cfg.datasets]
    specs = specs or {}
    check_datasets(cfg.data_dir, names)
    statistics = {n: dataset_statistics(cfg, n, counter=counter, spec=specs.get(n), progress=progress) for n in names}
    by_name = mixture_probabilities(cfg.datasets, {n: statistics[n]["num_transitions"] for n in names})
    probabilities = np.asarray([by_name[n] for n in names])
    train = split == "train"
    per_dataset = pad_proprio(
        [
            dataset_frames(cfg, n, i, split, statistics[n], counter, spec=specs.get(n), shuffle_files=train)
            for i, n in enumerate(names)
        ]
    )
    if train:
        per_dataset = [d.repeat() for d in per_dataset]
        frames = tf.data.Dataset.sample_from_datasets(
            per_dataset, weights=probabilities.tolist(), seed=cfg.seed, stop_on_empty_dataset=False
        )
        frames = frames.shuffle(cfg.shuffle_buffer, seed=cfg.seed)
    else:
        frames = per_dataset[0]
        for d in per_dataset[1:]:
            frames = frames.concatenate(d)
    if start_batch < 0 or (start_batch and not train):
        raise ValueError(f"start_batch={start_batch}: only the train stream starts later, at a batch >= 0")
    skip_frames = start_batch * cfg.batch_size if cfg.on_bad_data == "error" else 0
    if skip_frames:
        frames = frames.skip(skip_frames)
    sizes = [declared_image_size(cfg, n, specs.get(n)) for n in names]
    frames = decode_frames(frames, cfg, sizes, names, counter, augment=train and cfg.augment, skip_seeds=skip_frames)
    frames = frames.map(lambda f: {k: f[k] for k in ("image", "action", "instruction", "proprio", "dataset_id")})
    batches = frames.batch(cfg.batch_size, drop_remainder=train)
    if start_batch and not skip_frames:
        batches = batches.skip(start_batch)
    batches = batches.prefetch(tf.data.AUTOTUNE)
    options = tf.data.Options()
    options.autotune.ram_budget = RAM_BUDGET_BYTES
    options.deterministic = True
    return Mixture(batches.with_options(options), names, probabilities, statistics, counter, cfg.data_dir)


def pad_proprio(per_dataset: list[tf.data.Dataset]) -> list[tf.data.Dataset]:
    """Zero-pad every dataset's proprio to the widest of the mixture (datasets differ: DROID 7, LIBERO 9), so
    their frames can be mixed."""
    widths = [cast(Any, d.element_spec)["proprio"].shape[-1] for d in per_dataset]
    width = max((w for w in widths if w is not None), default=8)

    def pad(frame: dict) -> dict:
        proprio = frame["proprio"]
        padded = tf.pad(proprio, cast(Any, [[0, tf.maximum(width - tf.shape(proprio)[-1], 0)]]))
        return dict(frame, proprio=tf.ensure_shape(padded, [width]))

    return [
        d if w == width else d.map(pad, num_parallel_calls=tf.data.AUTOTUNE)
        for d, w in zip(per_dataset, widths, strict=True)
    ]


class BatchIterator:
    """Iterate a Mixture as numpy model batches, with prompt tokens from `encoder` (the shared PromptEncoder).

    A bad-data error raised inside tf.data (config.data.on_bad_data="error") comes out as one
    InvalidInputError with the pipeline's message; skip counts are logged as they grow.
    """

    def __init__(self, mixture: Mixture, encoder: PromptEncoder):
        self.mixture = mixture
        self.encoder = encoder
        self._iterator = iter(mixture.dataset)

    def __iter__(self) -> BatchIterator:
        return self

    def __next__(self) -> Batch:
        try:
            batch = next(self._iterator)
        except tf.errors.InvalidArgumentError as error:
            raise pipeline_error(error) from None
        except tf.errors.DataLossError as error:
            raise data_loss_error(error, self.mixture.data_dir, self.mixture.names) from None
        self.mixture.skips.log_new()
        tokens, mask = self.encoder([text.decode("utf-8") for text in batch["instruction"].numpy()])
        return Batch(
            images=batch["image"].numpy(),
            tokens=tokens,
            token_mask=mask,
            actions=batch["action"].numpy(),
            dataset_id=batch["dataset_id"].numpy(),
            proprio=batch["proprio"].numpy(),
        )
