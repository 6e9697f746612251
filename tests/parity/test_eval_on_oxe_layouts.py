"""eval.py on a miniature Open X-Embodiment mixture: registered datasets written in their raw RLDS layouts
(fractal20220817_data, kuka and, evaluation only, ucsd_pick_and_place), plus the real BridgeData V2 sample when
shared/data has it; a tiny MoS-VLA trained on them with normalised actions.

The streamed evaluation equals the in-memory one, every split is larger than eval.max_val_samples, and the
OpenVLA rows (the tiny random OpenVLA of the parity tests) agree with the PyTorch reference's predict_action
on the same frames."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from mosvla_jax.data.loading import dataset_statistics_for
from mosvla_jax.data.world.generate import write_tokenizer
from mosvla_jax.data.world.labs import lab
from mosvla_jax.evaluation.evaluate import evaluate_runs
from mosvla_jax.evaluation.openvla_rows import scored_openvla_frames, to_run_space
from mosvla_jax.policy.openvla import PretrainedPolicy
from mosvla_jax.training.loop import train
from tests.conftest import small_config
from tests.data.oxe.cases_ood import ucsd_pick_and_place
from tests.data.oxe.cases_rt import fractal, kuka
from tests.data.oxe.raw_rlds import write_rlds
from tests.data.test_bridge_and_statistics import BRIDGE
from tests.parity.conftest import Parity
from tests.parity.test_policy import reference_normalized_action

pytestmark = pytest.mark.slow  # trains a model, PyTorch reference

EPISODES = 24  # train[:95%] / train[95%:]: one val episode (5 frames) per raw dataset
MAX_VAL = 4  # below every val split (5 frames at least), so the cap is used everywhere


@pytest.fixture(scope="module")
def mixture_run(tmp_path_factory) -> dict:
    """The written mixture and a 16-step MoS-VLA run on it: {"config", "workdir", "names", "held_out"}."""
    root = tmp_path_factory.mktemp("oxe_layouts")
    cases = {"training": [fractal(), kuka()], "held_out": [ucsd_pick_and_place()]}
    for case in cases["training"] + cases["held_out"]:
        write_rlds(root, case.name, case.steps, case.T, case.metadata, case.version, episodes=EPISODES)
    workdir = root / "run"
    config = small_config("mos_vla", root, workdir)
    write_tokenizer(root, config.data.tokenizer_vocab_size)
    datasets = {case.name: lab() for case in cases["training"]}
    if (BRIDGE / "bridge_dataset").is_dir():
        shutil.copytree(BRIDGE / "bridge_dataset", root / "bridge_dataset")
        datasets["bridge_dataset"] = lab(weight=2.0)
    held_out = [case.name for case in cases["held_out"]]
    config.data.datasets = {**datasets, **{name: lab(held_out=True, weight=0.0) for name in held_out}}
    config.data.normalize_actions = True
    config.data.max_prompt_tokens = 160
    config.data.statistics_cache = str(root / "statistics")
    config.train.steps = 16
    config.train.learning_rate = 1e-4  # the default 1e-3 overshoots on these few, repeated frames
    config.train.checkpoint_every = 16
    config.train.log_every = 8
    config.calibration.every = 8
    config.calibration.buffer_size = 32
    config.eval.sample_counts = (8, 32)
    config.eval.demo_counts = (1,)
    config.eval.draws = 3
    config.eval.sample_draws = 2
    config.eval.one_shot_min_steps = 1
    config.eval.max_val_samples = MAX_VAL
    train(config)
    return {"config": config, "workdir": str(workdir), "names": sorted(config.data.datasets), "held_out": held_out}


def test_streamed_evaluation_equals_the_in_memory_one_on_oxe_layouts(mixture_run):
    """Every MoS-VLA row, training and unseen datasets, sample sets and one-shot, is the same from both sources;
    the real datasets' one-shot draws are scored on the whole (capped) val split."""
    memory = evaluate_runs([mixture_run["workdir"]], ("samples", "one_shot"), source="memory").rows
    stream = evaluate_runs([mixture_run["workdir"]], ("samples", "one_shot"), source="stream").rows
    assert {r.dataset for r in stream} == set(mixture_run["names"])
    assert {r.dataset for r in stream if r.held_out} == set(mixture_run["held_out"])
    fits = len(dict.fromkeys((mixture_run["config"].eval.fit, *mixture_run["config"].eval.ablation_fits)))
    assert len(memory) == len(stream) == 3 * fits * len(mixture_run["names"])  # one_shot, samples8, samples32
    for want, got in zip(memory, stream, strict=True):
        assert (want.dataset, want.calibration, want.num_calib) == (got.dataset, got.calibration, got.num_calib)
        np.testing.assert_allclose([got.l1, got.relative_residual], [want.l1, want.relative_residual], rtol=1e-4)


def test_openvla_rows_match_the_pytorch_reference_on_oxe_layouts(mixture_run, parity: Parity):
    """eval's "openvla" row of each dataset is the mean L1 of the PyTorch reference's predict_action on the
    MAX_VAL scored frames (un-normalised with the dataset's own statistics, which the checkpoint lacks, and
    normalised like the targets)."""
    result = evaluate_runs([mixture_run["workdir"]], ("samples",), source="stream", openvla=parity.converted)
    rows = {r.dataset: r for r in result.rows if r.method == "openvla"}
    assert set(rows) == set(mixture_run["names"])
    policy = PretrainedPolicy.load(parity.converted)
    config = mixture_run["config"]
    for name, row in rows.items():
        frames = scored_openvla_frames(config, policy, name)
        assert len(frames) == MAX_VAL
        instructions = [frames.instructions[p] for p in frames.prompt_ids]
        reference = np.stack(
            [reference_normalized_action(parity, policy, frames.images[i], instructions[i]) for i in range(MAX_VAL)]
        )
        own = dataset_statistics_for(config, [name])[name]
        expected = to_run_space(reference, own["action"], own, normalizes=True)
        assert row.l1 == pytest.approx(float(np.mean(np.abs(expected - frames.actions))), rel=1e-4, abs=1e-6), name
    assert Path(parity.converted).is_dir()
