"""Raw layouts and hand-worked outputs: mixture datasets with a flat action tensor, fmb, dobbe, droid."""

from __future__ import annotations

import numpy as np

from tests.data.oxe.case_helpers import Case, codes, hstack, rpy_to_quaternion, scalars, seq, text, zeros
from tests.data.oxe.raw_rlds import Img

RPY = [(0.1, 0.2, 0.3), (0.0, 0.0, 0.0), (-0.5, 0.4, 2.0), (0.3, -0.2, -1.0), (1.0, 0.0, 0.0)]


def _action(width: int, gripper_index: int = -1, gripper=None) -> np.ndarray:
    a = seq(width, 0.01, 0.2)
    if gripper is not None:
        a[:, gripper_index] = gripper
    return a


def _native(
    name: str,
    obs: dict,
    action: np.ndarray,
    expected_action,
    proprio,
    sentence="Stack the Blocks",
    primary: int = 10,
    **kwargs,
) -> Case:
    steps = {"observation": obs, "action": action, "language_instruction": text(sentence)}
    return Case(name, steps, expected_action, proprio, sentence.lower(), codes(primary), **kwargs)


def stanford_hydra() -> Case:
    state = seq(27, 0.1)
    a = _action(7, gripper=[1, 0, 1, 0, 0.5])
    return _native(
        "stanford_hydra_dataset_converted_externally_to_rlds",
        {"image": Img(10), "wrist_image": Img(40), "state": state},
        a,
        hstack(a[:, :6], scalars(0, 1, 0, 1, 0.5)),
        hstack(state[:, 0:3], state[:, 7:10], zeros(1), state[:, 24]),
    )


def _inverted_clipped(name: str, state_width: int, gripper, expected_gripper, proprio_slice=slice(0, 8)) -> Case:
    state = seq(state_width, 0.05, 1.0)
    a = _action(7, gripper=gripper)
    return _native(
        name,
        {"image": Img(10), "wrist_image": Img(40), "state": state},
        a,
        hstack(a[:, :6], scalars(*expected_gripper)),
        state[:, proprio_slice],
    )


def austin_buds() -> Case:  # clip -> 0, 0, 1, 1, 0.5 -> invert
    return _inverted_clipped(
        "austin_buds_dataset_converted_externally_to_rlds", 24, [-1, 0, 1, 2, 0.5], [1, 1, 0, 0, 0.5]
    )


def austin_sailor() -> Case:
    return _inverted_clipped(
        "austin_sailor_dataset_converted_externally_to_rlds", 8, [-1, 1, 0, 0.2, 3], [1, 0, 1, 0.8, 0]
    )


def austin_sirius() -> Case:
    return _inverted_clipped(
        "austin_sirius_dataset_converted_externally_to_rlds", 8, [1, 1, -1, -1, 0], [0, 0, 1, 1, 1]
    )


def utaustin_mutex() -> Case:
    return _inverted_clipped("utaustin_mutex", 24, [-1, -1, 1, 1, 0.5], [1, 1, 0, 0, 0.5])


def nyu_franka_play() -> Case:
    state = seq(13, 0.1)
    a = _action(15, gripper_index=13, gripper=[-1, 0.5, 2, 0, 1])
    obs = {"image": Img(10), "image_additional_view": Img(40), "depth": np.ones((5, 4, 4, 1), np.int32), "state": state}
    return _native(
        "nyu_franka_play_dataset_converted_externally_to_rlds",
        obs,
        a,
        hstack(a[:, 7:13], scalars(0, 0.5, 1, 0, 1)),
        hstack(state[:, -6:], zeros(2)),
    )


def furniture_bench() -> Case:
    state = seq(35, 0.1)
    a = _action(8, gripper=[-1, 0, 0.5, 1, 2])
    a[:, 3:7] = [rpy_to_quaternion(*rpy) for rpy in RPY]
    return _native(
        "furniture_bench_dataset_converted_externally_to_rlds",
        {"image": Img(10), "wrist_image": Img(40), "state": state},
        a,
        hstack(a[:, :3], np.array(RPY, np.float32), scalars(1, 1, 0.5, 0, 0)),
        hstack(state[:, :7], state[:, 34]),
    )


def ucsd_kitchen() -> Case:
    state = seq(21, 0.1)
    a = _action(8)
    return _native(
        "ucsd_kitchen_dataset_converted_externally_to_rlds",
        {"image": Img(10), "state": state},
        a,
        a[:, :7],
        hstack(state[:, :7], zeros(1)),
    )


def dlr_edan() -> Case:
    state = seq(7, 0.1)
    a = _action(7, gripper=[0, 1, 1.5, 1, 0])  # invert without clip: 1.5 -> -0.5
    return _native(
        "dlr_edan_shared_control_converted_externally_to_rlds",
        {"image": Img(10), "state": state},
        a,
        hstack(a[:, :6], scalars(1, 0, -0.5, 0, 1)),
        hstack(state, zeros(1)),
        sentence="ÖFFNE die Tür",
    )


def iamlab() -> Case:
    state = seq(20, 0.1)
    a = _action(8, gripper=[1, 0, 1, 0, 1])
    a[:, 3:7] = [rpy_to_quaternion(*rpy) for rpy in RPY]
    return _native(
        "iamlab_cmu_pickup_insert_converted_externally_to_rlds",
        {"image": Img(10), "wrist_image": Img(40), "state": state},
        a,
        hstack(a[:, :3], np.array(RPY, np.float32), scalars(1, 0, 1, 0, 1)),
        hstack(state[:, :7], state[:, 7]),
    )


def berkeley_fanuc() -> Case:
    state = seq(13, 0.1)
    state[:, 6] = [0, 1, 1, 0, 0]
    a = _action(6)
    return _native(
        "berkeley_fanuc_manipulation",
        {"image": Img(10), "wrist_image": Img(40), "state": state},
        a,
        hstack(a, scalars(1, 0, 0, 1, 1)),
        hstack(state[:, :6], zeros(1), state[:, 6]),
    )


def cmu_stretch() -> Case:
    state = seq(4, 0.1)
    a = _action(8)
    return _native(
        "cmu_stretch",
        {"image": Img(10), "state": state},
        a,
        a[:, :7],
        hstack(state[:, :3], zeros(3), zeros(1), state[:, 3]),
    )


def fmb() -> Case:
    pose, gripper = seq(7, 0.1), scalars(0, 0.5, 1, 1, 0)
    a = _action(7)
    obs = {
        "image_side_1": Img(10),
        "image_side_2": Img(40),
        "image_wrist_1": Img(70),
        "eef_pose": pose,
        "state_gripper_pose": gripper,
        "image_side_1_depth": np.ones((5, 4, 4), np.float32),
    }
    return _native("fmb_dataset", obs, a, a, hstack(pose, gripper), version="1.0.0")


def dobbe() -> Case:
    state = seq(7, 0.1)
    a = _action(7)
    return _native("dobbe", {"wrist_image": Img(90), "state": state}, a, a, state, primary=90, version="0.0.1")


def droid() -> Case:
    cartesian, gripper = seq(6, 0.1), seq(1, 0.2)
    velocity = seq(6, 0.01, -0.02)
    gripper_cmd = np.array([0, 0.3, 1, 1, 0], np.float32)[:, None]
    steps = {
        "observation": {
            "exterior_image_1_left": Img(10),
            "exterior_image_2_left": Img(40),
            "wrist_image_left": Img(70),
            "cartesian_position": cartesian,
            "gripper_position": gripper,
            "joint_position": seq(7),
        },
        "action": seq(7, 0.5),
        "language_instruction": text("Put the Marker in the Cup"),
        "language_instruction_2": text("Other Words"),
        "language_instruction_3": text(""),
        "action_dict": {"cartesian_velocity": velocity, "gripper_position": gripper_cmd, "joint_velocity": seq(7)},
    }
    return Case(
        "droid",
        steps,
        hstack(velocity, scalars(1, 0.7, 0, 0, 1)),
        hstack(cartesian, gripper),
        "put the marker in the cup",
        codes(10),
        version="1.0.0",
        metadata={"file_path": "/droid/ep0.h5", "recording_folderpath": "/droid/rec0"},
    )


CASES = [
    stanford_hydra(),
    austin_buds(),
    austin_sailor(),
    austin_sirius(),
    utaustin_mutex(),
    nyu_franka_play(),
    furniture_bench(),
    ucsd_kitchen(),
    dlr_edan(),
    iamlab(),
    berkeley_fanuc(),
    cmu_stretch(),
    fmb(),
    dobbe(),
    droid(),
]
