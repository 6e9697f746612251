"""Frames, the second link of the chain: one dataset's normalised trajectories flattened to frames, images
decoded, resized (Lanczos3, as OpenVLA) and, for training, augmented (OpenVLA's augmentation).

A frame is one step of a standardised trajectory: {"image": () string (encoded), "action": (7,) float32,
"instruction": () string, "proprio": (P,) float32, "dataset_id": () int32}. After `decode_frame` the image is
(S, S, 3) uint8.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, cast

import numpy as np

from mosvla_jax.data.pipeline.config import PipelineConfig
from mosvla_jax.data.pipeline.trajectories import normalize, spec_for, standardized_trajectories
from mosvla_jax.data.pipeline.validate import SkipCounter, check_image_sizes, drop_unlabelled
from mosvla_jax.data.tf_setup import tf

CROP_AREA = 0.9  # random_resized_crop scale [0.9, 0.9], ratio [1, 1]
BRIGHTNESS_DELTA = 0.2
CONTRAST_RANGE = (0.8, 1.2)
SATURATION_RANGE = (0.8, 1.2)
HUE_DELTA = 0.05


def to_frames(trajectories: tf.data.Dataset, dataset_id: int) -> tf.data.Dataset:
    """Flatten standardised trajectories into frames, tagging each with `dataset_id` (its mixture index)."""
    keys = ("image", "action", "instruction", "proprio")

    def frames(t: dict) -> tf.data.Dataset:
        steps: dict[str, Any] = {k: t[k] for k in keys}
        steps["dataset_id"] = tf.fill(tf.shape(t["action"])[:1], tf.constant(dataset_id, tf.int32))
        return tf.data.Dataset.from_tensor_slices(cast(Any, steps))

    return trajectories.flat_map(frames)


def resize_uint8(image: tf.Tensor, size: int) -> tf.Tensor:
    """Resize (H, W, 3) or (N, H, W, 3) uint8 images to size x size: Lanczos3 with antialiasing, rounded and
    clipped back to uint8 (OpenVLA's resize). Images already at that size are returned unchanged."""
    shape = tf.shape(image)
    same = tf.logical_and(tf.equal(shape[-3], size), tf.equal(shape[-2], size))

    def resize() -> tf.Tensor:
        out = tf.image.resize(image, (size, size), method="lanczos3", antialias=True)
        return tf.cast(tf.clip_by_value(tf.round(out), 0, 255), tf.uint8)

    return tf.cond(same, lambda: tf.image.convert_image_dtype(image, tf.uint8), resize)


def resize_images(images: np.ndarray, size: int) -> np.ndarray:
    """`resize_uint8` over uint8 images held in memory: (N, H, W, 3) -> (N, size, size, 3), in chunks of 1024."""
    if images.shape[1:3] == (size, size):
        return images
    out = [
        resize_uint8(tf.constant(images[start : start + 1024]), size).numpy() for start in range(0, len(images), 1024)
    ]
    return np.concatenate(out) if out else np.zeros((0, size, size, 3), np.uint8)


def decode_frame(frame: dict, size: int) -> dict:
    """Decode a frame's encoded RGB image (JPEG/PNG bytes) and resize it to (size, size, 3) uint8; adds
    "raw_shape" (3,) int32, the decoded size before resizing. An empty string (a dataset without that camera)
    becomes a black image with raw_shape (0, 0, 3)."""
    encoded = frame["image"]

    def decode() -> tuple[tf.Tensor, tf.Tensor]:
        image = tf.io.decode_image(encoded, channels=3, expand_animations=False)
        image.set_shape([None, None, 3])
        return resize_uint8(image, size), tf.shape(image, out_type=tf.int32)

    def black() -> tuple[tf.Tensor, tf.Tensor]:
        return tf.zeros((size, size, 3), tf.uint8), tf.constant([0, 0, 3], tf.int32)

    image, raw_shape = tf.cond(tf.equal(tf.strings.length(encoded), 0), black, decode)
    image.set_shape([size, size, 3])
    return dict(frame, image=image, raw_shape=raw_shape)


def augment_image(image: tf.Tensor, seed: tf.Tensor) -> tf.Tensor:
    """OpenVLA's train-time augmentation of one (S, S, 3) uint8 image with a stateless (2,) int64 seed: a random
    square crop of 90% of the area resized back (bilinear), then random brightness (delta 0.2), contrast and
    saturation ([0.8, 1.2]) and hue (delta 0.05), in float [0, 1] clipped after every op. Returns uint8."""
    size = tf.shape(image)[0]
    x = tf.image.convert_image_dtype(image, tf.float32)
    seeds = tf.random.experimental.stateless_split(tf.cast(seed, tf.int64), 6)  # pyright: ignore[reportAttributeAccessIssue] (missing from the stubs)
    side = math.sqrt(CROP_AREA)
    offset = tf.random.stateless_uniform((2,), seeds[0], 0.0, 1.0 - side)
    box = tf.concat([offset, offset + side], axis=0)[None]
    x = tf.image.crop_and_resize(x[None], box, [0], tf.stack([size, size]), method="bilinear")[0]
    x = tf.clip_by_value(x, 0.0, 1.0)
    x = tf.clip_by_value(tf.image.stateless_random_brightness(x, BRIGHTNESS_DELTA, seeds[1]), 0.0, 1.0)
    x = tf.clip_by_value(tf.image.stateless_random_contrast(x, *CONTRAST_RANGE, seeds[2]), 0.0, 1.0)
    x = tf.clip_by_value(tf.image.stateless_random_saturation(x, *SATURATION_RANGE, seeds[3]), 0.0, 1.0)
    x = tf.clip_by_value(tf.image.stateless_random_hue(x, HUE_DELTA, seeds[4]), 0.0, 1.0)
    return tf.cast(tf.round(x * 255.0), tf.uint8)


@tf.function(reduce_retracing=True)
def _augment_batch(images: tf.Tensor, seeds: tf.Tensor) -> tf.Tensor:
    return tf.map_fn(
        lambda pair: augment_image(pair[0], pair[1]),
        (images, seeds),
        fn_output_signature=tf.TensorSpec(images.shape[1:], tf.uint8),
    )


def augment_images(images: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """`augment_image` applied to a batch held in memory: images (B, S, S, 3) uint8, seeds (B, 2) int64, image
    i augmented with seeds[i] (so a batch is reproducible from its seeds). Returns (B, S, S, 3) uint8."""
    images, seeds = np.asarray(images), np.asarray(seeds, np.int64)
    if images.ndim != 4 or images.dtype != np.uint8 or seeds.shape != (len(images), 2):
        raise ValueError(
            f"augment_images takes (B, S, S, 3) uint8 images and (B, 2) seeds; got {images.shape} "
            f"{images.dtype} and {seeds.shape}"
        )
    if not len(images):
        return images.copy()
    return _augment_batch(tf.constant(images), tf.constant(seeds)).numpy()


def dataset_frames(
    cfg: PipelineConfig,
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
    spec = spec or spec_for(name, cfg.data_dir)
    ds = standardized_trajectories(cfg, name, split, shuffle_files=shuffle_files, counter=counter, spec=spec)
    ds = drop_unlabelled(normalize(ds, stats), name, counter)
    ds = to_frames(ds, dataset_id)
    if spec.name == "droid":  # OpenVLA drops DROID frames whose normalised action is the normalised zero
        from mosvla_jax.data.oxe.droid import droid_keep_frame

        ds = ds.filter(lambda f: droid_keep_frame(f["action"]))
    return ds


def decode_frames(
    frames: tf.data.Dataset,
    cfg: PipelineConfig,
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
    frames = frames.map(lambda f: decode_frame(f, cfg.image_size), num_parallel_calls=tf.data.AUTOTUNE)
    frames = check_image_sizes(frames, names, expected_sizes, cfg.on_bad_data, counter)
    if augment:
        seeds = tf.data.Dataset.random(seed=cfg.seed + 1).batch(2).skip(skip_seeds)
        frames = tf.data.Dataset.zip((frames, seeds)).map(
            lambda f, s: dict(f, image=augment_image(f["image"], s)), num_parallel_calls=tf.data.AUTOTUNE
        )
    return frames
