"""The lab settings (contexts) of the generated default dataset.

A lab is one RLDS dataset. Its expert solves the same tasks in the same kind of scene, but reports actions in
its own convention, so one image and instruction do not determine the action; only a demonstration does.
The visual changes (tint, camera shift) are shared between labs with different conventions, so they do not
reveal the convention either.

Fields of one lab (all required):
  held_out:          never trained on; evaluated only (one-shot or few-sample calibration).
  weight:            mixture weight for training (probability ~ weight * number of transitions).
  rotation_deg:      the xy part of the action is reported in a frame rotated by this angle about z.
  mirror_x:          the reported x is negated after the rotation (a reflection: outside the span of rotations).
  gain:              the xyz part of the action is multiplied by this factor.
  gripper_inverted:  the gripper is reported as 1 = closed instead of 1 = open.
  tint:              per-channel RGB multiplier applied to the rendered image.
  camera_shift:      (dx, dy) pixels by which the camera view is shifted.
  action_noise:      std of Gaussian noise added to the reported xyz action (expert imperfection).

Add a lab by adding an entry here or in your own config (`config.data.labs.my_lab = lab(...)`).
"""

from ml_collections import ConfigDict

_NEUTRAL = (1.0, 1.0, 1.0)
_WARM = (1.0, 0.9, 0.8)
_COOL = (0.8, 0.9, 1.0)


def lab(*, rotation_deg: float = 0.0, mirror_x: bool = False, gain: float = 1.0,
        gripper_inverted: bool = False, tint: tuple[float, float, float] = _NEUTRAL,
        camera_shift: tuple[int, int] = (0, 0), action_noise: float = 0.05, held_out: bool = False,
        weight: float = 1.0) -> ConfigDict:
    """Return one lab's ConfigDict with the fields documented in this module."""
    return ConfigDict(dict(
        held_out=held_out, weight=weight, rotation_deg=float(rotation_deg), mirror_x=mirror_x,
        gain=float(gain), gripper_inverted=gripper_inverted, tint=tuple(float(t) for t in tint),
        camera_shift=tuple(int(s) for s in camera_shift), action_noise=float(action_noise),
    ))


def default_labs() -> ConfigDict:
    """Eight training labs (rotations 0/90/180/270 deg x two gains x gripper convention) and three held out.

    Held-out labs: `heldout_rot45` and `heldout_rot135_inverted` lie inside the span of the training labs
    (an unseen rotation angle and gain is a linear combination of seen ones); `heldout_mirror` does not
    (a reflection is not a combination of rotations).
    """
    return ConfigDict(dict(
        lab_rot000_g10=lab(rotation_deg=0, gain=1.0, tint=_NEUTRAL),
        lab_rot090_g10_inv=lab(rotation_deg=90, gain=1.0, gripper_inverted=True, tint=_WARM),
        lab_rot180_g06=lab(rotation_deg=180, gain=0.6, tint=_COOL),
        lab_rot270_g06_inv=lab(rotation_deg=270, gain=0.6, gripper_inverted=True, camera_shift=(2, -2)),
        lab_rot000_g06_inv=lab(rotation_deg=0, gain=0.6, gripper_inverted=True, tint=_COOL,
                               camera_shift=(-2, 1)),
        lab_rot090_g06=lab(rotation_deg=90, gain=0.6, camera_shift=(1, 2)),
        lab_rot180_g10_inv=lab(rotation_deg=180, gain=1.0, gripper_inverted=True, tint=_WARM,
                               camera_shift=(-1, -2)),
        lab_rot270_g10=lab(rotation_deg=270, gain=1.0, tint=_COOL, camera_shift=(2, 0)),
        heldout_rot45=lab(rotation_deg=45, gain=0.8, tint=(0.9, 1.0, 0.9), camera_shift=(0, 1),
                          held_out=True),
        heldout_rot135_inverted=lab(rotation_deg=135, gain=1.0, gripper_inverted=True, tint=_WARM,
                                    held_out=True),
        heldout_mirror=lab(rotation_deg=0, mirror_x=True, gain=1.0, tint=_NEUTRAL, camera_shift=(-1, 1),
                           held_out=True),
    ))
