"""Growing a trained run: old skills act bit for bit, the grown run round-trips through its folder and refuses
changed bytes or another parent, the new functions explain the new setting, and bad input gets one error.

One growth (short: 60 steps on 3 demonstrations of heldout_mirror) is shared by the module.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from mosvla_jax import MoSVLAPolicy, Skill
from mosvla_jax.errors import CheckpointError, InvalidInputError
from mosvla_jax.growing.finetune import FinetuneSettings, finetune_policy
from mosvla_jax.growing.grown_run import GROWN_FILE, HEAD_FOLDER
from mosvla_jax.growing.new_head import GrowSettings
from mosvla_jax.growing.world_demonstrations import expert_demonstrations

pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("ignore::mosvla_jax.policy.policy.PoorFitWarning")]

SETTINGS = GrowSettings(augment_copies=1)  # the defaults but the augmented copies (8)


@pytest.fixture(scope="module")
def parent(trained_runs) -> MoSVLAPolicy:
    return MoSVLAPolicy.load(trained_runs["mos_vla"]["workdir"])


def _demos(policy: MoSVLAPolicy, name: str, count: int, seed: int, setting: str | None = None):
    config = policy.config
    return expert_demonstrations(
        config.data.datasets[name], config.data.generator, int(config.data.image_size), count, seed, setting or name
    )


@pytest.fixture(scope="module")
def grown(parent, tmp_path_factory) -> tuple[MoSVLAPolicy, Path, list]:
    demos = _demos(parent, "heldout_mirror", 3, seed=0)
    folder = tmp_path_factory.mktemp("grow") / "grown"
    return parent.grow(demos, folder, SETTINGS, progress=False), folder, demos


def _frames(policy: MoSVLAPolicy, seed: int = 3):
    demos = _demos(policy, "lab_rot090_g10_inv", 2, seed=seed)
    images = np.concatenate([d.images for d in demos])
    return images, [d.instruction for d in demos for _ in d.images]


def test_every_old_skill_acts_bit_for_bit_through_the_grown_model(parent, grown, tmp_path) -> None:
    policy, _, _ = grown
    images, instructions = _frames(parent)
    assert policy.num_basis == parent.num_basis + SETTINGS.new_basis
    for name in parent.datasets:
        before, after = parent.act(images, instructions, name), policy.act(images, instructions, name)
        assert np.array_equal(before.view(np.uint32), after.view(np.uint32)), name
    # a skill file of the parent: it loads into the grown model zero-padded, and acts as it did
    demo = _demos(parent, "heldout_rot45", 1, seed=7)[0]
    skill = parent.adapt(images=demo.images, instruction=demo.instruction, actions=demo.actions)
    path = skill.save(tmp_path / "rot45.json")
    lifted = policy.load_skill(path)
    assert lifted.model_id == policy.model_id
    np.testing.assert_array_equal(lifted.coefficients[: parent.num_basis], skill.coefficients)
    assert np.all(lifted.coefficients[parent.num_basis :] == 0)
    for acting in (skill, lifted):
        after = policy.act(images, instructions, acting)
        assert np.array_equal(parent.act(images, instructions, skill).view(np.uint32), after.view(np.uint32))


def test_mixed_rows_of_old_and_new_skills_each_act_as_alone(parent, grown) -> None:
    policy, _, _ = grown
    images, instructions = _frames(parent, seed=4)
    rows = len(images)
    names = [*parent.datasets, "heldout_mirror"]
    skills = [names[i % len(names)] for i in range(rows)]
    together = policy.act(images, instructions, skills)
    for row in range(rows):
        alone = policy.act(images[row : row + 1], instructions[row : row + 1], skills[row])
        np.testing.assert_allclose(together[row], alone[0], rtol=1e-5, atol=1e-5)
        if skills[row] in parent.datasets:  # and an old skill's row, in the mixed batch, is the parent's row
            np.testing.assert_allclose(
                together[row], parent.act(images[row : row + 1], instructions[row : row + 1], skills[row])[0],
                rtol=1e-5, atol=1e-5,
            )  # fmt: skip


def test_the_grown_run_reloads_as_the_same_model_and_records_its_lineage(parent, grown) -> None:
    policy, folder, _ = grown
    reloaded = MoSVLAPolicy.load(folder)
    assert reloaded.model_id == policy.model_id != parent.model_id
    assert reloaded.datasets == [*parent.datasets, "heldout_mirror"]
    np.testing.assert_array_equal(reloaded.coefficients, policy.coefficients)
    np.testing.assert_array_equal(
        reloaded.coefficients[: len(parent.datasets), : parent.num_basis], parent.coefficients
    )
    images, instructions = _frames(parent)
    np.testing.assert_array_equal(
        reloaded.basis_outputs(images, instructions), policy.basis_outputs(images, instructions)
    )
    record = json.loads((folder / GROWN_FILE).read_text())
    assert record["parent_model_id"] == parent.model_id
    assert record["demonstrations"]["count"] == 3
    assert record["settings"] == ["heldout_mirror"]
    assert record["grow"]["new_basis"] == SETTINGS.new_basis
    # a skill of the grown model does not load into the parent
    with pytest.raises(InvalidInputError, match="fitted for model"):
        parent.check_skill(policy.dataset_skill("heldout_mirror"))


def test_the_new_functions_explain_the_new_setting(parent, grown) -> None:
    """The L1 fit over the grown basis leaves clearly less of the new setting's demonstrations unexplained than the
    best fit of the old span (which the grown basis contains: with an untrained new function they would tie)."""
    policy, _, demos = grown
    residuals = {}
    for label, model in (("parent", parent), ("grown", policy)):
        fits = [model.adapt(images=d.images, instruction=d.instruction, actions=d.actions, fit="lad") for d in demos]
        residuals[label] = np.mean([f.relative_residual for f in fits])
    # measured on the 80-step test run: 0.472 -> 0.445 (the make-run model's mirror: benchmarks/README.md)
    assert residuals["grown"] < 0.97 * residuals["parent"], residuals


def test_a_changed_byte_or_another_parent_is_refused(trained_runs, grown, tmp_path) -> None:
    _, folder, _ = grown
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)
    target = max((p for p in (copy / HEAD_FOLDER).rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0x10
    target.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="changed after it was written"):
        MoSVLAPolicy.load(copy)
    with pytest.raises(CheckpointError, match="grew from model"):
        MoSVLAPolicy.load(folder, parent=trained_runs["baseline"]["workdir"])


def test_bad_growth_gets_one_error(parent, grown, trained_runs, tmp_path) -> None:
    policy, folder, demos = grown
    cases = [
        (lambda: parent.grow(demos, folder), "exists already"),
        (lambda: policy.grow(demos, tmp_path / "again"), "grown already"),
        (lambda: MoSVLAPolicy.load(trained_runs["baseline"]["workdir"]).grow(demos, tmp_path / "b"), "baseline"),
        (lambda: parent.grow(_demos(parent, "lab_rot000_g10", 1, 0), tmp_path / "c"), "training datasets"),
        (lambda: parent.grow(demos, tmp_path / "d", new_basis=0), "new_basis must be >= 1"),
        (lambda: parent.grow(demos, tmp_path / "e", news_basis=2), "fields are those of GrowSettings"),
        (lambda: parent.grow(demos, tmp_path / "f", SETTINGS, steps=3), "either settings"),
    ]
    for call, message in cases:
        with pytest.raises(InvalidInputError, match=message):
            call()
    assert not any(p.name != "rot45.json" for p in tmp_path.iterdir())  # nothing half-written


def test_fine_tuning_the_baseline_changes_a_copy_and_leaves_the_run_as_it_was(trained_runs, grown) -> None:
    baseline = MoSVLAPolicy.load(trained_runs["baseline"]["workdir"])
    _, _, demos = grown
    images, instructions = _frames(baseline)
    before = baseline.act(images, instructions)
    for rank in (0, 2):
        tuned, seconds = finetune_policy(
            baseline, demos, FinetuneSettings(steps=3, batch_size=8, augment_copies=0, lora_rank=rank), progress=False
        )
        assert seconds > 0
        assert tuned.model_id != baseline.model_id
        assert not np.allclose(tuned.act(images, instructions), before)
        np.testing.assert_array_equal(baseline.act(images, instructions), before)
    with pytest.raises(InvalidInputError, match="run of one head"):
        finetune_policy(MoSVLAPolicy.load(trained_runs["mos_vla"]["workdir"]), demos, FinetuneSettings(steps=1))


def test_a_skill_of_another_model_is_refused_with_the_lineage_named(grown) -> None:
    policy, _, _ = grown
    stranger = Skill(model_id="0123456789abcdef", coefficients=np.zeros(policy.num_basis, np.float32))
    with pytest.raises(InvalidInputError, match="nor for the model it grew from"):
        policy.check_skill(stranger)
    short = Skill(model_id=policy.run.lineage[0], coefficients=np.zeros(policy.num_basis, np.float32))
    with pytest.raises(InvalidInputError, match=f"k={policy.run.parent_num_basis}"):
        policy.check_skill(short)
