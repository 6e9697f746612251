"""Real BridgeData V2 episodes through the Bridge standardisation, and BOUNDS_Q99 normalisation."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mosvla_jax.data.frames import load_frames
from mosvla_jax.data.rlds import open_builder, read_episodes
from mosvla_jax.data.standardize import binarize_gripper, bridge
from mosvla_jax.data.statistics import (
    EEF_POS_MASK,
    action_statistics,
    normalize_bounds_q99,
    unnormalize_bounds_q99,
)
from mosvla_jax.training.lab_data import load_tokenizer
from tests.conftest import SHARED_DATA, small_config

BRIDGE = SHARED_DATA / "rlds"
needs_bridge = pytest.mark.skipif(not (BRIDGE / "bridge_dataset").is_dir(),
                                  reason="shared/data/rlds/bridge_dataset (real BridgeData V2 sample) is absent")


def test_binarize_gripper_follows_openvla():
    raw = np.array([1.0, 0.5, 0.97, 0.3, 0.2, 0.01, 0.6])
    # 0.5 takes the next decided value (0.97 -> 1); 0.3 and 0.2 take 0 (from 0.01); the trailing 0.6 stays raw
    np.testing.assert_allclose(binarize_gripper(raw), [1, 1, 1, 0, 0, 0, 0.6])


@needs_bridge
def test_real_bridge_episodes_standardise():
    raw = read_episodes(open_builder(BRIDGE, "bridge_dataset"), "train")
    assert len(raw) == 25
    episode = bridge(raw[0], "bridge_dataset")
    T = len(raw[0]["action"])
    assert episode["actions"].shape == (T - 2, 7) and episode["images"].shape[0] == T - 2
    state = raw[0]["observation"]["state"]
    np.testing.assert_allclose(episode["actions"][0, :6], state[2, :6] - state[1, :6], rtol=1e-6)
    assert set(np.unique(episode["actions"][:, 6])) <= {0.0, 1.0}
    assert episode["instruction"] == episode["instruction"].lower() and episode["instruction"]


@needs_bridge
def test_real_bridge_frames_and_statistics(tmp_path):
    config = small_config("mos_vla", tmp_path, tmp_path)
    from mosvla_jax.data.generate import write_tokenizer

    write_tokenizer(tmp_path, config.data.tokenizer_vocab_size)
    config.data.data_dir = str(tmp_path)
    frames = load_frames(BRIDGE, "bridge_dataset", "train", image_size=32, max_tokens=160,
                         tokenizer=load_tokenizer(config))
    assert len(frames) == 25 * 8 and frames.num_episodes == 25 and frames.images.shape == (200, 32, 32, 3)
    stats = action_statistics(frames.actions, frames.num_episodes)
    assert stats["num_transitions"] == 200 and stats["num_trajectories"] == 25
    normalized = normalize_bounds_q99(frames.actions, stats, EEF_POS_MASK)
    assert np.abs(normalized[:, :6]).max() <= 1.0
    np.testing.assert_array_equal(normalized[:, 6], frames.actions[:, 6])  # gripper untouched


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_bounds_q99_round_trip_inside_the_bounds(seed):
    rng = np.random.default_rng(seed)
    actions = np.concatenate([rng.laplace(0, rng.uniform(0.01, 2), (400, 6)), rng.integers(0, 2, (400, 1))], 1)
    stats = action_statistics(actions, 4)
    normalized = normalize_bounds_q99(actions, stats, EEF_POS_MASK)
    inside = ((actions[:, :6] >= stats["q01"][:6]) & (actions[:, :6] <= stats["q99"][:6])).all(1)
    back = unnormalize_bounds_q99(normalized, stats, EEF_POS_MASK)
    np.testing.assert_allclose(back[inside], actions[inside], rtol=1e-4, atol=1e-4)
    assert np.abs(normalized).max() <= 1.0


def test_constant_dims_normalise_to_zero():
    actions = np.array([[0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    normalized = normalize_bounds_q99(actions, action_statistics(actions, 1), EEF_POS_MASK)
    assert (normalized[:, 1:] == 0).all()  # constant dims, the gripper included, become 0
