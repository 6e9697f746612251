"""Raw layouts and hand-worked outputs: RT-1-style datasets (action dicts), Bridge, taco_play, language_table, bc_z."""

from __future__ import annotations

import zlib

import numpy as np

from tests.data.oxe.case_helpers import Case, codes, col, hstack, scalars, seq, text, zeros
from tests.data.oxe.raw_rlds import Img

SENTENCE = "Pick Up The Red Cup."
LOWER = "pick up the red cup."


def _rt_action(gripper_key: str, gripper: np.ndarray, **more) -> dict:
    return {
        "world_vector": seq(3, 0.1),
        "rotation_delta": seq(3, 0.1, -1.0),
        gripper_key: gripper,
        "terminate_episode": np.zeros((5, 3), np.int32),
        **more,
    }


WV, RD = seq(3, 0.1), seq(3, 0.1, -1.0)


def fractal() -> Case:
    pose, closed = seq(7, 0.01, 0.5), col(0, 0, 1, 1, 0)
    # events: +0.5 at t1 closes (0), -0.5 at t3 opens (1); before the first event (a close) the gripper is open
    steps = {
        "observation": {
            "image": Img(10),
            "base_pose_tool_reached": pose,
            "gripper_closed": closed,
            "natural_language_instruction": text(SENTENCE),
        },
        "action": _rt_action("gripper_closedness_action", col(0, 0.5, 0, -0.5, 0)),
    }
    return Case(
        "fractal20220817_data", steps, hstack(WV, RD, col(1, 0, 0, 1, 1)), hstack(pose, closed), LOWER, codes(10)
    )


def kuka() -> Case:
    pose, closed = seq(7, 0.25, -2.0), col(1, 1, 0, 0, 1)
    packed = {
        "clip_function_input/base_pose_tool_reached": np.array([zlib.compress(r.tobytes()) for r in pose], object),
        "gripper_closed": np.array([zlib.compress(r.tobytes()) for r in closed], object),
    }
    steps = {
        "observation": {"image": Img(20), **packed, "natural_language_instruction": text("Grasp any object")},
        "action": _rt_action("gripper_closedness_action", col(0.05, 0.05, 0.2, 0, 0)),
    }
    # first event: close at t2; before it open
    return Case("kuka", steps, hstack(WV, RD, col(1, 1, 0, 0, 0)), hstack(pose, closed), "grasp any object", codes(20))


def _bridge(name: str, raw_gripper: list[float], kept_gripper: list[float], sentence: str) -> Case:
    n = 6
    state = (0.01 * np.arange(n * 7).reshape(n, 7) ** 2).astype(np.float32)
    action = seq(7, 0.5, 3.0, steps=n)
    action[0] = 0.0
    action[:, 6] = raw_gripper
    steps = {
        "observation": {"image_0": Img(10), "image_1": Img(50), "state": state},
        "action": action,
        "language_instruction": text(sentence, n),
    }
    moves = np.stack([state[t + 1, :6] - state[t, :6] for t in (1, 2, 3, 4)])  # original steps 1..4 are kept
    proprio = hstack(state[1:5, :6], np.zeros(4, np.float32), state[1:5, 6])
    return Case(
        name,
        steps,
        hstack(moves, np.array(kept_gripper, np.float32)),
        proprio,
        sentence.lower(),
        codes(10, [1, 2, 3, 4]),
        T=n,
        version="1.0.0",
    )


def bridge_orig() -> Case:
    # after dropping step 0: [1.0, 0.5, 0.02, 0.6, 0.7] -> 1, 0 (next decided is 0.02), 0, and the trailing
    # in-between 0.6, 0.7 both take the last raw value 0.7; the last step is then dropped
    return _bridge("bridge_orig", [0, 1.0, 0.5, 0.02, 0.6, 0.7], [1, 0, 0, 0.7], "Put the Spoon in the POT")


def bridge_dataset() -> Case:
    # after dropping step 0: [0.3, 0.99, 0.96, 0.01, 0.5] -> 1, 1, 1, 0, 0.5 (trailing: last raw) -> drop last
    return _bridge("bridge_dataset", [0, 0.3, 0.99, 0.96, 0.01, 0.5], [1, 1, 1, 0], "Open the drawer")


def taco_play() -> Case:
    robot = seq(15, 0.1)
    rel = seq(7, 0.01)
    rel[:, 6] = [-1, 1, 1, -1, 0.5]
    steps = {
        "observation": {
            "rgb_static": Img(30),
            "rgb_gripper": Img(60),
            "robot_obs": robot,
            "depth_static": seq(4, 1.0).reshape(5, 2, 2),
            "natural_language_instruction": text("Lift the Pink Block"),
        },
        "action": {"rel_actions_world": rel, "actions": seq(7), "rel_actions_gripper": seq(7)},
    }
    return Case(
        "taco_play",
        steps,
        hstack(rel[:, :6], scalars(0, 1, 1, 0, 0.5)),
        hstack(robot[:, :6], zeros(1), robot[:, 7]),
        "lift the pink block",
        codes(30),
    )


def jaco_play() -> Case:
    eef = seq(7, 0.1, 1.0)
    steps = {
        "observation": {
            "image": Img(10),
            "image_wrist": Img(40),
            "end_effector_cartesian_pos": eef,
            "joint_pos": seq(8),
            "natural_language_instruction": text(SENTENCE),
        },
        "action": {
            "world_vector": WV,
            "gripper_closedness_action": col(0, -1, 0, 1, 0),
            "terminate_episode": np.zeros((5, 3), np.int32),
        },
    }
    # first event: open at t1, so before it closed; close at t3
    return Case(
        "jaco_play",
        steps,
        hstack(WV, zeros(3), col(0, 1, 1, 0, 0)),
        hstack(eef[:, :6], zeros(1), eef[:, 6]),
        LOWER,
        codes(10),
    )


def berkeley_cable_routing() -> Case:
    robot = seq(7, 0.2)
    steps = {
        "observation": {
            "image": Img(10),
            "top_image": Img(40),
            "wrist45_image": Img(70),
            "robot_state": robot,
            "natural_language_instruction": text("Route cable"),
        },
        "action": {"world_vector": WV, "rotation_delta": RD, "terminate_episode": scalars(0, 0, 0, 0, 1)},
    }
    return Case(
        "berkeley_cable_routing", steps, hstack(WV, RD, zeros(1)), hstack(robot, zeros(1)), "route cable", codes(10)
    )


def roboturk() -> Case:
    steps = {
        "observation": {"front_rgb": Img(80), "natural_language_instruction": text("Create Tower")},
        "action": _rt_action("gripper_closedness_action", col(-1, 0, 0.3, 1, 2)),
    }
    # clip -> 0, 0, 0.3, 1, 1; invert -> 1, 1, 0.7, 0, 0
    return Case("roboturk", steps, hstack(WV, RD, col(1, 1, 0.7, 0, 0)), zeros(8), "create tower", codes(80))


def viola() -> Case:
    joints, gripper = seq(7, 0.3), seq(1, 0.5)
    steps = {
        "observation": {
            "agentview_rgb": Img(10),
            "eye_in_hand_rgb": Img(90),
            "joint_states": joints,
            "gripper_states": gripper,
            "ee_states": seq(16),
            "natural_language_instruction": text("Put the Bowl on the Plate"),
        },
        "action": _rt_action("gripper_closedness_action", scalars(0, 1, 1, -1, 0.5)),
    }
    return Case(
        "viola",
        steps,
        hstack(WV, RD, col(1, 0, 0, 1, 0.5)),
        hstack(joints, gripper),
        "put the bowl on the plate",
        codes(10),
    )


def berkeley_autolab_ur5() -> Case:
    robot = seq(15, 0.05)
    steps = {
        "observation": {
            "image": Img(10),
            "hand_image": Img(40),
            "image_with_depth": np.ones((5, 4, 4, 1), np.float32),
            "robot_state": robot,
            "natural_language_instruction": text("Take the Tiger"),
        },
        "action": _rt_action("gripper_closedness_action", scalars(0, 0, 1, 0, -1)),
    }
    return Case(
        "berkeley_autolab_ur5", steps, hstack(WV, RD, col(1, 1, 0, 0, 1)), robot[:, 6:14], "take the tiger", codes(10)
    )


def toto() -> Case:
    state = seq(7, 0.4)
    steps = {
        "observation": {"image": Img(10), "state": state, "natural_language_instruction": text("Pour")},
        "action": {
            "world_vector": WV,
            "rotation_delta": RD,
            "open_gripper": np.array([1, 0, 0, 1, 1], bool),
            "terminate_episode": scalars(0, 0, 0, 0, 1),
        },
    }
    return Case("toto", steps, hstack(WV, RD, col(1, 0, 0, 1, 1)), hstack(state, zeros(1)), "pour", codes(10))


def language_table() -> Case:
    sentence = "Push the Blue Cube next to the café"
    points = np.zeros((5, 48), np.int32)
    points[:, : len(sentence)] = [ord(c) for c in sentence]
    points[:, len(sentence) + 1 : len(sentence) + 4] = ord("x")  # after the first NUL: must be cut off
    effector, action = seq(2, 0.1), seq(2, -0.01)
    steps = {
        "observation": {
            "rgb": Img(10),
            "effector_translation": effector,
            "effector_target_translation": seq(2),
            "instruction": points,
        },
        "action": action,
    }
    return Case(
        "language_table",
        steps,
        hstack(action, zeros(4), np.ones(5, np.float32)),
        hstack(effector, zeros(6)),
        "push the blue cube next to the café",
        codes(10),
    )


def bc_z() -> Case:
    xyz, angle, close = seq(3, 0.1), seq(3, 0.2), col(0, 0, 1, 1, 0)
    target = np.zeros((5, 10), np.int64)
    target[:, 0] = [0, 1, 1, 0, 0]
    xyz_res, angle_res = seq(30, 0.01), seq(30, -0.01)
    steps = {
        "observation": {
            "image": Img(10),
            "present/xyz": xyz,
            "present/axis_angle": angle,
            "present/sensed_close": close,
            "natural_language_instruction": text("Place Grapes"),
        },
        "action": {
            "future/xyz_residual": xyz_res,
            "future/axis_angle_residual": angle_res,
            "future/target_close": target,
        },
    }
    return Case(
        "bc_z",
        steps,
        hstack(xyz_res[:, :3], angle_res[:, :3], col(1, 0, 0, 1, 1)),
        hstack(xyz, angle, zeros(1), close),
        "place grapes",
        codes(10),
    )


CASES = [
    fractal(),
    kuka(),
    bridge_orig(),
    bridge_dataset(),
    taco_play(),
    jaco_play(),
    berkeley_cable_routing(),
    roboturk(),
    viola(),
    berkeley_autolab_ur5(),
    toto(),
    language_table(),
    bc_z(),
]
