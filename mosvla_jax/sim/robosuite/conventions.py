"""How a lab setting reports the canonical action, and how its robot executes a reported one.

A canonical action (7,) is (dx, dy, dz, droll, dpitch, dyaw, gripper): xyz in robosuite's OSC_POSE input units
([-1, 1], 1 = the controller's largest step), no rotation (the expert keeps the gripper's orientation), and the
gripper as 1 = open, 0 = closed, as in the generated world. A setting reports xyz through the matrix
`gain * Rz(rotation_deg) @ Rx(roll_deg)` (Rz turns the action frame about the vertical, Rx about the front
camera's axis, which mixes sideways and up/down), flips the gripper when `gripper_inverted`, and adds its
expert's noise. Its robot inverts the deterministic part, so report-then-execute is the canonical action.
"""

from __future__ import annotations

import numpy as np
from ml_collections import ConfigDict

ACTION_DIM = 7
# The paper restricts motion to sideways (y) and up/down (z): the robot ignores forward/backward (x) commands.
FREE_AXES = np.array([False, True, True])


def convention_matrix(setting: ConfigDict) -> np.ndarray:
    """The (3, 3) matrix a setting reports canonical xyz through: gain * Rz(rotation_deg) @ Rx(roll_deg)."""
    yaw, roll = np.deg2rad(float(setting.rotation_deg)), np.deg2rad(float(setting.roll_deg))
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(roll), -np.sin(roll)], [0.0, np.sin(roll), np.cos(roll)]])
    return float(setting.gain) * rz @ rx


def report_action(canonical: np.ndarray, setting: ConfigDict, rng: np.random.Generator | None) -> np.ndarray:
    """The canonical action (7,) as the setting reports it (7,) float32; `rng` draws the setting's
    `action_noise` on xyz (None: no noise)."""
    action = np.asarray(canonical, np.float64).copy()
    action[:3] = convention_matrix(setting) @ action[:3]
    if rng is not None and float(setting.action_noise) > 0:
        action[:3] += rng.normal(0.0, float(setting.action_noise), size=3)
    if setting.gripper_inverted:
        action[6] = 1.0 - action[6]
    return action.astype(np.float32)


def canonical_action(reported: np.ndarray, setting: ConfigDict) -> np.ndarray:
    """What the setting's robot executes for a reported action (7,): the inverse convention, xyz clipped to
    [-1, 1] and kept to the free axes (sideways, up/down), no rotation. Returns the canonical action (7,)."""
    action = np.asarray(reported, np.float64).copy()
    if setting.gripper_inverted:
        action[6] = 1.0 - action[6]
    action[:3] = np.linalg.solve(convention_matrix(setting), action[:3])
    action[:3] = np.where(FREE_AXES, np.clip(action[:3], -1.0, 1.0), 0.0)
    action[3:6] = 0.0
    return action


def robosuite_action(canonical: np.ndarray) -> np.ndarray:
    """A canonical action (7,) as robosuite's Panda takes it (7,): OSC_POSE deltas, then the gripper in [-1, 1]
    with -1 = open and 1 = closed (a canonical gripper below 0.5 closes, as in the generated world)."""
    action = np.zeros(ACTION_DIM)
    action[:6] = canonical[:6]
    action[6] = -1.0 if canonical[6] >= 0.5 else 1.0
    return action
