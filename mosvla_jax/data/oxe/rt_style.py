"""Datasets in the RT-1 layout: the action is a dict with `world_vector` (T, 3), `rotation_delta` (T, 3) and a
gripper field; the instruction is `observation/natural_language_instruction`.

Each transform maps a raw trajectory (dict of (T, ...) tensors) to one whose `action` is (T, 7) float32:
xyz delta, rpy delta, gripper with 1 = open, 0 = closed.
"""

from __future__ import annotations

from mosvla_jax.data.oxe.gripper import (
    clip_gripper_actions,
    invert_gripper_actions,
    rel2abs_gripper_actions,
)
from mosvla_jax.data.oxe.traj_ops import cat, column, copy_traj, f32, zeros
from mosvla_jax.data.tf_setup import tf


def _with_action(traj: dict, gripper: tf.Tensor, rotation: tf.Tensor | None = None) -> dict:
    """traj with action = world_vector ++ (rotation or rotation_delta) ++ gripper (T, 1)."""
    out = copy_traj(traj)
    act = traj["action"]
    rot = act["rotation_delta"] if rotation is None else rotation
    out["action"] = cat(act["world_vector"], rot, gripper)
    return out


def rel2abs_first(traj: dict) -> dict:
    """fractal20220817_data, nyu_door_opening: gripper = rel2abs(gripper_closedness_action[:, 0])."""
    g = rel2abs_gripper_actions(column(traj["action"]["gripper_closedness_action"])[:, 0])
    return _with_action(traj, g[:, None])


def kuka(traj: dict) -> dict:
    """kuka: as fractal, after decoding the ZLIB-compressed float32 state
    `clip_function_input/base_pose_tool_reached` (T,) bytes -> (T, 7) and `gripper_closed` (T,) bytes -> (T, 1)."""
    out = rel2abs_first(traj)
    for key, width in (("clip_function_input/base_pose_tool_reached", 7), ("gripper_closed", 1)):
        raw = tf.io.decode_raw(tf.io.decode_compressed(traj["observation"][key], compression_type="ZLIB"), tf.float32)
        out["observation"][key] = tf.reshape(raw, [-1, width])
    return out


def jaco_play(traj: dict) -> dict:
    """jaco_play: world_vector ++ zeros(3) ++ rel2abs(gripper_closedness_action[:, 0]); proprio keys
    state_eef = end_effector_cartesian_pos[:, :6], state_gripper = its last element."""
    g = rel2abs_gripper_actions(column(traj["action"]["gripper_closedness_action"])[:, 0])
    out = _with_action(traj, g[:, None], rotation=zeros(g, 3))
    pos = f32(traj["observation"]["end_effector_cartesian_pos"])
    out["observation"]["state_eef"] = pos[:, :6]
    out["observation"]["state_gripper"] = pos[:, -1:]
    return out


def berkeley_cable_routing(traj: dict) -> dict:
    """berkeley_cable_routing: world_vector ++ rotation_delta ++ a constant 0 gripper (the dataset has none)."""
    return _with_action(traj, zeros(traj["action"]["world_vector"], 1))


def inverted_clipped(traj: dict) -> dict:
    """roboturk, viola: gripper = 1 - clip(gripper_closedness_action, 0, 1)."""
    g = invert_gripper_actions(clip_gripper_actions(column(traj["action"]["gripper_closedness_action"])))
    return _with_action(traj, g)


def berkeley_autolab_ur5(traj: dict) -> dict:
    """berkeley_autolab_ur5: gripper = rel2abs(gripper_closedness_action); proprio key state = robot_state[6:14]."""
    out = rel2abs_first(traj)
    out["observation"]["state"] = f32(traj["observation"]["robot_state"])[:, 6:14]
    return out


def toto(traj: dict) -> dict:
    """toto: gripper = float(open_gripper) (already 1 = open)."""
    return _with_action(traj, column(traj["action"]["open_gripper"]))


def columbia_cairlab_pusht_real(traj: dict) -> dict:
    """columbia_cairlab_pusht_real: gripper_closedness_action used unconverted."""
    return _with_action(traj, column(traj["action"]["gripper_closedness_action"]))
