"""The streaming pipeline on the generated labs and on hand-made RLDS datasets: batches, mixture weights,
normalisation, determinism, per-process shards, the statistics cache and bad data."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np
import pytest

from mosvla_jax.data.pipeline import statistics as stream_statistics
from mosvla_jax.data.pipeline.batches import BatchIterator, build_mixture
from mosvla_jax.data.pipeline.config import PipelineConfig
from mosvla_jax.data.pipeline.reader import read_trajectories
from mosvla_jax.data.pipeline.trajectories import dataset_statistics
from mosvla_jax.data.prompts import PromptEncoder, Tokenizer
from mosvla_jax.errors import DataNotFoundError, InvalidInputError
from tests.data.pipeline.small_rlds import episode, write_dataset

LABS = ("lab_rot000_g10", "lab_rot090_g06")
FIELDS = ("images", "tokens", "token_mask", "actions", "dataset_id", "proprio")


@pytest.fixture(scope="module")
def tokenizer(data_dir: Path) -> Tokenizer:
    return Tokenizer(data_dir / "tokenizer.model")


def _config(data_dir: Path, **overrides) -> PipelineConfig:
    base = PipelineConfig(
        data_dir=str(data_dir),
        datasets=((LABS[0], 1.0), (LABS[1], 3.0)),
        image_size=32,
        batch_size=32,
        shuffle_buffer=512,
        seed=3,
    )
    return dataclasses.replace(base, **overrides)


def test_batches_have_the_model_structure_and_follow_the_mixture(data_dir: Path, tokenizer: Tokenizer) -> None:
    mixture = build_mixture(_config(data_dir), progress=False)
    n = [mixture.statistics[name]["num_transitions"] for name in LABS]
    np.testing.assert_allclose(mixture.probabilities, [n[0] / (n[0] + 3 * n[1]), 3 * n[1] / (n[0] + 3 * n[1])])
    iterator = BatchIterator(mixture, PromptEncoder(tokenizer, 32))
    batches = [next(iterator) for _ in range(12)]
    b = batches[0]
    assert b.images.shape == (32, 32, 32, 3)
    assert b.images.dtype == np.uint8
    assert b.tokens.shape == (32, 32)
    assert b.token_mask[:, 0].all()
    assert (b.tokens[:, 0] == tokenizer.bos_id).all()
    assert b.actions.shape == (32, 7)
    assert b.proprio.shape == (32, 8)
    ids = np.concatenate([x.dataset_id for x in batches])
    share = np.mean(ids == 1)
    assert abs(share - mixture.probabilities[1]) < 0.1  # 384 draws: a 4-sigma band is ~0.09
    actions = np.concatenate([x.actions for x in batches])
    assert np.all(np.abs(actions[:, :6]) <= 1.0)
    assert set(np.unique(actions[:, 6])) <= {0.0, 1.0}


def test_same_seed_same_batches_other_seed_other_batches(data_dir: Path, tokenizer: Tokenizer) -> None:
    def first(seed: int, augment: bool = False) -> dict:
        mixture = build_mixture(_config(data_dir, seed=seed, augment=augment), progress=False)
        return next(BatchIterator(mixture, PromptEncoder(tokenizer, 32)))

    a, b, c = first(3), first(3), first(4)
    for field, other in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(field, other)
    assert not np.array_equal(a.actions, c.actions)
    augmented = first(3, augment=True)
    np.testing.assert_array_equal(augmented.actions, a.actions)  # same frames, other pixels
    assert augmented.images.shape == a.images.shape
    assert not np.array_equal(augmented.images, a.images)


@pytest.mark.parametrize("augment", [False, True])
def test_a_stream_started_at_a_batch_continues_the_uninterrupted_one(
    data_dir: Path, tokenizer: Tokenizer, augment: bool
) -> None:
    """start_batch drops the earlier frames before decoding (and advances the augmentation seeds): the batches
    from there on are those of a stream read from the start."""
    cfg = _config(data_dir, augment=augment)
    full = BatchIterator(build_mixture(cfg, progress=False), PromptEncoder(tokenizer, 32))
    expected = [next(full) for _ in range(5)][3:]
    resumed = BatchIterator(build_mixture(cfg, progress=False, start_batch=3), PromptEncoder(tokenizer, 32))
    for want in expected:
        got = next(resumed)
        for key in FIELDS:
            np.testing.assert_array_equal(getattr(got, key), getattr(want, key), err_msg=key)


def test_with_skipping_a_stream_started_at_a_batch_skips_whole_batches(tmp_path: Path, tokenizer: Tokenizer) -> None:
    """With on_bad_data="skip" an image dropped after decoding changes the frame count, so whole batches are
    skipped instead; the result is again the uninterrupted stream's."""
    cfg = dataclasses.replace(_bad_datasets(tmp_path), on_bad_data="skip")
    full = BatchIterator(build_mixture(cfg, progress=False), PromptEncoder(tokenizer, 32))
    expected = [next(full) for _ in range(6)][4:]
    resumed = BatchIterator(build_mixture(cfg, progress=False, start_batch=4), PromptEncoder(tokenizer, 32))
    for want in expected:
        got = next(resumed)
        for key in FIELDS:
            np.testing.assert_array_equal(getattr(got, key), getattr(want, key), err_msg=key)


def test_val_split_is_read_once_in_order(data_dir: Path, tokenizer: Tokenizer) -> None:
    cfg = _config(data_dir, datasets=((LABS[0], 1.0),), batch_size=64)
    frames = sum(
        len(b.actions)
        for b in BatchIterator(build_mixture(cfg, split="val", progress=False), PromptEncoder(tokenizer, 32))
    )
    episodes = list(read_trajectories(data_dir, LABS[0], "val")[0].as_numpy_iterator())
    assert frames == sum(len(e["action"]) for e in episodes)


def test_processes_read_disjoint_shards_that_cover_the_split(data_dir: Path) -> None:
    def actions(index: int, count: int) -> list[bytes]:
        ds, _ = read_trajectories(data_dir, LABS[0], "train", process_index=index, process_count=count)
        return [t["action"].tobytes() for t in ds.as_numpy_iterator()]

    everything = actions(0, 1)
    parts = [actions(i, 3) for i in range(3)]
    assert sorted(a for part in parts for a in part) == sorted(everything)
    assert all(parts)
    assert not set(parts[0]) & set(parts[1])


def test_statistics_are_cached_under_a_key_of_data_and_standardisation(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(stream_statistics, "USER_CACHE", tmp_path / "user_cache")
    rng = np.random.default_rng(0)
    write_dataset(
        tmp_path, "lab_a", {"train": [episode(rng.uniform(-1, 1, (6, 7)), "push it", seed=i) for i in range(3)]}
    )
    cfg = PipelineConfig(data_dir=str(tmp_path), datasets=(("lab_a", 1.0),), image_size=8, batch_size=4)
    stats = dataset_statistics(cfg, "lab_a", progress=False)
    assert stats["num_transitions"] == 18
    assert stats["num_trajectories"] == 3
    cached = list((tmp_path / "lab_a" / "1.0.0").glob("dataset_statistics_*.json"))
    assert len(cached) == 1
    # a second call reads the file (proved by editing it), a changed standardisation computes anew
    data = json.loads(cached[0].read_text())
    data["num_trajectories"] = 99
    cached[0].write_text(json.dumps(data))
    assert dataset_statistics(cfg, "lab_a", progress=False)["num_trajectories"] == 99
    from mosvla_jax.data.pipeline.specs import generated_spec

    other = dataclasses.replace(generated_spec("lab_a"), proprio=("state", None), transform=lambda t: t)
    assert dataset_statistics(cfg, "lab_a", spec=other, progress=False)["num_trajectories"] == 3
    assert len(list((tmp_path / "lab_a" / "1.0.0").glob("dataset_statistics_*.json"))) == 2


def _bad_datasets(root: Path) -> PipelineConfig:
    good = np.tile(np.array([[0.1, -0.1, 0.0, 0.0, 0.0, 0.0, 1.0]], np.float32), (5, 1))
    nan = good.copy()
    nan[2, 1] = np.nan
    write_dataset(
        root,
        "lab_bad",
        {"train": [episode(good, "pick", seed=0), episode(nan, "pick", seed=1), episode(good, "", seed=2)]},
    )
    write_dataset(
        root,
        "lab_small_images",
        {"train": [episode(good, "pick", image_side=6, seed=3), episode(good, "pick", image_side=8, seed=4)]},
        image_shape=(None, None, 3),
        declare_image_shape=(8, 8, 3),
    )
    return PipelineConfig(
        data_dir=str(root),
        datasets=(("lab_bad", 1.0), ("lab_small_images", 1.0)),
        image_size=8,
        batch_size=2,
        shuffle_buffer=8,
    )


def test_unlabelled_episodes_count_in_statistics_but_are_never_trained_on(tmp_path: Path, tokenizer: Tokenizer) -> None:
    """With the default on_bad_data="error", an episode without an instruction is no error: its steps are in
    the statistics and num_transitions (OpenVLA's sizes), and absent from streamed batches, the in-memory split
    and the calibration buffer; the stream counts it."""
    from mosvla_jax.data.frame_set import materialise
    from mosvla_jax.data.samples import calibration_buffer

    labelled = np.tile(np.array([[0.1, -0.1, 0.0, 0.0, 0.0, 0.0, 1.0]], np.float32), (4, 1))
    unlabelled = np.tile(np.array([[0.9, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0]], np.float32), (6, 1))
    write_dataset(
        tmp_path,
        "lab_half_labelled",
        {
            "train": [
                episode(labelled, "pick", seed=0),
                episode(unlabelled, "", seed=1),
                episode(labelled, "lift", seed=2),
            ]
        },
    )
    cfg = PipelineConfig(
        data_dir=str(tmp_path), datasets=(("lab_half_labelled", 1.0),), image_size=8, batch_size=4, shuffle_buffer=8
    )
    stats = dataset_statistics(cfg, "lab_half_labelled", progress=False)
    assert (stats["num_trajectories"], stats["num_transitions"]) == (3, 14)
    assert stats["action"]["max"][0] == pytest.approx(0.9)  # the unlabelled steps are in the statistics
    mixture = build_mixture(cfg, progress=False)
    iterator = BatchIterator(mixture, PromptEncoder(tokenizer, 32))
    gripper = np.concatenate([next(iterator).actions[:, 6] for _ in range(10)])
    assert (gripper == 1.0).all()  # every streamed frame is a labelled one (the unlabelled close the gripper)
    assert mixture.skips.counts()[("lab_half_labelled", "unlabelled")] >= 1
    encoder = PromptEncoder(tokenizer, 32)
    frames = materialise(cfg, "lab_half_labelled", "train", encoder)
    assert (len(frames), frames.num_episodes, frames.instructions) == (8, 2, ["pick", "lift"])
    buffer, (_, mask) = calibration_buffer(cfg, "lab_half_labelled", 16, seed=0, encoder=encoder)
    assert (len(buffer), int(mask.sum())) == (8, 8)
    assert (buffer.actions[:, 6] == 1.0).all()


def test_bad_data_raises_one_clear_error(tmp_path: Path, tokenizer: Tokenizer) -> None:
    cfg = _bad_datasets(tmp_path)
    with pytest.raises(InvalidInputError, match=r"dataset 'lab_bad': an episode has NaN/inf actions"):
        dataset_statistics(cfg, "lab_bad", progress=False)
    only_images = dataclasses.replace(cfg, datasets=(("lab_small_images", 1.0),))

    def first_batches() -> None:
        iterator = BatchIterator(build_mixture(only_images, progress=False), PromptEncoder(tokenizer, 32))
        for _ in range(10):
            next(iterator)

    with pytest.raises(InvalidInputError, match=r"size differs from what features.json declares"):
        first_batches()


def test_bad_data_is_skipped_and_counted(tmp_path: Path, tokenizer: Tokenizer) -> None:
    cfg = dataclasses.replace(_bad_datasets(tmp_path), on_bad_data="skip")
    mixture = build_mixture(cfg, progress=False)
    assert mixture.statistics["lab_bad"]["num_trajectories"] == 2  # the good and the unlabelled episode
    iterator = BatchIterator(mixture, PromptEncoder(tokenizer, 32))
    batches = [next(iterator) for _ in range(20)]
    assert all(np.isfinite(b.actions).all() for b in batches)
    counts = mixture.skips.counts()
    assert counts[("lab_bad", "non-finite action")] >= 1
    assert counts[("lab_bad", "unlabelled")] >= 1
    assert counts[("lab_small_images", "unexpected image size")] >= 5


def test_missing_dataset_and_mismatched_features_are_named(data_dir: Path, tmp_path: Path) -> None:
    cfg = _config(data_dir, datasets=(("no_such_lab", 1.0),))
    with pytest.raises(DataNotFoundError, match="no_such_lab"):
        build_mixture(cfg, progress=False)
    from mosvla_jax.data.oxe.registry import spec_for

    bridge_on_a_lab = dataclasses.replace(spec_for("bridge_orig"), name=LABS[0])
    with pytest.raises(InvalidInputError, match=r"image_0.*features in .*features.json do not match"):
        dataset_statistics(_config(data_dir), LABS[0], spec=bridge_on_a_lab, progress=False)


def test_proprio_is_padded_to_the_widest_dataset() -> None:
    from mosvla_jax.data.pipeline.batches import pad_proprio
    from mosvla_jax.data.tf_setup import tf

    narrow = tf.data.Dataset.from_tensor_slices({"proprio": np.ones((2, 7), np.float32)})
    wide = tf.data.Dataset.from_tensor_slices({"proprio": np.full((2, 9), 2.0, np.float32)})
    a, b = pad_proprio([narrow, wide])
    first = next(a.as_numpy_iterator())["proprio"]
    np.testing.assert_array_equal(first, [1] * 7 + [0, 0])
    assert b is wide
    mixed = tf.data.Dataset.sample_from_datasets([a, b], seed=0)  # mixable once widths agree
    assert mixed.element_spec["proprio"].shape == (9,)


def test_streamed_buffers_equal_the_in_memory_ones(data_dir: Path, tokenizer: Tokenizer) -> None:
    from mosvla_jax.data.frame_set import materialise
    from mosvla_jax.data.samples import (
        calibration_buffer,
        calibration_indices,
        one_shot_demonstration,
        one_shot_indices,
    )

    cfg = _config(data_dir, datasets=((LABS[0], 1.0),))
    encoder = PromptEncoder(tokenizer, 32)
    frames = materialise(cfg, LABS[0], "train", encoder)
    indices, mask = calibration_indices(frames, 600, seed=5)  # more than the split holds: padded
    expected = frames.batch(indices)
    streamed_frames, (streamed_indices, streamed_mask) = calibration_buffer(cfg, LABS[0], 600, 5, encoder)
    np.testing.assert_array_equal(streamed_mask, mask)
    streamed = streamed_frames.batch(streamed_indices)
    for key in ("images", "tokens", "token_mask", "actions"):
        np.testing.assert_array_equal(getattr(streamed, key)[mask], getattr(expected, key)[mask])
    demo = one_shot_demonstration(cfg, LABS[0], 5, encoder, min_steps=10)
    steps = one_shot_indices(frames, 5, min_steps=10)
    np.testing.assert_array_equal(demo.actions, frames.actions[steps])
    np.testing.assert_array_equal(demo.images, frames.images[steps])


def test_droid_exterior_views_swap_in_half_the_trajectories() -> None:
    from mosvla_jax.data.pipeline.trajectories import swap_exterior_views
    from mosvla_jax.data.tf_setup import tf

    n = 200
    trajectories = tf.data.Dataset.from_tensor_slices(
        {
            "observation": {
                "exterior_image_1_left": np.asarray([[b"one"] * 3] * n),
                "exterior_image_2_left": np.asarray([[b"two"] * 3] * n),
                "wrist_image_left": np.asarray([[b"wrist"] * 3] * n),
            }
        }
    )
    out = list(swap_exterior_views(trajectories, seed=0).as_numpy_iterator())
    primary = np.asarray([t["observation"]["exterior_image_1_left"][0] for t in out])
    assert 0.35 < np.mean(primary == b"two") < 0.65  # 200 fair coins: 4.2 sigma band
    for t in out:
        views = {t["observation"]["exterior_image_1_left"][0], t["observation"]["exterior_image_2_left"][0]}
        assert views == {b"one", b"two"}
        assert len(set(t["observation"]["exterior_image_1_left"])) == 1
    again = [
        t["observation"]["exterior_image_1_left"][0] for t in swap_exterior_views(trajectories, 0).as_numpy_iterator()
    ]
    assert list(primary) == again
