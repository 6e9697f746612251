"""Scripted experts of the robosuite tasks: canonical actions (conventions.py) from the simulator's state.

Each expert moves the grip site towards a waypoint with a proportional step (clipped to the controller's
largest), sideways and up/down only, and keeps a phase. It reads object positions the policy never sees; a
policy sees only the camera image and the instruction. With execution noise the next action corrects from the
state actually reached (DART-style data), and a failed grasp sends the lift expert back to its approach.
"""

from __future__ import annotations

import numpy as np

from mosvla_jax.sim.robosuite.conventions import ACTION_DIM
from mosvla_jax.sim.robosuite.scenes import POSITION_LIMIT, TaskScene

APPROACH_HEIGHT = 0.05  # m above the object while moving sideways towards it
ALIGNED = 0.006  # m: sideways error below which the expert descends the last part
AT_HEIGHT = 0.01  # m: height error below which it grasps / hooks
GRASP_STEPS = 6  # steps the gripper closes before lifting
LIFT_HEIGHT = 1.05  # m: grip-site height the lift expert raises the block to (the table top is at 0.8)
HOOK_OFFSET = 0.035  # m: the door expert's fingertips go this far behind the handle bar's centre (towards the door)


def _towards(goal: np.ndarray, position: np.ndarray, gripper: float) -> np.ndarray:
    action = np.zeros(ACTION_DIM)
    action[:3] = np.clip((goal - position) / POSITION_LIMIT, -1.0, 1.0)
    action[0] = 0.0  # forward/backward is the robot's to hold
    action[6] = gripper
    return action


class LiftExpert:
    """Lift: above the block sideways, down to its centre, close, raise to LIFT_HEIGHT."""

    def __init__(self) -> None:
        self.phase, self.closed_for = "approach", 0

    def act(self, scene: TaskScene) -> np.ndarray:
        """The canonical action (7,) for the scene's current state."""
        eef, block = scene.gripper_position, scene.object_position
        if self.phase == "lift" and eef[2] - block[2] > 0.06:  # the block stayed behind: open and retry
            self.phase, self.closed_for = "approach", 0
        if self.phase == "approach":
            gap = block[1] - eef[1]
            height = block[2] + (APPROACH_HEIGHT if abs(gap) > 2.5 * ALIGNED else -0.003)
            if abs(gap) < ALIGNED and abs(eef[2] - block[2]) < AT_HEIGHT:
                self.phase = "grasp"
            else:
                return _towards(np.array([eef[0], block[1], height]), eef, 1.0)
        if self.phase == "grasp":
            self.closed_for += 1
            if self.closed_for <= GRASP_STEPS:
                return _towards(np.array([eef[0], block[1], block[2] - 0.003]), eef, 0.0)
            self.phase = "lift"
        return _towards(np.array([eef[0], eef[1], LIFT_HEIGHT]), eef, 0.0)


class DoorExpert:
    """Door (latch off): the closed hand, turned a quarter, drops behind the handle bar and pulls it sideways."""

    def __init__(self) -> None:
        self.phase = "approach"

    def act(self, scene: TaskScene) -> np.ndarray:
        """The canonical action (7,) for the scene's current state."""
        eef, bar = scene.gripper_position, scene.object_position
        hook = bar + np.array([0.0, -HOOK_OFFSET, 0.0])
        if self.phase == "approach":
            gap = hook[1] - eef[1]
            height = hook[2] + (APPROACH_HEIGHT if abs(gap) > 1.5 * ALIGNED else 0.0)
            if abs(gap) < ALIGNED and abs(eef[2] - hook[2]) < AT_HEIGHT:
                self.phase = "pull"
            else:
                return _towards(np.array([eef[0], hook[1], height]), eef, 0.0)
        return _towards(np.array([eef[0], eef[1] + POSITION_LIMIT, hook[2]]), eef, 0.0)


def make_expert(task_name: str) -> LiftExpert | DoorExpert:
    """A fresh expert (phase reset) for one episode of `task_name`."""
    return LiftExpert() if task_name == "lift" else DoorExpert()
