"""The calibration draws of eval: a demonstration is whole episodes of one task (long enough), the draws cycle
through the tasks, and a sample set is a fixed seeded pick."""

from __future__ import annotations

import numpy as np

from mosvla_jax.evaluation.adaptation import CalibrationSet, draw_calibration

LENGTHS = [3, 12, 11, 4, 15, 13, 12]
TASKS = ["pick", "touch", "pick", "touch", "pick", "move", "touch"]
EPISODE_IDS = np.repeat(np.arange(len(LENGTHS)), LENGTHS)


def test_a_demonstration_is_whole_long_episodes_of_the_drawn_task_and_draws_cycle():
    seen = []
    for draw in range(6):
        indices, mask, task = draw_calibration(
            "lab_a", EPISODE_IDS, TASKS, CalibrationSet(demos=1), draw, seed=0, min_steps=10
        )
        (episode,) = np.unique(EPISODE_IDS[indices])
        np.testing.assert_array_equal(indices, np.flatnonzero(episode == EPISODE_IDS))  # the whole episode
        assert mask.all()
        assert TASKS[episode] == task
        assert LENGTHS[episode] >= 10
        seen.append(task)
    assert seen == ["move", "pick", "touch"] * 2  # sorted tasks, draw d shows task d mod 3


def test_two_demonstrations_are_two_episodes_of_one_task():
    indices, _, task = draw_calibration("lab_a", EPISODE_IDS, TASKS, CalibrationSet(demos=2), 2, seed=0, min_steps=10)
    episodes = np.unique(EPISODE_IDS[indices])
    assert task == "touch"
    assert set(episodes) == {1, 6}


def test_short_tasks_fall_back_to_every_episode_of_the_task():
    indices, _, task = draw_calibration("lab_a", EPISODE_IDS, TASKS, CalibrationSet(demos=1), 0, seed=0, min_steps=50)
    assert task == "move"
    assert set(EPISODE_IDS[indices]) == {5}


def test_sample_sets_are_seeded_picks_of_every_task():
    a, mask, task = draw_calibration("lab_a", EPISODE_IDS, TASKS, CalibrationSet(samples=32), 1, seed=0)
    b, _, _ = draw_calibration("lab_a", EPISODE_IDS, TASKS, CalibrationSet(samples=32), 1, seed=0)
    c, _, _ = draw_calibration("lab_a", EPISODE_IDS, TASKS, CalibrationSet(samples=32), 2, seed=0)
    np.testing.assert_array_equal(a, b)
    assert task is None
    assert mask.all()
    assert len(np.unique(a)) == 32
    assert not np.array_equal(a, c)
    big, big_mask, _ = draw_calibration("lab_a", EPISODE_IDS, TASKS, CalibrationSet(samples=100), 0, seed=0)
    assert big_mask.sum() == len(EPISODE_IDS)
    assert len(big) == 100


def test_closed_loop_with_a_draw_per_episode_gives_every_episode_its_own_demonstration():
    """eval.py fits closed_loop_episodes * #tasks one-shot draws: every episode of a task acts with its own."""
    from mosvla_jax.data.world.scene import TASKS as WORLD_TASKS
    from mosvla_jax.data.world.scene import task_name
    from mosvla_jax.evaluation.closed_loop_eval import episode_alphas

    episodes = 5
    names = sorted(task_name(t) for t in range(len(WORLD_TASKS)))
    draws = episodes * len(WORLD_TASKS)
    tasks = [names[d % len(names)] for d in range(draws)]  # as draw_calibration cycles them
    alphas = np.arange(draws, dtype=np.float32)[:, None]  # alpha of draw d = d
    per_task = episode_alphas(alphas, tasks, episodes)
    used = np.concatenate([rows[:, 0] for rows in per_task])
    assert sorted(used.tolist()) == list(range(draws))  # each draw acts in exactly one episode
    for task, rows in enumerate(per_task):
        assert all(tasks[int(d)] == task_name(task) for d in rows[:, 0])  # a demonstration of the episode's task
