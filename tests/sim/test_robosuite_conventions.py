"""The robosuite settings' conventions: report then execute is the canonical action, and which held-out settings
lie in the span of the training settings. Pure numpy: these run without robosuite installed."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.sim.robosuite.conventions import (
    FREE_AXES,
    canonical_action,
    convention_matrix,
    report_action,
    robosuite_action,
)
from mosvla_jax.sim.robosuite.settings import default_settings, setting

unit = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(
    rotation=st.floats(-360.0, 360.0),
    roll=st.floats(-180.0, 180.0),
    gain=st.floats(0.2, 2.0),
    inverted=st.booleans(),
    dy=unit,
    dz=unit,
    gripper=st.sampled_from([0.0, 1.0]),
)
def test_report_then_execute_is_the_canonical_action(rotation, roll, gain, inverted, dy, dz, gripper) -> None:
    lab = setting(rotation_deg=rotation, roll_deg=roll, gain=gain, gripper_inverted=inverted, action_noise=0.0)
    canonical = np.array([0.0, dy, dz, 0.0, 0.0, 0.0, gripper])
    reported = report_action(canonical, lab, rng=None)
    np.testing.assert_allclose(canonical_action(reported, lab), canonical, atol=1e-5)
    if inverted:
        assert reported[6] == 1.0 - gripper


def test_a_convention_changes_what_is_reported_and_the_robot_undoes_it() -> None:
    canonical = np.array([0.0, 0.8, -0.4, 0.0, 0.0, 0.0, 1.0])
    turned = setting(rotation_deg=90, gain=0.6, gripper_inverted=True, action_noise=0.0)
    reported = report_action(canonical, turned, None)
    # sideways reported as -x at 0.6 gain, up/down at 0.6, the gripper flipped
    np.testing.assert_allclose(reported, [-0.48, 0.0, -0.24, 0.0, 0.0, 0.0, 0.0], atol=1e-6)
    # acting on the reported action as if it were canonical moves the wrong way: only the lab's inverse is right
    assert not np.allclose(canonical_action(reported, setting(action_noise=0.0)), canonical)
    np.testing.assert_allclose(canonical_action(reported, turned), canonical, atol=1e-6)


def test_the_robot_moves_only_sideways_and_up_down_within_its_step() -> None:
    executed = canonical_action(np.array([0.9, 3.0, -2.0, 0.5, 0.5, 0.5, 1.0]), setting())
    assert FREE_AXES.tolist() == [False, True, True]
    np.testing.assert_allclose(executed, [0.0, 1.0, -1.0, 0.0, 0.0, 0.0, 1.0])
    # robosuite's gripper: -1 opens, 1 closes; a canonical gripper below 0.5 closes
    assert robosuite_action(np.array([0, 0, 0, 0, 0, 0, 0.7]))[6] == -1.0
    assert robosuite_action(np.array([0, 0, 0, 0, 0, 0, 0.2]))[6] == 1.0


def _free_block(name: str) -> np.ndarray:
    """The part of a setting's matrix that acts on the free axes (sideways, up/down): (3, 2) flattened."""
    return convention_matrix(default_settings()[name])[:, FREE_AXES].ravel()


def _span_residual(name: str) -> float:
    labs = default_settings()
    training = np.stack([_free_block(n) for n, s in labs.items() if not s.held_out], axis=1)
    target = _free_block(name)
    weights, *_ = np.linalg.lstsq(training, target, rcond=None)
    return float(np.linalg.norm(training @ weights - target) / np.linalg.norm(target))


def test_the_in_span_held_out_settings_are_combinations_of_training_settings_and_the_roll_is_not() -> None:
    held = sorted(n for n, s in default_settings().items() if s.held_out)
    assert held == ["heldout_roll90", "heldout_rot135_inverted", "heldout_rot45"]
    assert _span_residual("heldout_rot45") < 1e-9
    assert _span_residual("heldout_rot135_inverted") < 1e-9
    assert _span_residual("heldout_roll90") > 0.5  # sideways reported as up/down: no turn about z does that


def test_the_world_generator_refuses_robosuite_settings() -> None:
    from configs.robosuite import get_config
    from mosvla_jax.data.world.generate import generate_default_dataset

    with pytest.raises(InvalidInputError, match=r"mosvla_jax\.sim\.robosuite\.generate"):
        generate_default_dataset(get_config().data, "/nonexistent/never/written")


def test_a_missing_robosuite_is_one_clear_error(monkeypatch) -> None:
    import sys

    from mosvla_jax.errors import SimulatorNotInstalledError
    from mosvla_jax.sim.robosuite.install import import_robosuite

    monkeypatch.setitem(sys.modules, "robosuite", None)  # what an install without the sim extra sees
    with pytest.raises(SimulatorNotInstalledError, match=r"make venv-sim.*--no-deps robosuite==1\.5\.2"):
        import_robosuite()
