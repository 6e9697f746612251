"""Closed-loop evaluation in the tabletop world: conventions, success test, expert, lockstep batching, reports."""

import copy
import csv
import hashlib

import matplotlib.image
import numpy as np
import pytest

from configs.tiny import get_config
from mosvla_jax.data.world.labs import default_labs, lab
from mosvla_jax.data.world.scene import (
    EXPERT_WAYPOINT_TOLERANCE,
    MAX_STEP,
    TASKS,
    TOUCH_Z,
    TRAVEL_Z,
    WorldState,
    apply_action,
    corrective_expert_action,
    execute_reported_action,
    expert_action,
    render,
    report_action,
    rollout,
    sample_world,
    task_success,
)
from mosvla_jax.evaluation.closed_loop import (
    ClosedLoopRow,
    closed_loop_markdown,
    expert_policy,
    filmstrip,
    rollout_lockstep,
    run_episodes,
    sample_scenes,
    task_name,
    write_closed_loop_csv,
)

GENERATOR = get_config("mos_vla").data.generator
# the hash guards the top-down pictures of the data before the camera options existed
GENERATOR.camera, GENERATOR.block_size, GENERATOR.distractors = "top_down", 3.0, 2
GENERATOR.execution_noise = 0.0  # ... and of the noise-free execution
LABS = default_labs()
TRAIN_LAB = "lab_rot270_g06_inv"  # a training lab with every non-trivial part: rotation, gain and gripper flip
HELD_OUT_LAB = "heldout_rot135_inverted"
# sha256 of 2 x 30 `rollout` episodes (see _rollout_hash), computed with scene.py before the closed-loop additions
ROLLOUT_HASH = "78383182f7cb6b65f51240cc0e332a472289e55a17f68ca9f9bd7763451402e2"


def _noiseless(cfg):
    return lab(**{**cfg.to_dict(), "action_noise": 0.0})


def _zeros(images, instructions, worlds):
    return np.zeros((len(instructions), 7))


def _world(gripper, held=-1, task=0, target=0, lifted=0.0):
    blocks = np.array([[0.0, 0.0, lifted], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]])
    return WorldState(gripper=np.array(gripper, float), blocks=blocks, held=held, target=target, task=task)


# --- scene additions ---------------------------------------------------------------------------------------------


def _rollout_hash() -> str:
    digest = hashlib.sha256()
    for name in ("lab_rot000_g10", "heldout_rot135_inverted"):
        rng = np.random.default_rng([11, 5])
        for _ in range(30):
            episode = rollout(rng, LABS[name], GENERATOR, 32)
            digest.update(episode.images.tobytes())
            digest.update(np.round(episode.states.astype(np.float64), 4).tobytes())
            digest.update(np.round(episode.actions.astype(np.float64), 4).tobytes())
            digest.update(episode.instruction.encode())
    return digest.hexdigest()


def test_generated_episodes_unchanged():
    assert _rollout_hash() == ROLLOUT_HASH


def _sample_world_before(rng):
    """A copy of sample_world's draws before `task` / `target` were added."""
    while True:
        blocks_xy = rng.uniform(-0.75, 0.75, size=(3, 2))
        gaps = np.linalg.norm(blocks_xy[:, None] - blocks_xy[None], axis=-1) + 10 * np.eye(3)
        if gaps.min() >= 0.35:
            break
    gripper = rng.uniform(-0.9, 0.9, size=2)
    return blocks_xy, gripper, int(rng.integers(3)), int(rng.integers(len(TASKS)))


def test_sample_world_draws_as_before_and_fixes_task_and_target():
    old, new, fixed = (np.random.default_rng(42) for _ in range(3))
    for _ in range(50):
        blocks_xy, gripper, target, task = _sample_world_before(old)
        world = sample_world(new)
        np.testing.assert_array_equal(world.blocks[:, :2], blocks_xy)
        np.testing.assert_array_equal(world.gripper[:2], gripper)
        assert (world.target, world.task) == (target, task)
        forced = sample_world(fixed, task=2, target=1)
        np.testing.assert_array_equal(forced.blocks, world.blocks)
        assert (forced.task, forced.target) == (2, 1)
    assert old.random() == new.random() == fixed.random()  # the same number of draws


@pytest.mark.parametrize(
    "cfg",
    [
        lab(rotation_deg=90),
        lab(rotation_deg=135),
        lab(mirror_x=True),
        lab(gain=0.6),
        lab(gripper_inverted=True),
        lab(rotation_deg=135, mirror_x=True, gain=0.6, gripper_inverted=True),
    ],
)
def test_report_then_execute_is_the_canonical_action(cfg):
    cfg = _noiseless(cfg)
    rng = np.random.default_rng(0)
    for task in range(len(TASKS)):  # along expert episodes (grasp and lift included), then random actions
        direct = sample_world(rng, task=task)
        reported = copy.deepcopy(direct)
        for step in range(60):
            canonical = expert_action(direct)[0] if step < 40 else np.r_[rng.uniform(-1, 1, 6), rng.integers(2)]
            apply_action(direct, canonical)
            execute_reported_action(reported, report_action(canonical, cfg, rng), cfg)
            np.testing.assert_allclose(reported.gripper, direct.gripper, atol=1e-6)
            np.testing.assert_allclose(reported.blocks, direct.blocks, atol=1e-6)
            assert reported.held == direct.held


def test_execute_moves_at_most_one_step_per_axis():
    world = _world([0.0, 0.0, 0.5, 1.0])
    execute_reported_action(world, np.array([5.0, -5.0, 5.0, 0, 0, 0, 1.0]), lab(action_noise=0.0))
    np.testing.assert_allclose(world.gripper[:3], [0.1, -0.1, 0.6])


def test_task_success_tolerances():
    pick = 0
    assert task_success(_world([0.0, 0.0, 0.45, 0.0], held=0, task=pick, lifted=0.35))
    assert not task_success(_world([0.0, 0.0, 0.35, 0.0], held=0, task=pick, lifted=0.25))  # not high enough
    assert not task_success(_world([0.0, 0.0, 0.45, 1.0], held=-1, task=pick, lifted=0.35))  # not held
    assert not task_success(_world([0.5, 0.5, 0.45, 0.0], held=1, task=pick))  # another block held
    touch = 1
    assert task_success(_world([0.04, 0.0, TOUCH_Z, 1.0], task=touch))
    assert not task_success(_world([0.06, 0.0, TOUCH_Z, 1.0], task=touch))
    assert task_success(_world([0.0, 0.04, TOUCH_Z + 0.04, 1.0], task=touch))
    assert not task_success(_world([0.0, 0.0, TOUCH_Z + 0.1, 1.0], task=touch))  # hovering, not touching
    above = 2
    assert task_success(_world([0.04, 0.0, TRAVEL_Z, 1.0], task=above))
    assert not task_success(_world([0.0, 0.06, TRAVEL_Z, 1.0], task=above))
    assert task_success(_world([0.0, 0.0, TRAVEL_Z - 0.05, 1.0], task=above))
    assert not task_success(_world([0.0, 0.0, TOUCH_Z, 1.0], task=above))  # too low
    assert not task_success(_world([0.0, 0.0, TRAVEL_Z, 1.0], task=above, target=1))  # above the wrong block


# --- closed loop -------------------------------------------------------------------------------------------------


def _expert_rate(name, task, noise=True, episodes=20):
    cfg = LABS[name] if noise else _noiseless(LABS[name])
    rollouts = run_episodes(
        expert_policy(cfg, np.random.default_rng(1)),
        cfg,
        GENERATOR,
        64,
        task,
        episodes,
        seed=0,
        max_steps=40,
        lab_name=name,
    )
    return rollouts.success.mean()


@pytest.mark.parametrize("name", [TRAIN_LAB, HELD_OUT_LAB])
@pytest.mark.parametrize("task", range(len(TASKS)))
def test_expert_succeeds_in_closed_loop(name, task):
    assert _expert_rate(name, task) >= 0.9
    assert _expert_rate(name, task, noise=False) == 1.0


def test_corrective_expert_is_the_scripted_expert_away_from_the_waypoints():
    """On noise-free paths the corrective expert acts as the scripted expert, except for a last approach step
    shorter than the waypoint tolerance, which it completes and descends (or closes) in the same step."""
    rng = np.random.default_rng(3)
    short_steps = 0
    for episode in range(30):
        world = sample_world(rng, task=episode % len(TASKS))
        for _ in range(40):
            canonical, done = expert_action(world)
            corrective, corrective_done = corrective_expert_action(world)
            offset = world.blocks[world.target, :2] - world.gripper[:2]
            if world.held != world.target and 1e-6 < np.linalg.norm(offset) <= EXPERT_WAYPOINT_TOLERANCE:
                short_steps += 1
                np.testing.assert_allclose(corrective[:2], offset / MAX_STEP, atol=1e-9)
                np.testing.assert_allclose(corrective[2:], expert_action(_moved(world, offset))[0][2:], atol=1e-9)
            else:
                np.testing.assert_allclose(corrective, canonical, atol=1e-9)
                assert corrective_done == done
            if done:
                break
            apply_action(world, canonical)
        assert done
    assert short_steps > 3  # the exception was exercised


def _moved(world, offset):
    moved = copy.deepcopy(world)
    moved.gripper[:2] += offset
    return moved


@pytest.mark.parametrize("task", range(len(TASKS)))
def test_zero_policy_never_succeeds(task):
    calls = []

    def zeros(images, instructions, worlds):
        calls.append(len(instructions))
        return _zeros(images, instructions, worlds)

    rollouts = run_episodes(zeros, LABS[TRAIN_LAB], GENERATOR, 64, task, 20, seed=0, max_steps=40)
    assert not rollouts.success.any()
    assert (rollouts.steps_to_success == -1).all()
    assert calls == [20] * 40  # every episode runs the full max_steps actions


def test_success_at_the_start_ends_the_episode_before_any_action():
    def must_not_be_called(images, instructions, worlds):
        raise AssertionError("policy called for an episode already solved")

    worlds = [_world([0.01, 0.0, TRAVEL_Z, 1.0], task=2)]
    views = sample_scenes(LABS[TRAIN_LAB], GENERATOR, 2, 1, seed=0)[1]
    rollouts = rollout_lockstep(must_not_be_called, worlds, views, LABS[TRAIN_LAB], 32, 10, record=True)
    assert rollouts.success[0]
    assert rollouts.steps_to_success[0] == 0
    assert rollouts.frames.shape[1] == 11


@pytest.mark.parametrize("name", ["lab_rot090_g06", "lab_rot180_g06"])
def test_expert_of_the_wrong_convention_fails(name):
    true_lab = LABS[name]
    wrong = lab(**{**true_lab.to_dict(), "rotation_deg": 0.0})
    rollouts = run_episodes(
        expert_policy(wrong, np.random.default_rng(1)),
        true_lab,
        GENERATOR,
        64,
        1,
        20,
        seed=0,
        max_steps=40,
        lab_name=name,
    )
    assert rollouts.success.mean() < 0.3
    assert _expert_rate(name, 1) >= 0.9  # the same scenes are solvable with the right convention


def test_lockstep_batch_equals_one_episode_at_a_time():
    cfg = _noiseless(LABS[HELD_OUT_LAB])
    worlds, views = sample_scenes(cfg, GENERATOR, 0, 12, seed=5, lab_name=HELD_OUT_LAB)
    batch_sizes = []

    def counting_expert(images, instructions, worlds_):
        assert images.shape == (len(instructions), 32, 32, 3)
        assert images.dtype == np.uint8
        batch_sizes.append(len(instructions))
        return expert_policy(cfg, np.random.default_rng(0))(images, instructions, worlds_)

    batch = rollout_lockstep(counting_expert, copy.deepcopy(worlds), views, cfg, 32, 30, record=True)
    singles = [
        rollout_lockstep(
            expert_policy(cfg, np.random.default_rng(0)), [copy.deepcopy(w)], [v], cfg, 32, 30, record=True
        )
        for w, v in zip(worlds, views, strict=True)
    ]
    np.testing.assert_array_equal(batch.success, [s.success[0] for s in singles])
    np.testing.assert_array_equal(batch.steps_to_success, [s.steps_to_success[0] for s in singles])
    np.testing.assert_array_equal(batch.frames, np.concatenate([s.frames for s in singles]))
    assert batch.success.all()
    assert batch.frames.shape == (12, 31, 32, 32, 3)

    steps = batch.steps_to_success  # one policy call per step, over the episodes still running before it
    assert batch_sizes == [int(((steps == -1) | (steps >= t)).sum()) for t in range(1, steps.max() + 1)]
    np.testing.assert_array_equal(batch.frames[0, 0], render(worlds[0], 32, views[0]))
    last = steps[0]
    assert (batch.frames[0, last:] == batch.frames[0, last]).all()  # padded with the final observation


def test_scenes_are_seeded_per_lab_and_task():
    cfg = LABS[TRAIN_LAB]
    a = sample_scenes(cfg, GENERATOR, 1, 5, seed=0, lab_name=TRAIN_LAB)[0]
    b = sample_scenes(cfg, GENERATOR, 1, 5, seed=0, lab_name=TRAIN_LAB)[0]
    other_lab = sample_scenes(cfg, GENERATOR, 1, 5, seed=0, lab_name=HELD_OUT_LAB)[0]
    other_seed = sample_scenes(cfg, GENERATOR, 1, 5, seed=1, lab_name=TRAIN_LAB)[0]
    assert all(w.task == 1 for w in a)
    assert all(np.array_equal(x.blocks, y.blocks) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0].blocks, other_lab[0].blocks)
    assert not np.array_equal(a[0].blocks, other_seed[0].blocks)


# --- reports -----------------------------------------------------------------------------------------------------


def _rows():
    rows = []
    for name, held in (("lab_a", False), ("lab_b", True)):
        for task in range(len(TASKS)):
            rows.append(ClosedLoopRow(name, held, task_name(task), "mos_vla", "one_shot", 20, 0.25 * task))
            rows.append(ClosedLoopRow(name, held, task_name(task), "baseline", "none", 20, 0.9))
    return rows


def test_csv_and_markdown(tmp_path):
    rows = _rows()
    path = tmp_path / "closed_loop.csv"
    write_closed_loop_csv(rows, path)
    with path.open() as handle:
        records = list(csv.DictReader(handle))
    assert list(records[0]) == ["dataset", "held_out", "task", "method", "calibration", "episodes", "success_rate"]
    assert len(records) == len(rows)
    assert records[2] == {
        "dataset": "lab_a",
        "held_out": "false",
        "task": "touch",
        "method": "mos_vla",
        "calibration": "one_shot",
        "episodes": "20",
        "success_rate": "0.2500",
    }

    table = closed_loop_markdown(rows)
    assert "| mos_vla (one_shot) | baseline |" in table.splitlines()[0]
    assert "| lab_b | yes | move above | 50% | 90% |" in table
    assert "| lab_a | no | pick up | 0% | 90% |" in table
    assert task_name(0) == "pick up"
    assert task_name(2) == "move above"


def test_filmstrip_png(tmp_path):
    cfg = LABS[TRAIN_LAB]
    good = run_episodes(expert_policy(cfg, np.random.default_rng(0)), cfg, GENERATOR, 64, 0, 1, 0, 40, record=True)
    bad = run_episodes(_zeros, cfg, GENERATOR, 64, 0, 1, 0, 40, record=True)
    path = tmp_path / "strip.png"
    assert good.episode(0)[1]
    assert len(good.episode(0)[0]) == good.steps_to_success[0] + 1
    assert not bad.episode(0)[1]
    assert len(bad.episode(0)[0]) == 41
    filmstrip({"expert": good.episode(0), "zeros": bad.episode(0)}, path, title="pick up", frames=6)
    image = matplotlib.image.imread(path)
    assert image.shape[:2] == (160 * 2 + 60, 160 * 6 + 160)
    assert image[..., :3].std() > 0.05  # not blank
