"""Real BridgeData V2 episodes through the Bridge standardisation, and BOUNDS_Q99 normalisation."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mosvla_jax.data.frame_set import materialise
from mosvla_jax.data.loading import load_tokenizer
from mosvla_jax.data.pipeline.config import PipelineConfig
from mosvla_jax.data.pipeline.statistics import (
    EEF_POS_MASK,
    action_statistics,
    normalize_bounds_q99,
    unnormalize_bounds_q99,
)
from mosvla_jax.data.pipeline.trajectories import dataset_statistics, standardized_trajectories
from mosvla_jax.data.pipeline.validate import SkipCounter
from mosvla_jax.data.prompts import PromptEncoder
from mosvla_jax.data.rlds import open_builder, read_episodes
from tests.conftest import SHARED_DATA, small_config

BRIDGE = SHARED_DATA / "rlds"
needs_bridge = pytest.mark.skipif(
    not (BRIDGE / "bridge_dataset").is_dir(),
    reason="shared/data/rlds/bridge_dataset (real BridgeData V2 sample) is absent",
)


@needs_bridge
def test_real_bridge_episodes_standardise():
    raw = read_episodes(open_builder(BRIDGE, "bridge_dataset"), "train")
    assert len(raw) == 25
    cfg = PipelineConfig(data_dir=str(BRIDGE), datasets=(("bridge_dataset", 1.0),), image_size=32, batch_size=1)
    episode = next(
        standardized_trajectories(
            cfg, "bridge_dataset", "train", shuffle_files=False, counter=SkipCounter()
        ).as_numpy_iterator()
    )
    T = len(raw[0]["action"])
    assert episode["action"].shape == (T - 2, 7)
    assert episode["image"].shape == (T - 2,)
    state = raw[0]["observation"]["state"]
    np.testing.assert_allclose(episode["action"][0, :6], state[2, :6] - state[1, :6], rtol=1e-6)
    assert set(np.unique(episode["action"][:, 6])) <= {0.0, 1.0}
    instruction = episode["instruction"][0].decode()
    assert instruction == instruction.lower()
    assert instruction


@needs_bridge
def test_real_bridge_frames_and_statistics(tmp_path):
    config = small_config("mos_vla", tmp_path, tmp_path)
    from mosvla_jax.data.world.generate import write_tokenizer

    write_tokenizer(tmp_path, config.data.tokenizer_vocab_size)
    config.data.data_dir = str(tmp_path)
    cfg = PipelineConfig(
        data_dir=str(BRIDGE),
        datasets=(("bridge_dataset", 1.0),),
        image_size=32,
        batch_size=1,
        statistics_cache=str(tmp_path / "cache"),  # never write into shared/data
    )
    encoder = PromptEncoder(load_tokenizer(config), 160)
    frames = materialise(cfg, "bridge_dataset", "train", encoder)
    assert len(frames) == 25 * 8
    assert frames.num_episodes == 25
    assert frames.images.shape == (200, 32, 32, 3)
    stats = dataset_statistics(cfg, "bridge_dataset", progress=False)
    assert stats["num_trajectories"] == 50
    assert stats["num_transitions"] == 50 * 8
    every_action = np.concatenate([frames.actions, materialise(cfg, "bridge_dataset", "val", encoder).actions])
    np.testing.assert_allclose(stats["action"]["q99"], np.quantile(every_action, 0.99, axis=0), rtol=1e-5, atol=1e-7)
    normalized = materialise(cfg, "bridge_dataset", "train", encoder, statistics=stats)
    assert np.abs(normalized.actions[:, :6]).max() <= 1.0
    np.testing.assert_array_equal(normalized.actions[:, 6], frames.actions[:, 6])  # gripper untouched


@needs_bridge
def test_unlabelled_bridge_episodes_count_in_statistics_but_not_in_frames(tmp_path, caplog):
    """10 of the sample's 50 episodes lose their instruction (5 per split), as many of real BridgeData V2's have
    none. As OpenVLA: the statistics (and so the normalisation and the mixture size) are those of all 50
    episodes, with on_bad_data="error" nothing fails, and the frames leave the 10 out, logged."""
    from tests.data.unlabelled_copy import blank_instructions

    copy = tmp_path / "blanked"
    version = next((BRIDGE / "bridge_dataset").iterdir()).name
    blanked = blank_instructions(
        BRIDGE / "bridge_dataset" / version, copy / "bridge_dataset" / version, {"train": 5, "val": 5}
    )
    assert blanked == {"train": [0, 1, 2, 3, 4], "val": [0, 1, 2, 3, 4]}

    def pipeline(data_dir) -> PipelineConfig:
        return PipelineConfig(
            data_dir=str(data_dir),
            datasets=(("bridge_dataset", 1.0),),
            image_size=32,
            batch_size=1,
            statistics_cache=str(tmp_path / f"cache_{data_dir.name}"),
        )

    original, unlabelled = pipeline(BRIDGE), pipeline(copy)
    stats = dataset_statistics(unlabelled, "bridge_dataset", progress=False)
    assert stats == dataset_statistics(original, "bridge_dataset", progress=False)
    assert (stats["num_trajectories"], stats["num_transitions"]) == (50, 400)
    config = small_config("mos_vla", tmp_path, tmp_path)
    from mosvla_jax.data.world.generate import write_tokenizer

    write_tokenizer(tmp_path, config.data.tokenizer_vocab_size)
    config.data.data_dir = str(tmp_path)
    encoder = PromptEncoder(load_tokenizer(config), 160)
    with caplog.at_level("INFO"):
        frames = materialise(unlabelled, "bridge_dataset", "train", encoder, statistics=stats)
    assert "left out 5 unlabelled episodes of dataset bridge_dataset split train" in caplog.text
    full = materialise(original, "bridge_dataset", "train", encoder, statistics=stats)
    assert frames.num_episodes == 20
    np.testing.assert_array_equal(frames.actions, full.actions[full.episode_ids >= 5])
    assert "" not in frames.instructions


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


# q01 / q99 written out: dim 0 spans [-1, 3], dim 1 [0, 10] (constant min = max on dim 2), gripper [0, 1]
HAND_STATS = {
    "q01": [-1.0, 0.0, 0.5] + [0.0] * 3 + [0.0],
    "q99": [3.0, 10.0, 0.5] + [1.0] * 3 + [1.0],
    "min": [-2.0, 0.0, 0.5] + [0.0] * 3 + [0.0],
    "max": [4.0, 12.0, 0.5] + [1.0] * 3 + [1.0],
}


def test_bounds_q99_forward_by_hand():
    """y = 2 (x - q01) / (q99 - q01) - 1, clipped to [-1, 1]; a constant dim is 0; the gripper passes through."""
    x = np.array([[1.0, 2.5, 0.5, 0.25, 0.0, 1.0, 1.0], [5.0, -3.0, 0.5, 0.5, 0.5, 0.5, 0.0]], np.float32)
    expected = np.array([[0.0, -0.5, 0.0, -0.5, -1.0, 1.0, 1.0], [1.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    np.testing.assert_allclose(normalize_bounds_q99(x, HAND_STATS, EEF_POS_MASK), expected, atol=1e-6)


def test_pipeline_normalises_actions_and_proprio_by_hand():
    """The tf.data path (pipeline.trajectories.normalize) gives the hand values for actions (gripper excluded) and for
    proprio (every dim normalised)."""
    import tensorflow as tf

    from mosvla_jax.data.pipeline.trajectories import normalize

    x = np.array([[1.0, 2.5, 0.5, 0.25, 0.0, 1.0, 0.25]], np.float32)
    stats = {"action": {**HAND_STATS, "mask": EEF_POS_MASK.tolist()}, "proprio": HAND_STATS}
    trajectory = tf.data.Dataset.from_tensors({"action": x, "proprio": x})
    out = next(iter(normalize(trajectory, stats)))
    np.testing.assert_allclose(out["action"].numpy(), [[0.0, -0.5, 0.0, -0.5, -1.0, 1.0, 0.25]], atol=1e-6)
    np.testing.assert_allclose(out["proprio"].numpy(), [[0.0, -0.5, 0.0, -0.5, -1.0, 1.0, -0.5]], atol=1e-6)
