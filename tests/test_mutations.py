"""Mutation check: each deliberate bug below, injected alone into a copy of the package, must make at least one
of the tests named for it fail. A test that still passes on its mutant cannot catch the bug it is named for.

Only each mutant's own tests run (in a subprocess, on the copy), so the whole check takes a few minutes.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REUSE_DATA_DIR, REUSE_TRAINED_RUNS
from tests.import_closure import imported_modules, module_name

pytestmark = pytest.mark.slow  # reruns tests on mutated copies of the code

ROOT = Path(__file__).resolve().parents[1]
COPIED = ("mosvla_jax", "configs", "tests", "pyproject.toml", "train.py", "eval.py")


@dataclasses.dataclass(frozen=True)
class Mutant:
    """`old` (found exactly once in `path`) replaced by `new`; `tests` are pytest node ids that must fail."""

    name: str
    path: str
    old: str
    new: str
    tests: tuple[str, ...]


MIXED_BATCH = "tests/policy/test_mixed_batches.py::test_each_row_of_a_mixed_batch_is_that_row_acted_alone"
MIXED_REQUESTS = "tests/serving/test_mixed_requests.py::test_each_robot_gets_the_action_of_its_own_request"
MIXED_ROLLOUTS = (
    "tests/evaluation/test_mixed_rollouts.py::test_each_episode_of_a_mixed_lockstep_rollout_is_that_episode_alone"
)
MIXED_TABLE_FIT = "tests/training/test_mixed_calibration.py::test_each_row_of_a_table_fit_is_that_dataset_fitted_alone"
MIXED_EVALUATION = (
    "tests/evaluation/test_mixed_evaluation.py::"
    "test_each_dataset_and_run_of_an_evaluation_is_that_dataset_and_that_run_evaluated_alone"
)
MIXED_OPENVLA = (
    "tests/policy/test_mixed_openvla_batches.py::test_each_row_of_a_mixed_openvla_batch_is_that_row_predicted_alone"
)

MUTANTS = (
    Mutant(
        "gram term subtracted",
        "mosvla_jax/training/step.py",
        "loss = action_loss + gram_weight * gram",
        "loss = action_loss - gram_weight * gram",
        ("tests/training/test_loss_terms.py::test_gram_term_adds_with_its_weight",),
    ),
    Mutant(
        "gram pulled to minus the identity",
        "mosvla_jax/skills/gram.py",
        "jnp.sum((gram - jnp.eye(gram.shape[0], dtype=gram.dtype)) ** 2)",
        "jnp.sum((gram + jnp.eye(gram.shape[0], dtype=gram.dtype)) ** 2)",
        ("tests/skills/test_combine_and_gram.py::test_gram_gradient_matches_finite_differences_and_descends",),
    ),
    Mutant(
        "LoRA scale alpha * r",
        "mosvla_jax/models/lora.py",
        "self.scale = alpha / rank",
        "self.scale = alpha * rank",
        ("tests/models/test_lora.py::test_lora_layer_is_the_base_plus_alpha_over_rank_times_the_factors",),
    ),
    Mutant(
        "every sample uses dataset 0's coefficients",
        "mosvla_jax/training/step.py",
        "alpha = jax.lax.stop_gradient(coefficients)[batch.dataset_id]",
        "alpha = jax.lax.stop_gradient(coefficients)[jnp.zeros_like(batch.dataset_id)]",
        ("tests/training/test_loss_terms.py::test_each_sample_uses_its_own_datasets_row",),
    ),
    Mutant(
        "the coefficient table is trained",
        "mosvla_jax/training/step.py",
        "alpha = jax.lax.stop_gradient(coefficients)[batch.dataset_id]",
        "alpha = coefficients[batch.dataset_id]",
        ("tests/training/test_loss_terms.py::test_the_frozen_table_gets_no_gradient",),
    ),
    Mutant(
        "BOUNDS_Q99 maps to [0, 1]",
        "mosvla_jax/data/pipeline/statistics.py",
        "scaled = xp.clip(2 * (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1)",
        "scaled = xp.clip((x - q01) / (q99 - q01 + 1e-8), -1, 1)",
        (
            "tests/data/test_bridge_and_statistics.py::test_bounds_q99_forward_by_hand",
            "tests/data/test_bridge_and_statistics.py::test_pipeline_normalises_actions_and_proprio_by_hand",
        ),
    ),
    Mutant(
        "the gripper is normalised too",
        "mosvla_jax/data/pipeline/statistics.py",
        "EEF_POS_MASK = np.array([True] * 6 + [False])",
        "EEF_POS_MASK = np.array([True] * 7)",
        ("tests/data/test_bridge_and_statistics.py::test_bounds_q99_forward_by_hand",),
    ),
    Mutant(
        "frames tagged with the wrong dataset",
        "mosvla_jax/data/mixture.py",
        "parts.append(self.frame_sets[d].batch(indices, int(d)))",
        "parts.append(self.frame_sets[d].batch(indices, int(d + 1) % len(self.frame_sets)))",
        ("tests/data/test_frames_and_sampling.py::test_every_sampled_frame_carries_its_own_datasets_id",),
    ),
    Mutant(
        "the demonstration ignores its task",
        "mosvla_jax/evaluation/adaptation.py",
        "of_task = np.flatnonzero(np.asarray(tasks) == task)",
        "of_task = np.arange(len(tasks))",
        ("tests/evaluation/test_calibration_draws.py",),
    ),
    Mutant(
        "a resumed run starts again from step 0",
        "mosvla_jax/training/loop.py",
        "TrainState(abstract.graphdef, restored.state), restored.step\n",
        "TrainState(abstract.graphdef, restored.state), 0\n",
        ("tests/training/test_run_safety.py::test_a_resumed_run_trains_only_the_steps_after_its_checkpoint",),
    ),
    Mutant(
        "noisy demonstrations executed as labelled",
        "mosvla_jax/data/world/scene.py",
        "executed[:3] = np.clip(executed[:3] + rng.normal(0.0, execution_noise, size=3), -1.0, 1.0)",
        "executed[:3] = np.clip(executed[:3] + 0.0 * rng.normal(0.0, execution_noise, size=3), -1.0, 1.0)",
        ("tests/data/test_scene.py::test_execution_noise_labels_the_corrective_action_in_the_states_reached",),
    ),
    Mutant(
        "the wrist camera ignores the gripper's height",
        "mosvla_jax/data/world/scene.py",
        "return (TRAVEL_Z + view.camera_height) / max(world.gripper[2] + view.camera_height - height, 1e-3)",
        "return 1.0",
        ("tests/data/test_scene.py::test_perspective_gripper_camera_magnifies_the_table_as_it_descends",),
    ),
    Mutant(
        "the memory source ignores config.data.augment",
        "mosvla_jax/training/data_source.py",
        "        if self.augment:\n",
        "        if False:\n",
        ("tests/training/test_memory_augment.py::test_memory_source_augments_reproducibly_and_only_the_pixels",),
    ),
    Mutant(
        "every row of a forward on the first row's instruction",
        "mosvla_jax/policy/policy.py",
        "rows = np.array([prompts.index(i) for i in instructions])",
        "rows = np.array([prompts.index(instructions[0]) for i in instructions])",
        (MIXED_REQUESTS,),
    ),
    Mutant(
        "every row un-normalised with the first row's statistics",
        "mosvla_jax/policy/policy.py",
        "for row, stats in enumerate(statistics or []):",
        "for row, stats in enumerate([(statistics or [None])[0]] * len(statistics or [])):",
        (MIXED_BATCH,),
    ),
    Mutant(
        "every episode of a lockstep rollout acts with the first episode's coefficients",
        "mosvla_jax/evaluation/closed_loop_eval.py",
        "coefficients = np.stack([alphas[id(w)] for w in worlds])",
        "coefficients = np.stack([alphas[id(worlds[0])] for w in worlds])",
        (MIXED_ROLLOUTS,),
    ),
    Mutant(
        "the OpenVLA decode reads its first logits at the padded length, not each row's last prompt token",
        "mosvla_jax/models/token_actions.py",
        "last = S - 1 - jnp.argmax(valid[:, ::-1], axis=1)",
        "last = jnp.full((B,), S - 1)",
        (MIXED_OPENVLA,),
    ),
    Mutant(
        "every dataset of a calibration fit reads dataset 0's rows",
        "mosvla_jax/training/calibration.py",
        "[rows_of(d) for d in datasets],",
        "[rows_of(datasets[0]) for d in datasets],",
        (MIXED_TABLE_FIT,),
    ),
    Mutant(
        "every run's rows of an evaluation labelled as the first run",
        "mosvla_jax/evaluation/evaluate.py",
        "rows.append(dataclasses.replace(result_row(name, held_out, run.method, result), run=label))",
        "rows.append(dataclasses.replace(result_row(name, held_out, run.method, result), run=labels[0]))",
        (MIXED_EVALUATION,),
    ),
    Mutant(
        "a checkpoint's digest compares sizes only",
        "mosvla_jax/file_digest.py",
        'if sha256 != expected[name].get("sha256"):',
        "if False:",
        ("tests/training/test_checkpoint_integrity.py::test_a_digest_finds_any_change_to_any_file",),
    ),
    Mutant(
        "a grown model combines its old and new functions in one sum",
        "mosvla_jax/policy/policy.py",
        "return np.where(uses_new[:, None], old + new, old)",
        "return np.asarray(combine(coefficients, basis), np.float32)",
        ("tests/growing/test_grow_units.py::test_rows_without_new_coefficients_combine_bit_for_bit_as_the_parent",),
    ),
    Mutant(
        "a grown run restores onto another parent",
        "mosvla_jax/growing/grown_run.py",
        "if parent_run.model_id != growth.parent_model_id:",
        "if False:",
        ("tests/growing/test_grow.py::test_a_changed_byte_or_another_parent_is_refused",),
    ),
)


def _mutated_copy(mutant: Mutant, folder: Path) -> Path:
    for name in COPIED:
        source = ROOT / name
        if source.is_dir():
            shutil.copytree(source, folder / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy(source, folder / name)
    target = folder / mutant.path
    text = target.read_text()
    assert text.count(mutant.old) == 1, f"{mutant.name}: the code to mutate is not in {mutant.path} exactly once"
    target.write_text(text.replace(mutant.old, mutant.new))
    return folder


GENERATOR, TRAINING = "mosvla_jax.data.world.generate", "mosvla_jax.training.loop"


def _fixtures_named(mutant: Mutant) -> set[str]:
    """Which of the shared session fixtures ("data_dir", "trained_runs") the mutant's test files or the conftest
    files above them name (a superset of what its tests use)."""
    texts = []
    for test in mutant.tests:
        path = ROOT / test.split("::")[0]
        texts.append(path.read_text())
        # the conftest files between the test file and tests/ (tests/conftest.py defines the fixtures, not uses them)
        folders = [
            folder for folder in path.parents if folder.is_relative_to(ROOT / "tests") and folder != ROOT / "tests"
        ]
        texts += [(folder / "conftest.py").read_text() for folder in folders if (folder / "conftest.py").is_file()]
    return {name for name in ("data_dir", "trained_runs") if any(name in text for text in texts)}


def _reuse(mutant: Mutant, request: pytest.FixtureRequest, folder: Path) -> dict[str, str]:
    """The environment that hands the mutant's tests copies (in `folder`, so nothing the mutant writes reaches the
    other tests) of this run's generated labs and short trained runs where the mutant cannot change them: its
    module is not among those the generator (for the labs) or the generator and the training (for the runs)
    import. Everything else the mutant's tests build again on the mutated copy."""
    module, named = module_name(mutant.path), _fixtures_named(mutant)
    if not named or module in imported_modules(GENERATOR):
        return {}
    data = shutil.copytree(request.getfixturevalue("data_dir"), folder / "data")
    env = {REUSE_DATA_DIR: str(data)}
    if "trained_runs" in named and module not in imported_modules(TRAINING):
        runs = request.getfixturevalue("trained_runs")
        copies = {m: shutil.copytree(Path(runs[m]["workdir"]).parent, folder / f"trained_{m}") for m in runs}
        env[REUSE_TRAINED_RUNS] = json.dumps({m: str(copy) for m, copy in copies.items()})
    return env


@pytest.mark.parametrize("mutant", MUTANTS, ids=[m.name for m in MUTANTS])
def test_the_tests_named_for_a_bug_catch_it(mutant: Mutant, tmp_path: Path, request: pytest.FixtureRequest) -> None:
    copy = _mutated_copy(mutant, tmp_path / "repo")
    # One subprocess checks that the copy comes first on sys.path (pytest's pythonpath = ["."] puts it ahead of
    # the editable install; exit 99 if not), then runs the mutant's tests. The timing records of an outer run
    # (tests/suite_timing.py) are not the mutant's to write.
    env = {key: value for key, value in os.environ.items() if key != "MOSVLA_SUITE_TIMING"} | _reuse(
        mutant, request, tmp_path / "reused"
    )
    arguments = ["-q", "-x", "-p", "no:cacheprovider", "--hypothesis-profile", "mutation_check", *mutant.tests]
    script = (
        "import sys, mosvla_jax, pytest\n"
        f"if not mosvla_jax.__file__.startswith({str(copy)!r}):\n"
        "    print('not the mutated copy:', mosvla_jax.__file__); sys.exit(99)\n"
        f"sys.exit(int(pytest.main({arguments!r})))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", script], cwd=copy, env=env, capture_output=True, text=True, timeout=900
    )
    assert result.returncode == 1, (
        f"{mutant.name}: expected a test failure (exit 1), got exit {result.returncode}\n{result.stdout[-3000:]}"
    )
    assert "failed" in result.stdout.splitlines()[-1]
