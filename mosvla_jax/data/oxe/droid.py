"""DROID (1.0.0): the action transform, and the hard-coded bounds OpenVLA's DROID frame filter uses.

Not done here (they belong to the pipeline's trajectory/frame stages): swapping the two exterior views with
probability 0.5 per trajectory, and dropping frames whose normalised action is the normalised zero.
"""

from __future__ import annotations

import numpy as np

from mosvla_jax.data.oxe.gripper import invert_gripper_actions
from mosvla_jax.data.oxe.traj_ops import cat, copy_traj, f32, per_step
from mosvla_jax.data.tf_setup import tf

DROID_ACTION_Q01 = np.array(
    [
        -0.7776297926902771,
        -0.5803514122962952,
        -0.5795090794563293,
        -0.6464047729969025,
        -0.7041108310222626,
        -0.8895104378461838,
    ],
    np.float32,
)
DROID_ACTION_Q99 = np.array(
    [
        0.7597932070493698,
        0.5726242214441299,
        0.7351000607013702,
        0.6705610305070877,
        0.6464948207139969,
        0.8897542208433151,
    ],
    np.float32,
)
DROID_FILTER_TOLERANCE = 1e-5


def droid(traj: dict) -> dict:
    """droid: action_dict/cartesian_velocity[:, :6] (base frame) ++ 1 - action_dict/gripper_position;
    proprio = observation/cartesian_position (6) ++ observation/gripper_position (1): (T, 7).

    Only the step field `language_instruction` is used (not language_instruction_2 / _3).
    """
    out = copy_traj(traj)
    act = traj["action_dict"]
    velocity = f32(act["cartesian_velocity"])[:, :6]
    out["action"] = cat(velocity, invert_gripper_actions(per_step(act["gripper_position"])))
    obs = traj["observation"]
    out["observation"]["proprio"] = cat(per_step(obs["cartesian_position"]), per_step(obs["gripper_position"]))
    return out


def droid_normalized_zero() -> np.ndarray:
    """(6,) float32: where a zero action lands after BOUNDS_Q99 normalisation with the hard-coded DROID bounds."""
    return (2.0 * (0.0 - DROID_ACTION_Q01) / (DROID_ACTION_Q99 - DROID_ACTION_Q01 + 1e-8) - 1.0).astype(np.float32)


def droid_keep_frame(normalized_action: tf.Tensor) -> tf.Tensor:
    """(..., 7) normalised action -> (...) bool: True where some of the first 6 dims differ from the normalised
    zero by more than 1e-5 (OpenVLA keeps only those DROID frames)."""
    # the tf stubs leave Ellipsis out of Tensor.__getitem__
    first6 = tf.cast(normalized_action, tf.float32)[..., :6]  # pyright: ignore[reportArgumentType]
    diff = tf.abs(first6 - droid_normalized_zero())
    return tf.reduce_any(diff > DROID_FILTER_TOLERANCE, axis=-1)
