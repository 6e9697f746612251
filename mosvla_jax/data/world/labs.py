"""The lab settings (contexts) of the generated default dataset.

A lab is one RLDS dataset. Its expert solves the same tasks in the same kind of scene, but reports actions in
its own convention, so one image and instruction do not determine the action; only a demonstration does.
Every episode draws its tint and camera shift from one distribution shared by all labs
(`config.data.generator.tints` / `max_camera_shift`), so the look does not reveal the convention either. A lab's
own `tint` / `camera_shift` are a fixed extra offset, a new camera: the training labs keep none, so they look
alike, and a held-out lab may have one to test a visual change on top of the new convention.

Fields of one lab (all required):
  held_out:          never trained on; evaluated only (one-shot or few-sample calibration).
  weight:            mixture weight for training (probability ~ weight * number of transitions).
  rotation_deg:      the xy part of the action is reported in a frame rotated by this angle about z.
  mirror_x:          the reported x is negated after the rotation (a reflection: outside the span of rotations).
  gain:              the xyz part of the action is multiplied by this factor.
  gripper_inverted:  the gripper is reported as 1 = closed instead of 1 = open.
  tint:              extra per-channel RGB multiplier on top of the episode's tint.
  camera_shift:      extra (dx, dy) pixels (of 64) on top of the episode's camera shift.
  action_noise:      std of Gaussian noise added to the reported xyz action (expert imperfection).

Add a lab by adding an entry here or in your own config (`config.data.datasets.my_lab = lab(...)`).
"""

from ml_collections import ConfigDict

_NEUTRAL = (1.0, 1.0, 1.0)


def lab(
    *,
    rotation_deg: float = 0.0,
    mirror_x: bool = False,
    gain: float = 1.0,
    gripper_inverted: bool = False,
    tint: tuple[float, float, float] = _NEUTRAL,
    camera_shift: tuple[int, int] = (0, 0),
    action_noise: float = 0.05,
    held_out: bool = False,
    weight: float = 1.0,
) -> ConfigDict:
    """Return one lab's ConfigDict with the fields documented in this module."""
    return ConfigDict(
        dict(
            held_out=held_out,
            weight=weight,
            rotation_deg=float(rotation_deg),
            mirror_x=mirror_x,
            gain=float(gain),
            gripper_inverted=gripper_inverted,
            tint=tuple(float(t) for t in tint),
            camera_shift=tuple(int(s) for s in camera_shift),
            action_noise=float(action_noise),
        )
    )


def default_labs() -> ConfigDict:
    """Eight training labs (rotations 0/90/180/270 deg x two gains x gripper convention) and three held out.

    Held-out labs: `heldout_rot45` and `heldout_rot135_inverted` lie inside the span of the training labs
    (an unseen rotation angle and gain is a linear combination of seen ones); `heldout_mirror` does not
    (a reflection is not a combination of rotations).
    """
    return ConfigDict(
        dict(
            lab_rot000_g10=lab(rotation_deg=0, gain=1.0),
            lab_rot090_g10_inv=lab(rotation_deg=90, gain=1.0, gripper_inverted=True),
            lab_rot180_g06=lab(rotation_deg=180, gain=0.6),
            lab_rot270_g06_inv=lab(rotation_deg=270, gain=0.6, gripper_inverted=True),
            lab_rot000_g06_inv=lab(rotation_deg=0, gain=0.6, gripper_inverted=True),
            lab_rot090_g06=lab(rotation_deg=90, gain=0.6),
            lab_rot180_g10_inv=lab(rotation_deg=180, gain=1.0, gripper_inverted=True),
            lab_rot270_g10=lab(rotation_deg=270, gain=1.0),
            heldout_rot45=lab(rotation_deg=45, gain=0.8, held_out=True),
            heldout_rot135_inverted=lab(
                rotation_deg=135, gain=1.0, gripper_inverted=True, tint=(0.95, 1.0, 0.9), held_out=True
            ),
            heldout_mirror=lab(rotation_deg=0, mirror_x=True, gain=1.0, camera_shift=(1, -1), held_out=True),
        )
    )
