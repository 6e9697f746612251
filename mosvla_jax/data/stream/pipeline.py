"""The streaming training pipeline: a weighted mixture of RLDS datasets as model batches.

Per dataset (in a process's own shard of the files):
    read episodes -> standardise (per-dataset transform) -> validate -> BOUNDS_Q99-normalise with the
    dataset's cached statistics -> drop unlabelled -> flatten to frames -> repeat
Then, for the mixture:
    sample frames with p_i = w_i n_i / sum_j w_j n_j -> shuffle buffer -> decode + resize (Lanczos3) ->
    augment (train only) -> batch -> prefetch
and on the host: prompt tokenisation, and TF errors turned into one clear InvalidInputError.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
from collections.abc import Sequence
from typing import Any

import numpy as np

from mosvla_jax.data.rlds import dataset_path
from mosvla_jax.data.statistics import EEF_POS_MASK, normalize_bounds_q99
from mosvla_jax.data.stream import frames as frame_ops
from mosvla_jax.data.stream.reader import image_features, read_trajectories
from mosvla_jax.data.stream.statistics import cached_statistics, compute_statistics
from mosvla_jax.data.stream.validate import SkipCounter, check_image_sizes, validate_trajectories
from mosvla_jax.data.tf_setup import tf
from mosvla_jax.errors import InvalidInputError

tnp = tf.experimental.numpy


@dataclasses.dataclass(frozen=True)
class StreamConfig:
    """What the pipeline needs to know (built from `config.data` by the caller).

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


def _spec_for(name: str, data_dir: str) -> Any:
    from mosvla_jax.data.stream.specs import dataset_spec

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
    cfg: StreamConfig, name: str, split: str, *, shuffle_files: bool, counter: SkipCounter, spec: Any = None
) -> tf.data.Dataset:
    """Standardised, validated trajectories of one dataset ({"image", "action", "instruction", "proprio", ...}).

    Raises InvalidInputError naming the key when the dataset's features lack one the standardisation reads.
    """
    from mosvla_jax.data.oxe.standardize import standardize_trajectory

    spec = spec or _spec_for(name, cfg.data_dir)
    ds, builder = read_trajectories(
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
        swap = tf.equal(coin % 2, 1)
        obs["exterior_image_1_left"] = tf.where(swap, second, first)
        obs["exterior_image_2_left"] = tf.where(swap, first, second)
        return dict(t, observation=obs)

    return tf.data.Dataset.zip((trajectories, coins)).map(maybe_swap, num_parallel_calls=tf.data.AUTOTUNE)


def dataset_statistics(
    cfg: StreamConfig, name: str, *, counter: SkipCounter | None = None, spec: Any = None, progress: bool = True
) -> dict[str, Any]:
    """Statistics of dataset `name` over all its splits after standardisation (cached; see stream.statistics).
    The returned dict also holds "action"["mask"] (normalised dims: all but the gripper)."""
    spec = spec or _spec_for(name, cfg.data_dir)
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
    cfg: StreamConfig, name: str, split: str, statistics: dict[str, Any] | None = None
) -> tf.data.Dataset:
    """Standardised, validated trajectories of `name`/`split` in file order (no shuffling), BOUNDS_Q99-normalised
    with `statistics` when given: what the in-memory loader and the calibration buffers read."""
    ds = standardized_trajectories(cfg, name, split, shuffle_files=False, counter=SkipCounter())
    return normalize(ds, statistics) if statistics is not None else ds


def declared_image_size(cfg: StreamConfig, name: str, spec: Any = None) -> tuple[int, int] | None:
    """(H, W) that features.json declares for the primary camera of `name`, or None when it declares none."""
    from mosvla_jax.data.rlds import open_builder

    spec = spec or _spec_for(name, cfg.data_dir)
    builder = open_builder(cfg.data_dir, name)
    key = getattr(spec, "primary_image", None)
    if key is None or key not in image_features(builder):
        return None
    shape = builder.info.features["steps"]["observation"][key].shape
    return (int(shape[0]), int(shape[1])) if shape[0] and shape[1] else None


def dataset_frames(
    cfg: StreamConfig,
    name: str,
    dataset_id: int,
    split: str,
    stats: dict[str, Any],
    counter: SkipCounter,
    *,
    spec: Any = None,
    shuffle_files: bool = True,
) -> tf.data.Dataset:
    """Normalised frames of one dataset with encoded images, tagged with `dataset_id`."""
    spec = spec or _spec_for(name, cfg.data_dir)
    ds = standardized_trajectories(cfg, name, split, shuffle_files=shuffle_files, counter=counter, spec=spec)
    ds = frame_ops.drop_unlabeled(normalize(ds, stats))
    ds = frame_ops.to_frames(ds, dataset_id)
    if spec.name == "droid":  # OpenVLA drops DROID frames whose normalised action is the normalised zero
        from mosvla_jax.data.oxe.droid import droid_keep_frame

        ds = ds.filter(lambda f: droid_keep_frame(f["action"]))
    return ds


def decode_frames(
    frames: tf.data.Dataset,
    cfg: StreamConfig,
    expected_sizes: Sequence[tuple[int, int] | None],
    names: Sequence[str],
    counter: SkipCounter,
    *,
    augment: bool,
    skip_seeds: int = 0,
) -> tf.data.Dataset:
    """Decode and resize images, check each against its dataset's declared size, and augment (seeded) if
    asked. `expected_sizes[i]` / `names[i]` belong to dataset id i. `skip_seeds`: frames already skipped
    upstream, whose augmentation seeds are skipped too (so frame n always gets seed n)."""
    frames = frames.map(lambda f: frame_ops.decode_frame(f, cfg.image_size), num_parallel_calls=tf.data.AUTOTUNE)
    frames = check_image_sizes(frames, names, expected_sizes, cfg.on_bad_data, counter)
    if augment:
        seeds = tf.data.Dataset.random(seed=cfg.seed + 1).batch(2).skip(skip_seeds)
        frames = tf.data.Dataset.zip((frames, seeds)).map(
            lambda f, s: dict(f, image=frame_ops.augment_image(f["image"], s)), num_parallel_calls=tf.data.AUTOTUNE
        )
    return frames
