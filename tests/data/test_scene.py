"""The scene's expert and the labs' reporting conventions."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from configs.tiny import get_config
from mosvla_jax.data.world.labs import default_labs, lab
from mosvla_jax.data.world.scene import (
    COLORS,
    MAX_STEP,
    TOUCH_Z,
    TRAVEL_Z,
    View,
    WorldState,
    corrective_expert_action,
    expert_action,
    render,
    report_action,
    rollout,
    sample_view,
    sample_world,
)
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
    from mosvla_jax.data.world.scene import apply_action

    for _ in range(60):
        action, done = expert_action(world)
        if done:
            break
        apply_action(world, action)
    assert done
    assert world.held == world.target
    assert world.blocks[world.target, 2] > 0.4


@pytest.mark.parametrize(("rotation", "expected"), [(90, [0.0, 1.0]), (180, [-1.0, 0.0]), (270, [0.0, -1.0])])
def test_rotation_convention(rotation, expected):
    canonical = np.array([1.0, 0, 0, 0, 0, 0, 1.0])
    out = report_action(canonical, lab(rotation_deg=rotation, action_noise=0.0), np.random.default_rng(0))
    np.testing.assert_allclose(out[:2], expected, atol=1e-6)


def test_gripper_mirror_and_gain_conventions():
    canonical = np.array([0.5, 0.25, -1.0, 0, 0, 0, 1.0])
    out = report_action(
        canonical, lab(mirror_x=True, gain=0.5, gripper_inverted=True, action_noise=0.0), np.random.default_rng(0)
    )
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


def _gripper_view(shift=(0, 0)) -> View:
    return View(tint=np.ones(3, np.float32), camera_shift=np.asarray(shift), camera="gripper")


def _block_centre(image: np.ndarray, color: str) -> np.ndarray:
    """(row, col) centre of the pixels of exactly one block colour."""
    rows, cols = np.nonzero(np.all(image == np.asarray(COLORS[color], np.uint8), axis=-1))
    return np.array([rows.mean(), cols.mean()])


@settings(max_examples=25, deadline=None)
@given(st.floats(-0.9, 0.9), st.floats(-0.9, 0.9), st.integers(0, 2**31 - 1))
def test_gripper_camera_centres_the_gripper_and_keeps_directions(x, y, seed):
    """The gripper camera draws the gripper at the image centre (plus the camera shift), wherever it is on the
    table, and each block in the block's true xy direction from the gripper (the lens only compresses distance)."""
    world = sample_world(np.random.default_rng(seed))
    world.gripper[:2] = (x, y)
    world.gripper[3] = 0.0  # closed: a filled square, so its pixels are easy to find
    world.blocks[1:, :2] = world.gripper[:2]  # the other blocks hide under the gripper: only red is seen
    image = render(world, 64, _gripper_view())
    rows, cols = np.nonzero(np.all(image == 245, axis=-1))
    np.testing.assert_allclose([rows.mean(), cols.mean()], [31.5, 31.5], atol=0.5)
    offset = world.blocks[0, :2] - world.gripper[:2]
    if np.linalg.norm(offset) > 0.3:  # far enough to be outside the gripper square (nearer, it may be hidden)
        red = _block_centre(image, "red")
        seen = np.array([red[1] - 31.5, 31.5 - red[0]])  # image x to the right, y up, as on the table
        cosine = seen @ offset / np.linalg.norm(seen) / np.linalg.norm(offset)
        assert cosine > 0.99


def test_gripper_camera_shift_moves_the_picture_and_the_lens_saturates():
    """A camera shift moves everything by that many pixels; a far block stays inside the image."""
    world = sample_world(np.random.default_rng(0))
    world.gripper[:2] = (-0.9, -0.9)
    world.blocks[0, :2] = (0.75, 0.75)  # the farthest a block can be
    world.blocks[1:, :2] = world.gripper[:2]  # the others hide under the gripper
    plain, shifted = render(world, 64, _gripper_view()), render(world, 64, _gripper_view((2, -1)))
    np.testing.assert_allclose(_block_centre(shifted, "red") - _block_centre(plain, "red"), [-1, 2])
    row, col = _block_centre(plain, "red")
    assert row < 16
    assert col > 47
    assert np.all(plain == np.asarray(COLORS["red"], np.uint8), axis=-1).sum() == 49  # ... and not cut off


def test_perspective_gripper_camera_magnifies_the_table_as_it_descends():
    """With camera_height c the block under the gripper is drawn (TRAVEL_Z + c) / (z + c) times its size at
    travel height, and a block's offset from the gripper is magnified by the same factor; c = 0 draws every
    height alike."""
    blocks = np.array([[0.0, 0.0, 0.0], [0.08, 0.0, 0.0], [0.0, 0.0, 0.0]])

    def picture(z, camera_height, block):
        gripper = np.array([0.0 if block == 0 else -0.5, 0.0, z, 1.0])
        world = WorldState(gripper=gripper, blocks=blocks.copy(), held=-1, target=block, task=1)
        view = View(
            tint=np.ones(3, np.float32),
            camera_shift=np.zeros(2),
            camera="gripper",
            distractors=0,
            block_size=4.0,
            camera_height=camera_height,
        )
        return render(world, 64, view)

    def red_side(image):
        return np.all(image == np.asarray(COLORS["red"], np.uint8), axis=-1).any(axis=0).sum()

    assert red_side(picture(TRAVEL_Z, 0.3, 0)) == 9  # 2 x 4 px + 1 at travel height, as orthographic
    low = red_side(picture(TOUCH_Z, 0.3, 0))
    assert abs(low - (2 * 4 * (TRAVEL_Z + 0.3) / (TOUCH_Z + 0.3) + 1)) <= 1  # 2.75 x
    assert red_side(picture(TOUCH_Z, 0.0, 0)) == 9
    # the green block 0.58 to the right of the gripper: its centre moves outwards as the gripper descends
    far = [_block_centre(picture(z, 0.3, 1), "green")[1] - 31.5 for z in (TRAVEL_Z, 0.4, TOUCH_Z)]
    assert far[0] < far[1] < far[2]
    generator = get_config().data.generator
    generator.camera_height = -1.0
    with pytest.raises(ValueError, match="camera_height"):
        sample_view(np.random.default_rng(0), default_labs().lab_rot000_g10, generator)


def test_unknown_camera_is_refused():
    """A camera name that does not exist is one clear error naming the choices."""
    generator = get_config().data.generator
    generator.camera = "fisheye"
    with pytest.raises(ValueError, match="top_down"):
        sample_view(np.random.default_rng(0), default_labs().lab_rot000_g10, generator)
    generator.camera, generator.distractors = "gripper", 3
    with pytest.raises(ValueError, match="distractors"):
        sample_view(np.random.default_rng(0), default_labs().lab_rot000_g10, generator)


def test_corrective_expert_steers_back_while_it_descends():
    blocks = np.array([[0.3, -0.2, 0.0], [-0.5, 0.5, 0.0], [0.6, 0.6, 0.0]])
    world = WorldState(gripper=np.array([0.31, -0.21, 0.5, 1.0]), blocks=blocks, held=-1, target=0, task=1)
    action, done = corrective_expert_action(world)
    # the descent (one MAX_STEP) plus the whole xy offset back onto the block, in the same step
    np.testing.assert_allclose(action[:3], [-0.1, 0.1, -1.0], atol=1e-9)
    assert not done
    assert action[6] == 1.0
    world.gripper[:2] = [0.36, -0.2]  # beyond the waypoint tolerance: approach again at constant height
    action, done = corrective_expert_action(world)
    np.testing.assert_allclose(action[:3], [-0.6, 0.0, 0.0], atol=1e-9)
    world.gripper[:] = [0.3, -0.2, TOUCH_Z, 0.0]  # closed on nothing (a missed grasp): open first
    action, done = corrective_expert_action(world)
    np.testing.assert_allclose(action, [0, 0, 0, 0, 0, 0, 1.0])


def test_execution_noise_labels_the_corrective_action_in_the_states_reached():
    """With execution noise the episode leaves the expert's path, and every label is the corrective expert's
    action in the state actually recorded (noise-free labels: the lab reports the canonical action as it is)."""
    generator = get_config().data.generator
    generator.execution_noise = 0.15
    neutral = lab(action_noise=0.0)
    checked, off_path = 0, 0
    for seed in range(40):
        episode = rollout(np.random.default_rng(seed), neutral, generator, 16)
        scene = sample_world(np.random.default_rng(seed))  # the first draws of the rollout's rng
        if scene.task == 0:  # pick up: which block is held is not in the states
            continue
        for state, label in zip(episode.states, episode.actions, strict=True):
            world = WorldState(
                gripper=state[[0, 1, 2, 6]].astype(np.float64),
                blocks=scene.blocks,
                held=-1,
                target=scene.target,
                task=scene.task,
            )
            np.testing.assert_allclose(label, corrective_expert_action(world)[0], atol=1e-5)
            checked += 1
            descending = state[2] < TRAVEL_Z - MAX_STEP / 2
            off_path += bool(descending and np.linalg.norm(state[:2] - scene.blocks[scene.target, :2]) > 1e-3)
        assert len(episode.actions) < generator.max_episode_steps  # the corrective expert still finishes
    assert checked > 200
    assert off_path > 20
