"""Streamed evaluation (config.data.source="stream"): the same seeded frames and rows as the in-memory path on
small data, and only the picked frames ever decoded, so memory stays bounded on a split larger than
eval.max_val_samples."""

from __future__ import annotations

import numpy as np
import pytest

from mosvla_jax.data.loading import load_split
from mosvla_jax.evaluation import l1_table
from mosvla_jax.evaluation.adaptation import CalibrationSet
from mosvla_jax.evaluation.evaluate import evaluate_runs
from mosvla_jax.evaluation.l1_table import LabBasis
from mosvla_jax.policy import MoSVLAPolicy

LABS = ["lab_rot000_g10", "heldout_rot45"]


@pytest.mark.slow
def test_streamed_evaluation_equals_the_in_memory_one(trained_runs):
    """Every results.csv row (MoS-VLA's sample and demonstration sets, the baseline's) is the same whether the
    splits are held in memory or only their picks are streamed."""
    workdirs = [trained_runs[m]["config"].workdir for m in ("mos_vla", "baseline")]
    memory = evaluate_runs(workdirs, ("samples", "one_shot"), LABS, source="memory").rows
    stream = evaluate_runs(workdirs, ("samples", "one_shot"), LABS, source="stream").rows
    assert len(memory) == len(stream) > 2 * len(LABS)
    for want, got in zip(memory, stream, strict=True):
        key = (want.dataset, want.run, want.calibration, want.fit, want.num_calib, want.draws)
        assert key == (got.dataset, got.run, got.calibration, got.fit, got.num_calib, got.draws)
        np.testing.assert_allclose(
            [got.l1, got.l1_q25, got.l1_q75, got.relative_residual],
            [want.l1, want.l1_q25, want.l1_q75, want.relative_residual],
            rtol=1e-4,
            atol=1e-6,
            err_msg=str(key),
        )


@pytest.mark.slow  # it acts through the shared short trained runs (tests/conftest.py)
def test_streamed_lab_decodes_only_the_picked_frames(trained_runs, monkeypatch):
    """On a lab whose val split is larger than eval.max_val_samples, the streamed lab decodes the scored val
    frames and the frames its draws pick, never a whole split: what it holds is bounded by the picks and the
    cap, not by the dataset's size (the index of every frame it keeps is one int per frame, no image)."""
    run = MoSVLAPolicy.load(trained_runs["mos_vla"]["config"].workdir)
    run.config.eval.max_val_samples = 32
    name = LABS[0]
    train, val = (load_split(run.config, [name], split)[0] for split in ("train", "val"))
    assert len(val) > 4 * run.config.eval.max_val_samples
    decoded: list[tuple[str, int]] = []
    real_load = l1_table.load_frames

    def spy(config, dataset, split, frames=None, statistics=None, lengths=None):
        assert frames is not None, f"the whole {split} split was loaded"
        out = real_load(config, dataset, split, frames, statistics, lengths)
        decoded.append((split, len(out)))
        return out

    monkeypatch.setattr(l1_table, "load_frames", spy)
    plan = [(CalibrationSet(samples=16), 2), (CalibrationSet(demos=1), 3)]
    lab = LabBasis.stream(run, name, plan)
    assert dict(decoded)["val"] == len(lab.val_actions) == 32
    longest = int(np.bincount(train.episode_ids).max())
    assert dict(decoded)["train"] <= 2 * 16 + 3 * longest < len(train)
    assert len(lab.train_episode_ids) == len(train)  # the index covers every frame, without its image
    assert len(lab.train_basis) == dict(decoded)["train"]
    memory = LabBasis.compute(run, train, val)
    np.testing.assert_allclose(lab.val_basis, memory.val_basis, rtol=1e-5, atol=1e-6)  # the same 32 frames
