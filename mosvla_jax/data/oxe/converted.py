"""Mixture datasets whose action is one float tensor (T, A) (mostly the "converted_externally_to_rlds" sets).

Each transform returns the trajectory with `action` (T, 7) float32 (xyz delta, rpy delta, gripper 1 = open) and
any derived observation keys the registry's proprio tuple names.
"""

from __future__ import annotations

from mosvla_jax.data.oxe.gripper import clip_gripper_actions, invert_gripper_actions
from mosvla_jax.data.oxe.rotations import quaternion_to_euler
from mosvla_jax.data.oxe.traj_ops import cat, copy_traj, f32, per_step, zeros


def first6_inverted_clipped(traj: dict) -> dict:
    """austin_buds, austin_sailor, austin_sirius, utaustin_mutex (and LIBERO): action[:, :6] ++
    1 - clip(action[:, -1], 0, 1)."""
    out = copy_traj(traj)
    a = f32(traj["action"])
    out["action"] = cat(a[:, :6], invert_gripper_actions(clip_gripper_actions(a[:, -1:])))
    return out


def first6_inverted(traj: dict) -> dict:
    """dlr_edan_shared_control: action[:, :6] ++ 1 - action[:, -1] (no clip)."""
    out = copy_traj(traj)
    a = f32(traj["action"])
    out["action"] = cat(a[:, :6], invert_gripper_actions(a[:, -1:]))
    return out


def drop_last_dim(traj: dict) -> dict:
    """ucsd_kitchen, cmu_franka_exploration: the action without its last dimension (T, 8) -> (T, 7)."""
    out = copy_traj(traj)
    out["action"] = f32(traj["action"])[:, :-1]
    return out


def identity(traj: dict) -> dict:
    """fmb_dataset, dobbe, utokyo_xarm, asu_table_top: the stored (T, 7) action used as it is (cast to float32)."""
    out = copy_traj(traj)
    out["action"] = f32(traj["action"])
    return out


def stanford_hydra(traj: dict) -> dict:
    """stanford_hydra: action[:, :6] ++ 1 - action[:, -1]; eef_state = state[:, 0:3] ++ state[:, 7:10],
    gripper_state = state[:, -3]."""
    out = first6_inverted(traj)
    s = f32(traj["observation"]["state"])
    out["observation"]["eef_state"] = cat(s[:, :3], s[:, 7:10])
    out["observation"]["gripper_state"] = s[:, -3:-2]
    return out


def austin_buds(traj: dict) -> dict:
    """austin_buds: first 6 ++ 1 - clip(last); state truncated to state[:, :8]."""
    out = first6_inverted_clipped(traj)
    out["observation"]["state"] = f32(traj["observation"]["state"])[:, :8]
    return out


utaustin_mutex = austin_buds  # same transform: first 6 ++ 1 - clip(last); state[:, :8]


def nyu_franka_play(traj: dict) -> dict:
    """nyu_franka_play: action[:, -8:-2] ++ clip(action[:, -2]); eef_state = state[:, -6:]."""
    out = copy_traj(traj)
    a = f32(traj["action"])
    out["action"] = cat(a[:, -8:-2], clip_gripper_actions(a[:, -2:-1]))
    out["observation"]["eef_state"] = f32(traj["observation"]["state"])[:, -6:]
    return out


def furniture_bench(traj: dict) -> dict:
    """furniture_bench: action[:, :3] ++ euler(quaternion action[:, 3:7]) ++ 1 - clip(action[:, -1]);
    state = state[:, :7] ++ state[:, -1]."""
    out = copy_traj(traj)
    a = f32(traj["action"])
    out["action"] = cat(
        a[:, :3], quaternion_to_euler(a[:, 3:7]), invert_gripper_actions(clip_gripper_actions(a[:, -1:]))
    )
    s = f32(traj["observation"]["state"])
    out["observation"]["state"] = cat(s[:, :7], s[:, -1:])
    return out


def ucsd_kitchen(traj: dict) -> dict:
    """ucsd_kitchen: the action without its last dim; joint_state = state[:, :7]."""
    out = drop_last_dim(traj)
    out["observation"]["joint_state"] = f32(traj["observation"]["state"])[:, :7]
    return out


def iamlab_cmu_pickup_insert(traj: dict) -> dict:
    """iamlab_cmu_pickup_insert: action[:, :3] ++ euler(action[:, 3:7]) ++ action[:, 7] (unchanged);
    joint_state = state[:, :7], gripper_state = state[:, 7]."""
    out = copy_traj(traj)
    a = f32(traj["action"])
    out["action"] = cat(a[:, :3], quaternion_to_euler(a[:, 3:7]), a[:, 7:8])
    s = f32(traj["observation"]["state"])
    out["observation"]["joint_state"] = s[:, :7]
    out["observation"]["gripper_state"] = s[:, 7:8]
    return out


def berkeley_fanuc_manipulation(traj: dict) -> dict:
    """berkeley_fanuc_manipulation: the 6-D action ++ 1 - observed gripper_state (no gripper action is stored);
    joint_state = state[:, :6], gripper_state = state[:, 6]."""
    out = copy_traj(traj)
    s = f32(traj["observation"]["state"])
    out["observation"]["joint_state"] = s[:, :6]
    out["observation"]["gripper_state"] = s[:, 6:7]
    out["action"] = cat(f32(traj["action"])[:, :6], invert_gripper_actions(s[:, 6:7]))
    return out


def cmu_stretch(traj: dict) -> dict:
    """cmu_stretch: the action without its last dim; eef_state = state[:, :3] ++ zeros(3),
    gripper_state = state[:, -1]."""
    out = drop_last_dim(traj)
    s = f32(traj["observation"]["state"])
    out["observation"]["eef_state"] = cat(s[:, :3], zeros(s, 3))
    out["observation"]["gripper_state"] = s[:, -1:]
    return out


def fmb(traj: dict) -> dict:
    """fmb_dataset: the stored action; proprio = eef_pose ++ state_gripper_pose."""
    out = identity(traj)
    obs = traj["observation"]
    out["observation"]["proprio"] = cat(per_step(obs["eef_pose"]), per_step(obs["state_gripper_pose"]))
    return out


def dobbe(traj: dict) -> dict:
    """dobbe: the stored action; proprio = state."""
    out = identity(traj)
    out["observation"]["proprio"] = per_step(traj["observation"]["state"])
    return out
