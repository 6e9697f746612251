"""The scene's expert and the labs' reporting conventions."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mosvla_jax.data.labs import default_labs, lab
from mosvla_jax.data.scene import expert_action, report_action, rollout, sample_world
from tests.conftest import small_config


def test_expert_finishes_its_tasks():
    rng = np.random.default_rng(0)
    neutral = lab(action_noise=0.0)
    generator = small_config("mos_vla", ".", ".").data.generator
    generator.max_episode_steps = 60
    lengths = [len(rollout(rng, neutral, generator, 64).actions) for _ in range(50)]
    assert max(lengths) < 60  # every episode ended because the task was done


def test_pick_up_lifts_the_block():
    rng = np.random.default_rng(3)
    while True:
        world = sample_world(rng)
        if world.task == 0:
            break
    from mosvla_jax.data.scene import apply_action
    for _ in range(60):
        action, done = expert_action(world)
        if done:
            break
        apply_action(world, action)
    assert done and world.held == world.target and world.blocks[world.target, 2] > 0.4


@pytest.mark.parametrize("rotation, expected", [(90, [0.0, 1.0]), (180, [-1.0, 0.0]), (270, [0.0, -1.0])])
def test_rotation_convention(rotation, expected):
    canonical = np.array([1.0, 0, 0, 0, 0, 0, 1.0])
    out = report_action(canonical, lab(rotation_deg=rotation, action_noise=0.0), np.random.default_rng(0))
    np.testing.assert_allclose(out[:2], expected, atol=1e-6)


def test_gripper_mirror_and_gain_conventions():
    canonical = np.array([0.5, 0.25, -1.0, 0, 0, 0, 1.0])
    out = report_action(canonical, lab(mirror_x=True, gain=0.5, gripper_inverted=True, action_noise=0.0),
                        np.random.default_rng(0))
    np.testing.assert_allclose(out, [-0.25, 0.125, -0.5, 0, 0, 0, 0.0], atol=1e-6)


def _noiseless(cfg):
    return lab(**{**cfg.to_dict(), "action_noise": 0.0})


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_held_out_labs_in_and_out_of_the_training_span(seed):
    """An unseen rotation/gain is a linear combination of the training labs' conventions; a mirror is not."""
    rng = np.random.default_rng(seed)
    canonicals = np.concatenate([rng.uniform(-1, 1, (12, 3)), np.zeros((12, 3)), rng.integers(0, 2, (12, 1))], 1)
    labs = default_labs()
    train = [n for n in labs if not labs[n].held_out]

    def reported(name):
        return np.concatenate([report_action(c, _noiseless(labs[name]), rng) for c in canonicals])

    A = np.stack([reported(n) for n in train], axis=1)  # (12 * 7, 8 labs)

    def residual(name):
        b = reported(name)
        weights, *_ = np.linalg.lstsq(A, b, rcond=None)
        return np.abs(A @ weights - b).max()

    assert residual("heldout_rot45") < 1e-5
    assert residual("heldout_rot135_inverted") < 1e-5
    assert residual("heldout_mirror") > 1e-2
