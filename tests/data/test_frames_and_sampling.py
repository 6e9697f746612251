"""Frames, prompts, the mixture sampler and calibration buffers on the generated data."""

import numpy as np
import pytest

from mosvla_jax.data.loading import load_split, load_tokenizer
from mosvla_jax.data.mixture import MixtureSampler, mixture_probabilities
from mosvla_jax.data.prompts import build_prompt, tokenize_prompts
from mosvla_jax.data.samples import calibration_indices, one_shot_indices
from tests.conftest import small_config


@pytest.fixture(scope="module")
def config(data_dir, tmp_path_factory):
    return small_config("mos_vla", data_dir, tmp_path_factory.mktemp("w"))


@pytest.fixture(scope="module")
def frame_sets(config):
    return load_split(config, ["lab_rot000_g10", "lab_rot090_g06"], "train")


def test_prompt_matches_openvla_and_round_trips(config):
    expected = "In: What action should the robot take to pick up the red block?\nOut:"
    assert build_prompt("Pick up the Red block") == expected
    tokenizer = load_tokenizer(config)
    ids = tokenizer.encode(build_prompt("pick up the red block"))
    assert ids[0] == tokenizer.bos_id
    assert tokenizer.decode(ids) == build_prompt("pick up the red block")
    unseen = tokenizer.encode("open the drawer; ünïcode")  # byte fallback: never unknown
    assert tokenizer.decode(unseen) == "open the drawer; ünïcode"
    tokens, mask = tokenize_prompts(["touch the blue block"], tokenizer, config.data.max_prompt_tokens)
    assert tokens.shape == mask.shape == (1, config.data.max_prompt_tokens)
    assert mask[0, 0]
    assert not mask[0, -1]
    with pytest.raises(ValueError, match="max_prompt_tokens"):
        tokenize_prompts(["a very long instruction " * 10], tokenizer, config.data.max_prompt_tokens)


def test_frame_batch_structure(frame_sets, config):
    frames = frame_sets[0]
    batch = frames.batch(np.array([0, 5, 7]), dataset_id=3)
    S = config.model.image_size
    assert batch.images.shape == (3, S, S, 3)
    assert batch.images.dtype == np.uint8
    assert batch.tokens.shape == (3, config.data.max_prompt_tokens)
    assert batch.actions.shape == (3, 7)
    assert (batch.dataset_id == 3).all()
    assert np.isin(batch.actions[:, 6], [0.0, 1.0]).all()  # gripper is binary in the default labs


def test_mixture_probabilities_follow_weight_times_size():
    np.testing.assert_allclose(mixture_probabilities([100, 300], [1.0, 1.0]), [0.25, 0.75])
    np.testing.assert_allclose(mixture_probabilities([100, 300], [3.0, 1.0]), [0.5, 0.5])
    with pytest.raises(ValueError, match="has no weighted transitions"):
        mixture_probabilities([10], [0.0])


def test_sampler_is_a_function_of_the_step(frame_sets):
    sampler = MixtureSampler(frame_sets, [1.0, 3.0], batch_size=512, seed=0)
    a, b, c = sampler.batch(5), sampler.batch(5), sampler.batch(6)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert not np.array_equal(a.actions, c.actions)
    share = np.mean(sampler.batch(0).dataset_id == 1)
    assert abs(share - sampler.probabilities[1]) < 0.08


def test_calibration_buffers_are_fixed_and_distinct(frame_sets):
    frames = frame_sets[0]
    indices, mask = calibration_indices(frames, 64, seed=0)
    again, _ = calibration_indices(frames, 64, seed=0)
    np.testing.assert_array_equal(indices, again)
    assert mask.all()
    assert len(np.unique(indices)) == 64
    _big, big_mask = calibration_indices(frames, len(frames) + 10, seed=0)
    assert big_mask.sum() == len(frames)
    assert not big_mask[-10:].any()


def test_one_shot_is_one_whole_episode(frame_sets):
    frames = frame_sets[1]
    indices = one_shot_indices(frames, seed=0)
    episode = frames.episode_ids[indices[0]]
    np.testing.assert_array_equal(indices, np.flatnonzero(frames.episode_ids == episode))
    longest = np.bincount(frames.episode_ids).max()
    assert len(one_shot_indices(frames, seed=3, min_steps=longest)) == longest


def test_every_sampled_frame_carries_its_own_datasets_id(frame_sets):
    """Row r of a batch is a frame of frame_sets[dataset_id[r]]: its action row and image occur there (the two
    labs' frames differ, so a mixed-up pairing shows)."""
    batch = MixtureSampler(frame_sets, [1.0, 1.0], batch_size=256, seed=4).batch(3)
    assert set(np.unique(batch.dataset_id)) == {0, 1}
    for row in range(len(batch.actions)):
        frames = frame_sets[batch.dataset_id[row]]
        same = np.flatnonzero((frames.actions == batch.actions[row]).all(1))
        assert any(np.array_equal(frames.images[i], batch.images[row]) for i in same), row
