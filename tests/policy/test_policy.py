"""MoSVLAPolicy on the short trained runs: adapt equals the evaluation's fit, act equals alpha . g(s), skills
round-trip through a file and refuse another model, and every bad input gets one clear error."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mosvla_jax import MoSVLAPolicy, PoorFitWarning, Skill
from mosvla_jax.data.loading import load_split
from mosvla_jax.data.pipeline.statistics import unnormalize_bounds_q99
from mosvla_jax.data.samples import one_shot_indices
from mosvla_jax.errors import InvalidInputError, UnknownDatasetError
from mosvla_jax.policy.policy import bucket, forward_batches
from mosvla_jax.skills import combine
from mosvla_jax.skills.fits import fit_alpha

LAB = "heldout_rot45"
# the 80-step fixture model fits real demonstrations poorly (relative residual ~0.9, against 0.15-0.3 for the make-run
# model), so adapt warns on them; test_a_demo_outside_the_span_warns checks the warning itself
# slow: it acts through the shared short trained runs (tests/conftest.py), ~2 min to train: make test runs it
pytestmark = [
    pytest.mark.slow,
    pytest.mark.filterwarnings("ignore::mosvla_jax.policy.policy.PoorFitWarning"),
]


@pytest.fixture(scope="module")
def policies(trained_runs):
    return {m: MoSVLAPolicy.load(trained_runs[m]["workdir"]) for m in ("mos_vla", "baseline")}


@pytest.fixture(scope="module")
def demo(policies):
    """One whole training episode of a held-out lab: (images (T, S, S, 3) uint8, instruction, actions (T, 7))."""
    frames = load_split(policies["mos_vla"].config, [LAB], "train")[0]
    steps = one_shot_indices(frames, seed=0)
    instruction = frames.instructions[frames.prompt_ids[steps[0]]]
    return frames.images[steps], instruction, frames.actions[steps], frames, steps


def test_model_ids_name_the_checkpoint(policies, trained_runs):
    mos, baseline = policies["mos_vla"], policies["baseline"]
    assert len(mos.model_id) == 16
    assert mos.model_id != baseline.model_id
    assert MoSVLAPolicy.load(trained_runs["mos_vla"]["workdir"]).model_id == mos.model_id
    older = Path(trained_runs["mos_vla"]["workdir"]) / "checkpoints" / "40"  # checkpoint_every 40 of 80 steps
    assert MoSVLAPolicy.load(older).run.step == 40
    assert MoSVLAPolicy.load(older).model_id != mos.model_id


def test_adapt_is_the_evaluations_fit_and_act_combines_it(policies, demo):
    policy = policies["mos_vla"]
    images, instruction, actions, frames, steps = demo
    skill = policy.adapt(images=images, instruction=instruction, actions=actions)
    assert skill.samples == len(steps)
    assert skill.model_id == policy.model_id
    assert skill.fit == policy.config.eval.fit
    assert skill.solver == policy.config.calibration.solver
    assert skill.forward_s > 0
    assert skill.solve_s > 0
    basis = policy.frame_basis(frames, steps)  # the evaluation's forward of the same frames
    expected, residual = fit_alpha(
        basis,
        actions,
        np.ones(len(steps), bool),
        skill.fit,
        policy.coefficients,
        policy.config.eval.prior_weight,
        skill.solver,
    )
    # the same LP on basis outputs of other batch shapes (float32 sums in another order)
    np.testing.assert_allclose(skill.coefficients, expected, atol=1e-4)
    assert skill.relative_residual == pytest.approx(residual, abs=1e-4)

    acted = policy.act(images[:5], [instruction] * 5, skill)
    assert acted.shape == (5, 7)
    assert acted.dtype == np.float32
    np.testing.assert_allclose(acted, combine(skill.coefficients, basis[:5]), atol=1e-5)


def test_each_row_acts_with_its_own_skill(policies, demo):
    policy = policies["mos_vla"]
    images, instruction, *_ = demo
    skills = [policy.dataset_skill(name) for name in policy.datasets[:2]]
    assert not np.allclose(skills[0].coefficients, skills[1].coefficients)
    mixed = policy.act(images[:2], [instruction] * 2, skills)
    for row, skill in enumerate(skills):
        alone = policy.act(images[row : row + 1], [instruction], skill)
        np.testing.assert_allclose(mixed[row], alone[0], atol=1e-5)
    by_name = policy.act(images[:2], [instruction] * 2, policy.datasets[0])
    np.testing.assert_allclose(by_name[0], mixed[0], atol=1e-5)


def test_frames_at_camera_resolution_are_resized_as_the_data_were(policies, demo):
    policy = policies["mos_vla"]
    images, instruction, *_ = demo
    big = np.repeat(np.repeat(images[:3], 2, axis=1), 2, axis=2)  # a camera at twice the model's resolution
    g_big = policy.basis_outputs(big, [instruction] * 3)
    g = policy.basis_outputs(images[:3], [instruction] * 3)
    assert g_big.shape == g.shape == (3, policy.num_basis, 7)
    # the antialiased resize of a pixel-doubled frame is close to the frame, so the basis barely moves
    assert np.abs(g_big - g).mean() < 0.1 * np.abs(g).mean()
    assert not np.array_equal(g_big, g)


def test_baseline_acts_without_a_skill_and_cannot_adapt(policies, demo):
    baseline = policies["baseline"]
    images, instruction, actions, *_ = demo
    acted = baseline.act(images[:4], [instruction] * 4)
    np.testing.assert_allclose(acted, baseline.basis_outputs(images[:4], [instruction] * 4)[:, 0], atol=1e-6)
    with pytest.raises(InvalidInputError, match="no coefficients to adapt"):
        baseline.adapt(images=images, instruction=instruction, actions=actions)


def test_skill_file_round_trips_and_belongs_to_its_model(policies, demo, tmp_path):
    mos, baseline = policies["mos_vla"], policies["baseline"]
    images, instruction, actions, *_ = demo
    skill = mos.adapt(images=images, instruction=instruction, actions=actions)
    path = skill.save(tmp_path / "skills" / "lab.json")
    assert path.stat().st_size < 4096  # a small file: k coefficients and a few diagnostics
    assert json.loads(path.read_text())["model_id"] == mos.model_id
    again = mos.load_skill(path)
    np.testing.assert_array_equal(again.coefficients, skill.coefficients)  # exact, not approximately
    assert again.to_json() == skill.to_json()
    assert again.instruction == instruction
    np.testing.assert_array_equal(
        mos.act(images[:2], [instruction] * 2, again), mos.act(images[:2], [instruction] * 2, skill)
    )
    with pytest.raises(InvalidInputError, match=f"fitted for model {mos.model_id}"):
        baseline.load_skill(path)
    with pytest.raises(InvalidInputError, match="adapt again with this model"):
        mos.act(images[:1], [instruction], Skill(model_id="0" * 16, coefficients=skill.coefficients))
    (tmp_path / "broken.json").write_text("{not json")
    with pytest.raises(InvalidInputError, match="not a skill file"):
        mos.load_skill(tmp_path / "broken.json")
    (tmp_path / "other.json").write_text(json.dumps({"model_id": mos.model_id, "coefficients": [1.0]}))
    with pytest.raises(InvalidInputError, match="is not a MoS-VLA skill"):
        mos.load_skill(tmp_path / "other.json")
    with pytest.raises(InvalidInputError, match="no skill file"):
        mos.load_skill(tmp_path / "missing.json")
    assert sorted(p.name for p in (tmp_path / "skills").iterdir()) == ["lab.json"]  # no temporary left behind


def test_adapt_computes_no_gradient(policies, demo, monkeypatch):
    policy = policies["mos_vla"]
    images, instruction, actions, *_ = demo

    def refuse(*args, **kwargs):
        raise AssertionError("adapt took a gradient")

    for name in ("grad", "value_and_grad", "vjp", "jacrev", "jacfwd"):
        monkeypatch.setattr(jax, name, refuse)
    skill = policy.adapt(images=images[:7], instruction=instruction, actions=actions[:7])  # a new shape: traced now
    assert np.isfinite(skill.coefficients).all()


def test_a_demo_outside_the_span_warns(policies, demo):
    policy = policies["mos_vla"]
    images, instruction, actions, *_ = demo
    noise = np.random.default_rng(0).normal(0.0, 1.0, actions.shape).astype(np.float32)
    with pytest.warns(PoorFitWarning, match="lies poorly in the learned span"):
        skill = policy.adapt(images=images, instruction=instruction, actions=noise)
    assert skill.relative_residual > policy.poor_fit_residual
    with warnings.catch_warnings():
        warnings.simplefilter("error", PoorFitWarning)
        exact = combine(policy.dataset_skill(policy.datasets[0]).coefficients, policy.frame_basis(demo[3], demo[4]))
        policy.adapt(images=images, instruction=instruction, actions=exact)  # in the span: fitted exactly, no warning


def test_a_normalising_model_adapts_and_acts_in_robot_units(policies, demo):
    policy = policies["mos_vla"]
    normalising = MoSVLAPolicy(policy.run, policy.encoder, policy.forward_batch)
    images, instruction, actions, *_ = demo
    normalising.run.config.data.normalize_actions = True
    try:
        skill = normalising.adapt(images=images, instruction=instruction, actions=actions * 3.0 + 1.0)
        stats = skill.action_statistics
        assert stats is not None
        assert stats["mask"] == [True] * 6 + [False]
        basis = normalising.basis_outputs(images[:3], [instruction] * 3)
        expected = unnormalize_bounds_q99(combine(skill.coefficients, basis), stats, np.asarray(stats["mask"]))
        np.testing.assert_allclose(normalising.act(images[:3], [instruction] * 3, skill), expected, atol=1e-5)
        named = normalising.dataset_skill(policy.datasets[0])
        assert named.action_statistics is not None
        assert named.action_statistics["q99"] == pytest.approx(
            policy.run.statistics[policy.datasets[0]]["action"]["q99"]
        )
        with pytest.raises(InvalidInputError, match=r"lack \['q99'"):
            normalising.adapt(images=images, instruction=instruction, actions=actions, statistics={"q01": [0] * 7})
    finally:
        normalising.run.config.data.normalize_actions = False
    with pytest.raises(InvalidInputError, match="adapt without statistics"):
        policy.adapt(images=images, instruction=instruction, actions=actions, statistics=policy.datasets[0])


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (lambda i, a: (i[:0], a[:0]), "is empty"),
        (lambda i, a: (i, a[:-1]), "frames but"),
        (lambda i, a: (i[..., :1], a), r"\(N, H, W, 3\)"),
        (lambda i, a: (i[0], a), r"\(N, H, W, 3\)"),
        (lambda i, a: (i.astype(np.float32) / 255, a), "must be uint8"),
        (lambda i, a: (i, a[:, :6]), r"must be \(T, 7\)"),
        (lambda i, a: (i, np.where(np.arange(len(a))[:, None] == 3, np.nan, a)), "NaN or inf .* at step 3"),
        (lambda i, a: (i, np.where(np.arange(len(a))[:, None] == 0, np.inf, a)), "NaN or inf"),
    ],
)
def test_bad_demonstrations_get_one_clear_error(policies, demo, change, needle):
    images, instruction, actions, *_ = demo
    bad_images, bad_actions = change(images, actions)
    with pytest.raises(InvalidInputError, match=needle):
        policies["mos_vla"].adapt(images=bad_images, instruction=instruction, actions=bad_actions)


def test_bad_act_inputs_get_one_clear_error(policies, demo):
    mos = policies["mos_vla"]
    images, instruction, *_ = demo
    with pytest.raises(InvalidInputError, match="acts with a skill"):
        mos.act(images[:1], [instruction])
    with pytest.raises(InvalidInputError, match="wrap it"):
        mos.act(images[:1], instruction, mos.datasets[0])
    with pytest.raises(InvalidInputError, match="2 images but 1 instructions"):
        mos.act(images[:2], [instruction], mos.datasets[0])
    with pytest.raises(InvalidInputError, match="2 images but 3 skills"):
        mos.act(images[:2], [instruction] * 2, [mos.datasets[0]] * 3)
    with pytest.raises(UnknownDatasetError, match="not one of this model's training datasets"):
        mos.act(images[:1], [instruction], "lab_on_mars")
    with pytest.raises(InvalidInputError, match="instruction is empty"):
        mos.adapt(images=images[:2], instruction=" ", actions=np.zeros((2, 7)))


@given(st.integers(1, 5000), st.sampled_from([1, 8, 64, 128, 512, 100]))
def test_forward_batches_cover_the_rows_with_little_padding(count, largest):
    batches = forward_batches(count, largest)
    assert sum(rows for rows, _ in batches) == count
    assert all(rows <= padded <= largest for rows, padded in batches)
    assert all(rows == largest for rows, _ in batches[:-1])
    rows, padded = batches[-1]
    assert padded - rows <= rows // 16  # at most a sixteenth is padding
    assert bucket(padded, largest) == padded  # a bucket is its own bucket: the shapes are few and fixed


def test_bucket_shapes_are_few():
    shapes = {bucket(n, 512) for n in range(1, 513)}
    assert len(shapes) <= 31 + 16 * 4 + 1  # 1 .. 31, then 16 per doubling up to 512


def test_batched_forward_matches_one_batch(policies, demo):
    policy = policies["mos_vla"]
    images, instruction, *_ = demo
    count = min(len(images), 23)
    small = MoSVLAPolicy(policy.run, policy.encoder, forward_batch=8)  # 23 rows: 8 + 8 + 7 padded to 8
    whole = policy.basis_outputs(images[:count], [instruction] * count)
    np.testing.assert_allclose(small.basis_outputs(images[:count], [instruction] * count), whole, atol=1e-5)
    padded = policy.basis_outputs(images[:count], [instruction] * count, pad_to=16)  # 16 + 7 padded to 16
    np.testing.assert_allclose(padded, whole, atol=1e-5)
