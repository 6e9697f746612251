"""Trajectories: one dataset's episodes read (each process its own files), standardised to the common layout,
validated, and BOUNDS_Q99-normalised with the dataset's statistics; the first link of the pipeline's chain
(trajectories -> frames -> batches, see mosvla_jax.data.pipeline).
"""

from __future__ import annotations

import dataclasses
import inspect
import json
from typing import Any, cast

import numpy as np

from mosvla_jax.data.pipeline.config import PipelineConfig
from mosvla_jax.data.pipeline.reader import image_features, read_trajectories
from mosvla_jax.data.pipeline.statistics import (
    EEF_POS_MASK,
    cached_statistics,
    compute_statistics,
    normalize_bounds_q99,
)
from mosvla_jax.data.pipeline.validate import SkipCounter, drop_unlabelled, validate_trajectories
from mosvla_jax.data.rlds import dataset_path
from mosvla_jax.data.tf_setup import tf
from mosvla_jax.errors import InvalidInputError

tnp = tf.experimental.numpy


def spec_for(name: str, data_dir: str) -> Any:
    """The standardisation spec of dataset `name` (the OXE registry, or the generated-lab layout)."""
    from mosvla_jax.data.pipeline.specs import dataset_spec

    return dataset_spec(name, data_dir)


def standardization_text(spec: Any) -> str:
    """A text that changes when the standardisation of `spec` does (statistics cache key)."""
    try:
        source = inspect.getsource(spec.transform)
    except (OSError, TypeError):
        source = repr(spec.transform)
    fields = {k: repr(v) for k, v in dataclasses.asdict(spec).items() if k != "transform"}
    return json.dumps(fields, sort_keys=True) + source


def standardized_trajectories(
    cfg: PipelineConfig, name: str, split: str, *, shuffle_files: bool, counter: SkipCounter, spec: Any = None
) -> tf.data.Dataset:
    """Standardised, validated trajectories of one dataset ({"image", "action", "instruction", "proprio", ...}).

    Raises InvalidInputError naming the key when the dataset's features lack one the standardisation reads.
    """
    from mosvla_jax.data.oxe.standardize import standardize_trajectory

    spec = spec or spec_for(name, cfg.data_dir)
    ds, _builder = read_trajectories(
        cfg.data_dir,
        name,
        split,
        shuffle_files=shuffle_files,
        seed=cfg.seed,
        process_index=cfg.process_index,
        process_count=cfg.process_count,
        num_parallel_reads=cfg.num_parallel_reads,
    )
    if spec.name == "droid":
        ds = swap_exterior_views(ds, cfg.seed)
    try:
        # no autograph: the transforms are plain TF ops, and their errors then reach the caller unwrapped
        standardize = tf.autograph.experimental.do_not_convert(lambda t: standardize_trajectory(t, spec))
        ds = ds.map(standardize, num_parallel_calls=tf.data.AUTOTUNE)
    except (KeyError, InvalidInputError) as error:
        path = dataset_path(cfg.data_dir, name) / "features.json"
        raise InvalidInputError(
            f"{error.args[0] if error.args else error} - the features in {path} do not match "
            f"the {spec.name!r} standardisation (wrong folder, or another version)"
        ) from None
    return validate_trajectories(ds, name, cfg.on_bad_data, counter)


def swap_exterior_views(trajectories: tf.data.Dataset, seed: int) -> tf.data.Dataset:
    """DROID: swap its two exterior cameras (exterior_image_1_left / _2_left) in half of the trajectories,
    drawn per trajectory from a seeded stream, as OpenVLA does (so the primary camera is either view)."""
    coins = tf.data.Dataset.random(seed=seed + 7919)

    def maybe_swap(t: dict, coin: tf.Tensor) -> dict:
        obs = dict(t["observation"])
        first, second = obs["exterior_image_1_left"], obs["exterior_image_2_left"]
        swap = tf.equal(tf.math.floormod(coin, 2), 1)
        obs["exterior_image_1_left"] = tf.where(swap, second, first)
        obs["exterior_image_2_left"] = tf.where(swap, first, second)
        return dict(t, observation=obs)

    return tf.data.Dataset.zip((trajectories, coins)).map(maybe_swap, num_parallel_calls=tf.data.AUTOTUNE)


def dataset_statistics(
    cfg: PipelineConfig, name: str, *, counter: SkipCounter | None = None, spec: Any = None, progress: bool = True
) -> dict[str, Any]:
    """Statistics of dataset `name` over all its splits after standardisation (cached; see pipeline.statistics),
    unlabelled episodes included as OpenVLA computes them (so num_transitions, the size that mixture sampling
    weighs, counts them too). The returned dict also holds "action"["mask"] (normalised dims: all but the
    gripper)."""
    spec = spec or spec_for(name, cfg.data_dir)
    counter = counter or SkipCounter()
    unsharded = dataclasses.replace(cfg, process_index=0, process_count=1)

    def compute() -> dict[str, Any]:
        ds = standardized_trajectories(unsharded, name, "all", shuffle_files=False, counter=counter, spec=spec)
        return compute_statistics(ds, name=name, progress=progress, data_dir=cfg.data_dir)

    stats = cached_statistics(
        dataset_path(cfg.data_dir, name),
        name,
        standardization_text(spec),
        compute,
        cache_dir=cfg.statistics_cache or None,
    )
    stats["action"]["mask"] = EEF_POS_MASK.tolist()
    return stats


def normalize(trajectories: tf.data.Dataset, stats: dict[str, Any]) -> tf.data.Dataset:
    """BOUNDS_Q99-normalise actions (gripper excluded) and proprio (every dim) of standardised trajectories."""
    mask = np.asarray(stats["action"]["mask"], bool)

    def apply(t: dict) -> dict:
        action = normalize_bounds_q99(t["action"], stats["action"], mask, xp=tnp)
        proprio = normalize_bounds_q99(
            t["proprio"], stats["proprio"], np.ones(len(stats["proprio"]["q01"]), bool), xp=tnp
        )
        return dict(t, action=tf.convert_to_tensor(action), proprio=tf.convert_to_tensor(proprio))

    return trajectories.map(apply, num_parallel_calls=tf.data.AUTOTUNE)


def ordered_trajectories(
    cfg: PipelineConfig,
    name: str,
    split: str,
    statistics: dict[str, Any] | None = None,
    counter: SkipCounter | None = None,
) -> tf.data.Dataset:
    """Standardised, validated, labelled trajectories of `name`/`split` in file order (no shuffling),
    BOUNDS_Q99-normalised with `statistics` when given: what the in-memory loader, the calibration buffers and
    evaluation read. Unlabelled episodes are left out (counted in `counter`), as in training."""
    counter = counter or SkipCounter()
    ds = standardized_trajectories(cfg, name, split, shuffle_files=False, counter=counter)
    return drop_unlabelled(normalize(ds, statistics) if statistics is not None else ds, name, counter)


def declared_image_size(cfg: PipelineConfig, name: str, spec: Any = None) -> tuple[int, int] | None:
    """(H, W) that features.json declares for the primary camera of `name`, or None when it declares none."""
    from mosvla_jax.data.rlds import open_builder

    spec = spec or spec_for(name, cfg.data_dir)
    builder = open_builder(cfg.data_dir, name)
    key = getattr(spec, "primary_image", None)
    if key is None or key not in image_features(builder):
        return None
    shape = cast(Any, builder.info.features)["steps"]["observation"][key].shape
    return (int(shape[0]), int(shape[1])) if shape[0] and shape[1] else None
