"""config.data.augment reaches the in-memory source: OpenVLA's image augmentation (the stream's op) on the
batches of the memory source, reproducible from (seed, step)."""

from __future__ import annotations

import numpy as np
import pytest

from mosvla_jax.data.loading import dataset_names
from mosvla_jax.data.pipeline.frames import augment_image, augment_images
from mosvla_jax.data.tf_setup import tf
from mosvla_jax.training.data_source import InMemoryData
from tests.conftest import small_config


def test_batch_augmentation_is_the_per_image_op() -> None:
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, size=(3, 16, 16, 3), dtype=np.uint8)
    seeds = rng.integers(0, 2**62, size=(3, 2))
    batch = augment_images(images, seeds)
    for i in range(3):
        one = augment_image(tf.constant(images[i]), tf.constant(seeds[i])).numpy()
        np.testing.assert_array_equal(batch[i], one)
    assert not np.array_equal(batch, images)


@pytest.mark.slow  # loads the labs and augments in TensorFlow
def test_memory_source_augments_reproducibly_and_only_the_pixels(data_dir, tmp_path) -> None:
    config = small_config("mos_vla", data_dir, tmp_path)
    names = dataset_names(config.data, held_out=False)
    config.data.augment = False
    plain = InMemoryData(config, names)
    config.data.augment = True
    augmented = InMemoryData(config, names)
    a, b = plain.batch(5), augmented.batch(5)
    for key in ("tokens", "token_mask", "actions", "dataset_id"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))  # the same frames
    assert b.images.shape == a.images.shape
    assert b.images.dtype == np.uint8
    changed = np.abs(b.images.astype(int) - a.images.astype(int)).reshape(len(a.images), -1).max(axis=1)
    assert (changed > 0).all()  # every image is augmented
    np.testing.assert_array_equal(augmented.batch(5).images, b.images)  # a resumed run sees the same pixels
    c = augmented.batch(6)
    plain_c = plain.batch(6)
    np.testing.assert_array_equal(c.actions, plain_c.actions)
    assert not np.array_equal(c.images, plain_c.images)
