"""Datasets with their own action and language layouts: taco_play, language_table, bc_z."""

from __future__ import annotations

from mosvla_jax.data.oxe.gripper import clip_gripper_actions, invert_gripper_actions
from mosvla_jax.data.oxe.traj_ops import cat, column, copy_traj, f32, zeros
from mosvla_jax.data.tf_setup import tf


def codepoints_to_text(codepoints: tf.Tensor) -> tf.Tensor:
    """Unicode code points (T, N) int -> (T,) UTF-8 tf.string, each row cut at its first 0 (all N if none)."""
    cp = tf.cast(codepoints, tf.int32)
    is_nul = tf.equal(cp, 0)
    first_nul = tf.argmax(tf.cast(is_nul, tf.int32), axis=1, output_type=tf.int32)
    lengths = tf.where(tf.reduce_any(is_nul, axis=1), first_nul, tf.shape(cp)[1])
    ragged = tf.RaggedTensor.from_tensor(cp, lengths=lengths)  # pyright: ignore[reportAttributeAccessIssue]  # tf stubs lack from_tensor
    return tf.strings.unicode_encode(ragged, "UTF-8")


def language_table(traj: dict) -> dict:
    """language_table: the 2-D action (T, 2) -> [a0, a1, 0, 0, 0, 0, 1] (gripper always open); the instruction is
    observation/instruction (T, N) code points -> `language_instruction` (T,) string."""
    out = copy_traj(traj)
    a = f32(traj["action"])
    out["action"] = cat(a[:, :2], zeros(a, 4), tf.ones_like(a[:, :1]))
    out["language_instruction"] = codepoints_to_text(traj["observation"]["instruction"])
    return out


def taco_play(traj: dict) -> dict:
    """taco_play: action/rel_actions_world (T, 7) -> first 6 ++ clip(last, 0, 1) (-1 close ... 1 open becomes
    0 / 1); state_eef = robot_obs[:, :6], state_gripper = robot_obs[:, 7]."""
    out = copy_traj(traj)
    a = f32(traj["action"]["rel_actions_world"])
    out["action"] = cat(a[:, :6], clip_gripper_actions(a[:, -1:]))
    robot = f32(traj["observation"]["robot_obs"])
    out["observation"]["state_eef"] = robot[:, :6]
    out["observation"]["state_gripper"] = robot[:, 7:8]
    return out


def bc_z(traj: dict) -> dict:
    """bc_z: future/xyz_residual[:, :3] ++ future/axis_angle_residual[:, :3] ++
    1 - float(future/target_close[:, 0]) (target_close is 1 = close)."""
    out = copy_traj(traj)
    act = traj["action"]
    out["action"] = cat(
        f32(act["future/xyz_residual"])[:, :3],
        f32(act["future/axis_angle_residual"])[:, :3],
        invert_gripper_actions(column(act["future/target_close"])),
    )
    return out
