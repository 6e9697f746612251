"""Read RLDS episodes from a local TFDS data_dir as whole-trajectory tensors, each process its own shard.

A trajectory is one episode with every step stacked on a leading time axis T: {"observation": {k: (T, ...)},
"action": (T, ...) or a dict, "language_instruction": (T,) string, ...}. Image features are left encoded
(tf.string) so that decoding happens after mixing and shuffling, on frames that are actually used.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, cast

from mosvla_jax.data.rlds import damaged_metadata_error, open_builder
from mosvla_jax.data.tf_setup import tf, tfds
from mosvla_jax.errors import DataNotFoundError

log = logging.getLogger(__name__)

VAL_FRACTION_PERCENT = 5  # datasets without a val split: train[:95%] / train[95%:] over episodes, as OpenVLA


def split_names(builder: tfds.core.DatasetBuilder) -> dict[str, str]:
    """{"train": ..., "val": ..., "all": ...} TFDS split strings: the dataset's own val split where it has one,
    otherwise a deterministic 95/5 episode split of train (TFDS percent slicing)."""
    splits = set(builder.info.splits)
    if "train" not in splits:
        raise DataNotFoundError(f"dataset {builder.name!r} has no train split (it has {sorted(splits)})")
    if "val" in splits:
        return {"train": "train", "val": "val", "all": "train+val"}
    cut = 100 - VAL_FRACTION_PERCENT
    return {"train": f"train[:{cut}%]", "val": f"train[{cut}%:]", "all": "train"}


def image_features(builder: tfds.core.DatasetBuilder) -> list[str]:
    """Observation keys of the builder that are encoded images (tfds Image features)."""
    # an RLDS builder's features are a FeaturesDict of nested FeaturesDicts; tfds types them as the base class
    try:
        observation = cast(Any, builder.info.features)["steps"]["observation"]
        return [k for k, f in observation.items() if isinstance(f, tfds.features.Image)]
    except (KeyError, TypeError, AttributeError) as error:
        raise damaged_metadata_error(
            Path(str(builder.data_dir)) / "features.json",
            f"no RLDS steps/observation features: {type(error).__name__} {error}",
        ) from None


def _num_files(builder: tfds.core.DatasetBuilder, split: str) -> int:
    """The fewest data files of the splits that TFDS split string `split` reads ("train[:95%]", "train+val").

    Raises InvalidInputError naming dataset_info.json when it gives one of them no files, or files that are not
    in the dataset's folder (its name or file template damaged, or files missing from a copy).
    """
    folder = Path(str(builder.data_dir))
    counts = []
    for name in split.split("[")[0].split("+"):
        files = [Path(f).name for f in builder.info.splits[name].filenames]
        missing = [f for f in files if not (folder / f).is_file()]
        if not files:
            raise damaged_metadata_error(folder / "dataset_info.json", f"it gives split {name!r} no data files")
        if missing:
            raise damaged_metadata_error(
                folder / "dataset_info.json", f"it names files of split {name!r} that are not there: {missing[:3]}"
            )
        counts.append(len(files))
    return min(counts)


def read_trajectories(
    data_dir: str | Path,
    name: str,
    split: str,
    *,
    shuffle_files: bool = False,
    seed: int = 0,
    process_index: int = 0,
    process_count: int = 1,
    num_parallel_reads: int = 4,
) -> tuple[tf.data.Dataset, tfds.core.DatasetBuilder]:
    """Stream the episodes of `name`/`split` ("train", "val" or "all", mapped by `split_names`) as trajectories.

    Args:
      data_dir: local TFDS data_dir; name: dataset folder name (its highest version is used).
      shuffle_files: shuffle the file order (seeded) - the only shuffling at this stage, as OpenVLA.
      process_index / process_count: this process's share of a multi-host run. Files are split between
        processes when there are at least as many files as processes; otherwise episodes are (every
        process_count-th episode), with a warning, so every process still reads a disjoint part.
      num_parallel_reads: files read in parallel (interleaved).
    Returns:
      (dataset of trajectory dicts, the builder). Raises DataNotFoundError naming the path that was tried.
    """
    builder = open_builder(data_dir, name)
    tfds_split = split_names(builder)[split] if split in ("train", "val", "all") else split
    decoders = {"steps": {"observation": {k: tfds.decode.SkipDecoding() for k in image_features(builder)}}}
    files = _num_files(builder, tfds_split)
    by_file = process_count > 1 and files >= process_count
    if process_count > 1 and not by_file:
        log.warning(
            "dataset %s split %s has %d files for %d processes: sharding by episode instead of by file",
            name,
            tfds_split,
            files,
            process_count,
        )
    read_config = tfds.ReadConfig(
        shuffle_seed=seed if shuffle_files else None,
        interleave_cycle_length=num_parallel_reads,
        enable_ordering_guard=False,  # some RLDS builds are "ordered"; episode order does not matter here
        input_context=(
            tf.distribute.InputContext(num_input_pipelines=process_count, input_pipeline_id=process_index)
            if by_file
            else None
        ),
    )
    try:
        # the wrapt stubs drop `split` from the signature of the decorated as_dataset
        ds = builder.as_dataset(
            split=tfds_split,  # pyright: ignore[reportCallIssue]
            shuffle_files=shuffle_files,
            decoders=decoders,
            read_config=read_config,
        )
    except (ValueError, TypeError) as error:  # TFDS builds the decoding of every feature features.json declares
        raise damaged_metadata_error(Path(str(builder.data_dir)) / "features.json", error) from None
    if process_count > 1 and not by_file:
        ds = ds.shard(process_count, process_index)
    ds = ds.map(_stack_steps, num_parallel_calls=tf.data.AUTOTUNE, deterministic=True)
    return ds, builder


def _stack_steps(episode: dict) -> dict:
    """An RLDS episode {"steps": Dataset, "episode_metadata": ...} -> one dict of (T, ...) tensors."""
    trajectory = episode["steps"].batch(1 << 30).get_single_element()
    if "episode_metadata" in episode:
        trajectory = dict(trajectory, episode_metadata=episode["episode_metadata"])
    return trajectory
