"""The closed-loop example: simulated robots of the generated world adapt and act only through the policy
server, and do exactly what the policy does in process with the same demonstration."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.serving import simulated_robots
from mosvla_jax.serving.server import PolicyServer, ServerThread
from mosvla_jax.serving.simulated_robots import Robot, in_process_rollouts, parse_robots, run_robots

pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("ignore::mosvla_jax.policy.policy.PoorFitWarning")]


def test_robots_through_the_server_act_as_the_policy_in_process(policy, tmp_path):
    """Two robots in two held-out labs, acting at once: every action is one the server computed, each robot has
    its own skill, its successes and steps equal the in-process policy's on the same scenes, and its first
    episode's every frame is the same."""
    config = policy.config
    robots = [Robot("heldout_rot45", 0), Robot("heldout_rot135_inverted", 1)]
    running = ServerThread(PolicyServer(policy, tmp_path / "skills"))
    try:
        results = run_robots(running.url, robots, config, episodes=3, seed=0)
        max_steps = int(config.eval.closed_loop_max_steps)
        acts = sum(np.where(r.served.success, r.served.steps_to_success, max_steps).sum() for r in results)
        assert running.server.batcher.stats.rows == acts  # every action of every episode came from the server
    finally:
        running.stop()
    assert len({r.skill_id for r in results}) == 2
    for result in results:
        reference = in_process_rollouts(policy, result.robot, config, episodes=3, seed=0)
        np.testing.assert_array_equal(result.served.success, reference.success)
        np.testing.assert_array_equal(result.served.steps_to_success, reference.steps_to_success)
        assert result.served.frames is not None
        assert result.served.frames.shape[1] > 1
        np.testing.assert_array_equal(result.served.frames, reference.frames)
        assert result.expert.success.mean() > 0.5  # the scenes are solvable: the scripted expert solves them
        assert all(i.startswith(("pick up", "touch")) for i in result.served.instructions)


def test_robots_are_named_lab_colon_task_and_bad_ones_are_refused(policy):
    labs = policy.config.data.datasets
    assert parse_robots("heldout_rot45:pick up, heldout_mirror:2", labs) == [
        Robot("heldout_rot45", 0),
        Robot("heldout_mirror", 2),
    ]
    with pytest.raises(InvalidInputError, match="no lab 'nowhere'"):
        parse_robots("nowhere:touch", labs)
    with pytest.raises(InvalidInputError, match="unknown task 'dance'"):
        parse_robots("heldout_rot45:dance", labs)


def test_the_command_writes_the_table_and_the_filmstrips(policy, trained_runs, tmp_path, monkeypatch):
    out = tmp_path / "example"
    argv = ["simulated_robots", "--workdir", str(trained_runs["mos_vla"]["workdir"]), "--episodes", "1"]
    monkeypatch.setattr(sys, "argv", [*argv, "--robots", "heldout_rot45:touch", "--output_dir", str(out)])
    simulated_robots.main()
    table = (out / "robots.md").read_text()
    assert "| heldout_rot45 / touch |" in table
    assert (out / "robots.png").stat().st_size > 0
