"""Raw layouts and hand-worked outputs: the OOD candidates of DATASETS.md section 3b and the LIBERO four."""

from __future__ import annotations

import numpy as np

from tests.data.oxe.case_helpers import Case, codes, col, hstack, scalars, seq, text, zeros
from tests.data.oxe.raw_rlds import Img

WV, RD = seq(3, 0.1), seq(3, 0.1, -1.0)


def nyu_door_opening() -> Case:
    steps = {
        "observation": {"image": Img(40), "natural_language_instruction": text("Open the Door")},
        "action": {
            "world_vector": WV,
            "rotation_delta": RD,
            "gripper_closedness_action": col(0, 0, -0.5, 0, 0.5),
            "terminate_episode": np.zeros((5, 3), np.int32),
        },
    }
    # first event: open at t2, so closed before; close at t4. Its only camera is a wrist camera: no primary
    return Case(
        "nyu_door_opening_surprising_effectiveness",
        steps,
        hstack(WV, RD, col(0, 0, 1, 1, 0)),
        zeros(8),
        "open the door",
        None,
    )


def columbia_pusht() -> Case:
    robot = seq(2, 0.1)
    steps = {
        "observation": {
            "image": Img(10),
            "wrist_image": Img(40),
            "robot_state": robot,
            "natural_language_instruction": text("Push the T"),
        },
        "action": {
            "world_vector": WV,
            "rotation_delta": RD,
            "gripper_closedness_action": scalars(0.1, 0.9, -1, 0, 0.5),
            "terminate_episode": scalars(0, 0, 0, 0, 1),
        },
    }
    return Case(
        "columbia_cairlab_pusht_real",
        steps,
        hstack(WV, RD, scalars(0.1, 0.9, -1, 0, 0.5)),
        hstack(robot, zeros(6)),
        "push the t",
        codes(10),
    )


def _native(
    name: str, obs: dict, action: np.ndarray, expected_action, proprio, sentence="Pick the Bottle", **more
) -> Case:
    steps = {"observation": obs, "action": action, "language_instruction": text(sentence), **more}
    return Case(name, steps, expected_action, proprio, sentence.lower(), codes(10))


def ucsd_pick_and_place() -> Case:
    state, a = seq(7, 0.1), seq(4, 0.01, 0.5)
    return _native(
        "ucsd_pick_and_place_dataset_converted_externally_to_rlds",
        {"image": Img(10), "state": state},
        a,
        hstack(a[:, :3], zeros(3), a[:, 3]),
        hstack(state[:, :6], zeros(1), state[:, 6]),
    )


def cmu_franka_exploration() -> Case:
    a = seq(8, 0.01, 0.5)
    return _native(
        "cmu_franka_exploration_dataset_converted_externally_to_rlds",
        {"highres_image": Img(10), "image": Img(40)},
        a,
        a[:, :7],
        zeros(8),
    )


def utokyo_xarm() -> Case:
    pose, a = seq(6, 0.1), seq(7, 0.01)
    return _native(
        "utokyo_xarm_pick_and_place_converted_externally_to_rlds",
        {"image": Img(10), "image2": Img(40), "hand_image": Img(70), "end_effector_pose": pose, "joint_state": seq(14)},
        a,
        a,
        hstack(pose, zeros(2)),
    )


def kaist() -> Case:
    state, a = seq(21, 0.1), seq(20, 0.01)
    return _native(
        "kaist_nonprehensile_converted_externally_to_rlds",
        {"image": Img(10), "state": state},
        a,
        hstack(a[:, :6], zeros(1)),
        hstack(state[:, -7:], zeros(1)),
    )


def asu_table_top() -> Case:
    state, ee, a = seq(7, 0.1), seq(6, 0.3), seq(7, 0.01)
    return _native(
        "asu_table_top_converted_externally_to_rlds",
        {"image": Img(10), "state": state},
        a,
        a,
        hstack(ee, zeros(1), state[:, 6]),
        ground_truth_states={"EE": ee, "bottle": seq(6)},
    )


def libero(suite: str, gripper: list[float], expected: list[float]) -> Case:
    state, a = seq(8, 0.1, 0.3), seq(7, 0.01)
    a[:, 6] = gripper
    case = _native(
        f"libero_{suite}_no_noops",
        {"image": Img(10), "wrist_image": Img(40), "state": state, "joint_state": seq(7)},
        a,
        hstack(a[:, :6], scalars(*expected)),
        hstack(state[:, :6], zeros(1), state[:, 6:8]),
        sentence=f"Put the {suite} Thing Away",
    )
    return Case(**{**case.__dict__, "version": "1.0.0"})


CASES = [
    nyu_door_opening(),
    columbia_pusht(),
    ucsd_pick_and_place(),
    cmu_franka_exploration(),
    utokyo_xarm(),
    kaist(),
    asu_table_top(),
    libero("spatial", [-1, -1, 1, 1, -1], [1, 1, 0, 0, 1]),
    libero("object", [1, -1, 1, -1, 0], [0, 1, 0, 1, 1]),
    libero("goal", [-1, 1, 1, 1, -1], [1, 0, 0, 0, 1]),
    libero("10", [0.5, -1, 1, -1, -1], [0.5, 1, 0, 1, 1]),
]
