"""The lab settings (datasets) of the robosuite benchmark.

As in the generated world (mosvla_jax/data/world/labs.py), every setting's expert does the same tasks in the
same scenes but reports actions in its own convention (conventions.py). Every episode draws its look from one
distribution shared by all settings (`config.data.generator.tints`, `camera_jitter`), so the image never tells
the setting; a setting's own `tint` / `camera_shift` is a fixed extra offset, a new camera, which the training
settings leave neutral and a held-out setting may use.

Fields of one setting (all required):
  simulator:         "robosuite" (tells these settings from the generated world's labs and real datasets).
  held_out:          never trained on; only adapted to and evaluated.
  weight:            mixture weight for training (probability ~ weight * number of transitions).
  rotation_deg:      the action frame is turned by this angle about the vertical (z).
  roll_deg:          ... after being turned by this angle about the front camera's axis (x): sideways and
                     up/down mix, which no turn about z gives (outside the span of the training settings).
  gain:              the xyz part of the action is multiplied by this factor.
  gripper_inverted:  the gripper is reported as 1 = closed instead of 1 = open.
  tint:              extra RGB multiplier on the image, on top of the episode's tint.
  camera_shift:      extra camera offset (dx, dy, dz) in metres, on top of the episode's jitter.
  action_noise:      std of Gaussian noise added to the reported xyz (the expert's imperfection).
"""

from __future__ import annotations

from ml_collections import ConfigDict

_NEUTRAL = (1.0, 1.0, 1.0)


def setting(
    *,
    rotation_deg: float = 0.0,
    roll_deg: float = 0.0,
    gain: float = 1.0,
    gripper_inverted: bool = False,
    tint: tuple[float, float, float] = _NEUTRAL,
    camera_shift: tuple[float, float, float] = (0.0, 0.0, 0.0),
    action_noise: float = 0.05,
    held_out: bool = False,
    weight: float = 1.0,
) -> ConfigDict:
    """One setting's ConfigDict with the fields documented in this module."""
    return ConfigDict(
        dict(
            simulator="robosuite",
            held_out=held_out,
            weight=weight,
            rotation_deg=float(rotation_deg),
            roll_deg=float(roll_deg),
            gain=float(gain),
            gripper_inverted=gripper_inverted,
            tint=tuple(float(t) for t in tint),
            camera_shift=tuple(float(s) for s in camera_shift),
            action_noise=float(action_noise),
        )
    )


def is_robosuite_setting(entry: ConfigDict) -> bool:
    """Whether a `config.data.datasets` entry is a robosuite setting."""
    return entry.get("simulator", "") == "robosuite"


def default_settings() -> ConfigDict:
    """Eight training settings (turns 0/90/180/270 deg x two gains x the gripper convention) and three held out.

    `heldout_rot45` and `heldout_rot135_inverted` (with a new camera tint and pose) lie inside the span of the
    training settings: an unseen turn and gain is a linear combination of seen ones. `heldout_roll90` does not:
    it reports up/down as sideways and sideways as up/down, which no turn about the vertical does.
    """
    return ConfigDict(
        dict(
            rs_rot000_g10=setting(rotation_deg=0, gain=1.0),
            rs_rot090_g10_inv=setting(rotation_deg=90, gain=1.0, gripper_inverted=True),
            rs_rot180_g06=setting(rotation_deg=180, gain=0.6),
            rs_rot270_g06_inv=setting(rotation_deg=270, gain=0.6, gripper_inverted=True),
            rs_rot000_g06_inv=setting(rotation_deg=0, gain=0.6, gripper_inverted=True),
            rs_rot090_g06=setting(rotation_deg=90, gain=0.6),
            rs_rot180_g10_inv=setting(rotation_deg=180, gain=1.0, gripper_inverted=True),
            rs_rot270_g10=setting(rotation_deg=270, gain=1.0),
            heldout_rot45=setting(rotation_deg=45, gain=0.8, held_out=True),
            heldout_rot135_inverted=setting(
                rotation_deg=135,
                gain=1.0,
                gripper_inverted=True,
                tint=(0.95, 1.0, 0.9),
                camera_shift=(0.0, 0.01, -0.01),
                held_out=True,
            ),
            heldout_roll90=setting(roll_deg=90, gain=1.0, held_out=True),
        )
    )
