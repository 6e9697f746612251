"""OpenVLA's rows of the L1 table (evaluation.openvla_rows) against OpenVLA's predict_action written out in
PyTorch, on the same scored val frames of a generated lab, with the tiny random OpenVLA of the parity tests."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from mosvla_jax.data.loading import dataset_statistics_for
from mosvla_jax.data.pipeline.statistics import EEF_POS_MASK, unnormalize_bounds_q99
from mosvla_jax.evaluation.openvla_rows import openvla_predictions, openvla_row, scored_openvla_frames, to_run_space
from mosvla_jax.policy.openvla import PretrainedPolicy
from tests.parity.conftest import Parity
from tests.parity.test_policy import reference_normalized_action

pytestmark = pytest.mark.slow  # PyTorch reference models

LAB = "lab_rot000_g10"


def test_openvla_rows_match_the_pytorch_reference_on_the_scored_frames(parity: Parity, trained_runs) -> None:
    """The row's L1 is the PyTorch reference's predict_action (un-normalised with the lab's own statistics: the
    checkpoint has none for it) against the targets, on the frames MoS-VLA's rows score; batches of 8 over
    12 frames also check the padded last batch."""
    config = copy.deepcopy(trained_runs["mos_vla"]["config"])
    config.eval.max_val_samples = 12
    policy = PretrainedPolicy.load(parity.converted)
    frames = scored_openvla_frames(config, policy, LAB)
    assert len(frames) == 12  # a seeded subset of the larger val split ...
    assert frames.num_episodes > 1  # ... drawn over several episodes
    own = dataset_statistics_for(config, [LAB])[LAB]["action"]
    instructions = [frames.instructions[p] for p in frames.prompt_ids]
    reference = np.stack(
        [reference_normalized_action(parity, policy, frames.images[i], instructions[i]) for i in range(len(frames))]
    )
    expected = unnormalize_bounds_q99(reference, own, EEF_POS_MASK)  # the tiny config trains on raw actions
    expected[:, 6] = np.clip(expected[:, 6], 0.0, 1.0)
    predictions, targets, origin = openvla_predictions(policy, config, LAB, batch_size=8, progress=False)
    assert origin == "dataset"
    np.testing.assert_allclose(predictions, expected, atol=1e-5)
    np.testing.assert_array_equal(targets, frames.actions)
    row = openvla_row(policy, config, LAB, held_out=False, batch_size=8)
    assert (row.method, row.calibration, row.num_calib) == ("openvla", "none", 0)
    assert row.l1 == pytest.approx(float(np.mean(np.abs(expected - frames.actions))), rel=1e-5)


def test_openvla_actions_are_brought_into_the_normalised_space_by_hand() -> None:
    """Un-normalised with the checkpoint's q01/q99, normalised with the dataset's own, gripper clipped to [0, 1]:
    a bin centre of 0 is the checkpoint's mid-range, which is the dataset's q99 on dim 0 (so 1) and its q01 on
    dim 1 (so -1)."""
    checkpoint = {"q01": [0.0, 0.0, -1, -1, -1, -1, 0.0], "q99": [2.0, 2.0, 1, 1, 1, 1, 1.0]}
    own = {
        "action": {
            "q01": [0.0, 1.0, -1, -1, -1, -1, 0.0],
            "q99": [1.0, 3.0, 1, 1, 1, 1, 1.0],
            "min": [-1.0] * 7,
            "max": [4.0] * 7,
            "mask": EEF_POS_MASK.tolist(),
        }
    }
    normalized = np.array([[0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 1.2]], np.float32)
    out = to_run_space(normalized, checkpoint, own, normalizes=True)
    np.testing.assert_allclose(out, [[1.0, -1.0, 0.5, 0.0, 0.0, 0.0, 1.0]], atol=1e-6)
    raw = to_run_space(normalized, checkpoint, own, normalizes=False)
    np.testing.assert_allclose(raw, [[1.0, 1.0, 0.5, 0.0, 0.0, 0.0, 1.0]], atol=1e-6)
