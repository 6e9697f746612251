"""A robot never acts on NaN: skill files are checked in float32 on load, and an action that is not finite is an
error, naming its row, never a return value."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mosvla_jax import MoSVLAPolicy
from mosvla_jax.errors import InvalidInputError, NonFiniteActionError
from mosvla_jax.policy.skill import MAX_COEFFICIENT

# slow: it acts through the shared short trained runs (tests/conftest.py), ~2 min to train: make test runs it
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def policy(trained_runs):
    return MoSVLAPolicy.load(trained_runs["mos_vla"]["workdir"])


@pytest.fixture(scope="module")
def skill_record(policy):
    return policy.dataset_skill(policy.datasets[0]).to_json()


def _images(policy, count: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (count, policy.image_size, policy.image_size, 3), dtype=np.uint8)


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"coefficients": 1e39}, "finite numbers"),  # finite in float64, inf in float32
        ({"coefficients": 2 * MAX_COEFFICIENT}, "beyond"),
        ({"coefficients": "abc"}, "list of numbers"),
        ({"coefficients": [[1.0]]}, "finite numbers"),
        ({"model_id": 7}, "field 'model_id' must be str"),
        ({"samples": "ten"}, "field 'samples' must be int"),
        ({"samples": True}, "field 'samples' must be int"),
        ({"relative_residual": "low"}, "field 'relative_residual'"),
        ({"action_statistics": []}, "field 'action_statistics'"),
        ({"action_statistics": {"q01": [1e300] * 7}}, "action_statistics"),
    ],
)
def test_a_bad_skill_file_is_one_clear_error(policy, skill_record, tmp_path, change, needle):
    record = json.loads(json.dumps(skill_record))
    for key, value in change.items():
        if key == "coefficients" and isinstance(value, float):
            record[key] = [value, *record[key][1:]]
        else:
            record[key] = value
    path = tmp_path / "skill.json"
    path.write_text(json.dumps(record))
    with pytest.raises(InvalidInputError, match=needle) as raised:
        policy.load_skill(path)
    assert str(path) in str(raised.value)


def test_a_skill_file_nested_too_deeply_is_one_clear_error(policy, tmp_path):
    path = tmp_path / "deep.json"
    path.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(InvalidInputError, match="not a skill file"):
        policy.load_skill(path)


def test_statistics_that_overflow_are_refused(policy, skill_record):
    from mosvla_jax.policy.skill import Skill

    record = json.loads(json.dumps(skill_record))
    record["action_statistics"] = {
        "q01": [-1e30] * policy.action_dim,
        "q99": [1e30] * policy.action_dim,
        "min": [0.0] * policy.action_dim,
        "max": [0.0] * policy.action_dim,
        "mask": [True] * policy.action_dim,
    }
    with pytest.raises(InvalidInputError, match="within"):
        Skill.from_json(record)


def test_a_row_whose_action_overflows_is_refused_and_the_others_are_its_own(policy):
    """A row whose coefficients overflow float32 in alpha . g(s) (the closed loop's low-level call, which takes
    coefficients unchecked): act_with_coefficients raises naming that row, and the other rows' actions it holds
    are those of each row acted alone."""
    images = _images(policy, 3)
    instructions = ["pick up the red block", "push it", "pick up the red block"]
    table = np.asarray(policy.coefficients[:3], np.float32).copy()
    table[1] = 3e38
    with pytest.raises(NonFiniteActionError, match=r"row\(s\) \[1\] of 3") as raised:
        policy.act_with_coefficients(images, instructions, table)
    assert raised.value.rows == [1]
    for row in (0, 2):
        alone = policy.act_with_coefficients(images[row : row + 1], instructions[row : row + 1], table[row : row + 1])
        np.testing.assert_allclose(raised.value.actions[row], alone[0], rtol=1e-5, atol=1e-6)


def test_act_never_returns_nan_from_a_model_with_nan_weights(policy, monkeypatch):
    """A basis forward that gives NaN (weights damaged in memory after the checks at load): act raises."""
    basis = policy.run.basis

    def damaged(batch):
        return np.asarray(basis(batch)) * np.float32("nan")

    monkeypatch.setattr(policy.run, "basis", damaged)
    with pytest.raises(NonFiniteActionError, match="not acted"):
        policy.act(_images(policy, 2), ["pick up the red block"] * 2, policy.datasets[0])
