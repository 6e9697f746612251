"""Registry of the Open X-Embodiment datasets OpenVLA uses: where each keeps its camera, instruction and state,
and the TF transform that turns its raw trajectory into 7-D EEF_POS actions (facts: shared/oxe/DATASETS.md §3).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from enum import StrEnum

from mosvla_jax.data.oxe import converted, custom_layouts, ood, rt_style
from mosvla_jax.data.oxe.bridge import bridge
from mosvla_jax.data.oxe.droid import droid
from mosvla_jax.errors import InvalidInputError, UnknownDatasetError


class ProprioEncoding(StrEnum):
    """How the proprio keys of a dataset are laid out (all are 8 wide unless a spec says otherwise)."""

    POS_EULER = "pos_euler"  # xyz (3), rpy (3), pad (1), gripper (1)
    POS_QUAT = "pos_quat"  # xyz (3), quaternion (4), gripper (1)
    JOINT = "joint"  # 7 joints (padded if fewer), gripper (1)
    NONE = "none"  # no proprio: 8 zeros


class ActionEncoding(StrEnum):
    """The action encoding OpenVLA's config gives a dataset; only EEF_POS datasets are loaded."""

    EEF_POS = "eef_pos"
    JOINT_POS = "joint_pos"


LANGUAGE_NATIVE = "language_instruction"  # the step field `language_instruction`
LANGUAGE_OBSERVATION = "observation/natural_language_instruction"
LANGUAGE_CODEPOINTS = "observation/instruction:codepoints"  # language_table; its transform writes the string
NO_PROPRIO = (None,) * 8

Transform = Callable[[dict], dict]


@dataclass(frozen=True)
class DatasetSpec:
    """How to standardise one dataset.

    Attributes:
      name: the dataset name (TFDS folder under data_dir, statistics key, `dataset_name` of its frames).
      primary_image: observation key of the primary RGB camera, or None (the pipeline pads with a black image).
      language: where the instruction lives: LANGUAGE_NATIVE, LANGUAGE_OBSERVATION or LANGUAGE_CODEPOINTS.
      proprio: observation keys (after `transform`) concatenated into the proprio; each None is one zero.
      proprio_encoding: the layout label of that proprio.
      transform: raw trajectory (dict of (T, ...) tensors) -> trajectory with `action` (T', 7) float32.
      has_val_split: True if the dataset has a `val` split (else validation is train[95%:]).
      secondary_image, wrist_image: the other camera roles (unused by OpenVLA, kept for reference).
      action_encoding: EEF_POS, or JOINT_POS for datasets OpenVLA skips.
      proprio_dim: the proprio width the keys give, checked at trace time (None where the raw width is unknown).
      version: the TFDS version OpenVLA's download script uses (None if unknown).
    """

    name: str
    primary_image: str | None
    language: str
    proprio: tuple[str | None, ...]
    proprio_encoding: ProprioEncoding
    transform: Transform
    has_val_split: bool = False
    secondary_image: str | None = None
    wrist_image: str | None = None
    action_encoding: ActionEncoding = ActionEncoding.EEF_POS
    proprio_dim: int | None = 8
    version: str | None = "0.1.0"

    @property
    def supported(self) -> bool:
        """Whether OpenVLA loads this dataset (its actions are EEF_POS)."""
        return self.action_encoding == ActionEncoding.EEF_POS


E, Q, J, N = ProprioEncoding.POS_EULER, ProprioEncoding.POS_QUAT, ProprioEncoding.JOINT, ProprioEncoding.NONE
NATIVE, OBS = LANGUAGE_NATIVE, LANGUAGE_OBSERVATION
EEF_PAD_GRIPPER = ("eef_state", None, "gripper_state")


def _spec(
    name: str,
    primary: str | None,
    language: str,
    proprio: tuple[str | None, ...],
    encoding: ProprioEncoding,
    transform: Transform,
    **kwargs,
) -> DatasetSpec:
    return DatasetSpec(name, primary, language, proprio, encoding, transform, **kwargs)


_MIXTURE_SPECS = [
    _spec(
        "fractal20220817_data", "image", OBS, ("base_pose_tool_reached", "gripper_closed"), Q, rt_style.rel2abs_first
    ),
    _spec("kuka", "image", OBS, ("clip_function_input/base_pose_tool_reached", "gripper_closed"), Q, rt_style.kuka),
    _spec(
        "bridge_orig",
        "image_0",
        NATIVE,
        ("EEF_state", None, "gripper_state"),
        E,
        bridge,
        has_val_split=True,
        secondary_image="image_1",
        version="1.0.0",
    ),
    _spec(
        "taco_play",
        "rgb_static",
        OBS,
        ("state_eef", None, "state_gripper"),
        E,
        custom_layouts.taco_play,
        wrist_image="rgb_gripper",
    ),
    _spec(
        "jaco_play",
        "image",
        OBS,
        ("state_eef", None, "state_gripper"),
        E,
        rt_style.jaco_play,
        wrist_image="image_wrist",
    ),
    _spec(
        "berkeley_cable_routing",
        "image",
        OBS,
        ("robot_state", None),
        J,
        rt_style.berkeley_cable_routing,
        secondary_image="top_image",
        wrist_image="wrist45_image",
    ),
    _spec("roboturk", "front_rgb", OBS, NO_PROPRIO, N, rt_style.inverted_clipped),
    _spec(
        "viola",
        "agentview_rgb",
        OBS,
        ("joint_states", "gripper_states"),
        J,
        rt_style.inverted_clipped,
        wrist_image="eye_in_hand_rgb",
    ),
    _spec("berkeley_autolab_ur5", "image", OBS, ("state",), Q, rt_style.berkeley_autolab_ur5, wrist_image="hand_image"),
    _spec("toto", "image", OBS, ("state", None), J, rt_style.toto),
    _spec(
        "language_table",
        "rgb",
        LANGUAGE_CODEPOINTS,
        ("effector_translation",) + (None,) * 6,
        E,
        custom_layouts.language_table,
    ),
    _spec(
        "stanford_hydra_dataset_converted_externally_to_rlds",
        "image",
        NATIVE,
        EEF_PAD_GRIPPER,
        E,
        converted.stanford_hydra,
        wrist_image="wrist_image",
    ),
    _spec(
        "austin_buds_dataset_converted_externally_to_rlds",
        "image",
        NATIVE,
        ("state",),
        J,
        converted.austin_buds,
        wrist_image="wrist_image",
    ),
    _spec(
        "nyu_franka_play_dataset_converted_externally_to_rlds",
        "image",
        NATIVE,
        ("eef_state", None, None),
        E,
        converted.nyu_franka_play,
        secondary_image="image_additional_view",
    ),
    _spec(
        "furniture_bench_dataset_converted_externally_to_rlds",
        "image",
        NATIVE,
        ("state",),
        Q,
        converted.furniture_bench,
        wrist_image="wrist_image",
    ),
    _spec(
        "ucsd_kitchen_dataset_converted_externally_to_rlds",
        "image",
        NATIVE,
        ("joint_state", None),
        J,
        converted.ucsd_kitchen,
    ),
    _spec(
        "austin_sailor_dataset_converted_externally_to_rlds",
        "image",
        NATIVE,
        ("state",),
        Q,
        converted.first6_inverted_clipped,
        wrist_image="wrist_image",
    ),
    _spec(
        "austin_sirius_dataset_converted_externally_to_rlds",
        "image",
        NATIVE,
        ("state",),
        Q,
        converted.first6_inverted_clipped,
        wrist_image="wrist_image",
    ),
    _spec(
        "dlr_edan_shared_control_converted_externally_to_rlds",
        "image",
        NATIVE,
        ("state", None),
        E,
        converted.first6_inverted,
    ),
    _spec(
        "iamlab_cmu_pickup_insert_converted_externally_to_rlds",
        "image",
        NATIVE,
        ("joint_state", "gripper_state"),
        J,
        converted.iamlab_cmu_pickup_insert,
        wrist_image="wrist_image",
    ),
    _spec("utaustin_mutex", "image", NATIVE, ("state",), J, converted.utaustin_mutex, wrist_image="wrist_image"),
    _spec(
        "berkeley_fanuc_manipulation",
        "image",
        NATIVE,
        ("joint_state", None, "gripper_state"),
        J,
        converted.berkeley_fanuc_manipulation,
        wrist_image="wrist_image",
    ),
    _spec("cmu_stretch", "image", NATIVE, EEF_PAD_GRIPPER, E, converted.cmu_stretch),
    _spec(
        "bc_z",
        "image",
        OBS,
        ("present/xyz", "present/axis_angle", None, "present/sensed_close"),
        E,
        custom_layouts.bc_z,
    ),
    _spec(
        "fmb_dataset",
        "image_side_1",
        NATIVE,
        ("proprio",),
        E,
        converted.fmb,
        secondary_image="image_side_2",
        wrist_image="image_wrist_1",
        proprio_dim=None,
        version=None,
    ),
    _spec("dobbe", "wrist_image", NATIVE, ("proprio",), E, converted.dobbe, proprio_dim=None, version="0.0.1"),
    _spec(
        "droid",
        "exterior_image_1_left",
        NATIVE,
        ("proprio",),
        Q,
        droid,
        secondary_image="exterior_image_2_left",
        wrist_image="wrist_image_left",
        proprio_dim=7,
        version="1.0.0",
    ),
]

_OOD_SPECS = [
    _spec(
        "nyu_door_opening_surprising_effectiveness",
        None,
        OBS,
        NO_PROPRIO,
        N,
        rt_style.rel2abs_first,
        wrist_image="image",
    ),
    _spec(
        "columbia_cairlab_pusht_real",
        "image",
        OBS,
        ("robot_state",) + (None,) * 6,
        E,
        rt_style.columbia_cairlab_pusht_real,
        wrist_image="wrist_image",
    ),
    _spec(
        "ucsd_pick_and_place_dataset_converted_externally_to_rlds",
        "image",
        NATIVE,
        EEF_PAD_GRIPPER,
        E,
        ood.ucsd_pick_and_place,
    ),
    _spec(
        "cmu_franka_exploration_dataset_converted_externally_to_rlds",
        "highres_image",
        NATIVE,
        NO_PROPRIO,
        N,
        converted.drop_last_dim,
    ),
    _spec(
        "utokyo_xarm_pick_and_place_converted_externally_to_rlds",
        "image",
        NATIVE,
        ("end_effector_pose", None, None),
        E,
        converted.identity,
        secondary_image="image2",
        wrist_image="hand_image",
    ),
    _spec(
        "berkeley_mvp_converted_externally_to_rlds",
        None,
        NATIVE,
        ("pose", "gripper"),
        Q,
        ood.berkeley_mvp,
        wrist_image="hand_image",
        action_encoding=ActionEncoding.JOINT_POS,
    ),
    _spec(
        "kaist_nonprehensile_converted_externally_to_rlds",
        "image",
        NATIVE,
        ("state_last7", None),
        Q,
        ood.kaist_nonprehensile,
    ),
    _spec("asu_table_top_converted_externally_to_rlds", "image", NATIVE, EEF_PAD_GRIPPER, E, ood.asu_table_top),
] + [
    _spec(
        f"libero_{suite}_no_noops",
        "image",
        NATIVE,
        ("EEF_state", None, "gripper_state"),
        E,
        ood.libero,
        wrist_image="wrist_image",
        proprio_dim=9,
        version="1.0.0",
    )
    for suite in ("spatial", "object", "goal", "10")
]

SPECS: dict[str, DatasetSpec] = {spec.name: spec for spec in _MIXTURE_SPECS + _OOD_SPECS}
SPECS["bridge_dataset"] = replace(SPECS["bridge_orig"], name="bridge_dataset")  # same settings and transform


def spec_for(name: str) -> DatasetSpec:
    """The DatasetSpec of dataset `name`.

    Raises:
      UnknownDatasetError listing the known names, if `name` is not registered.
      InvalidInputError if the dataset is registered but OpenVLA does not load it (JOINT_POS actions).
    """
    if name not in SPECS:
        raise UnknownDatasetError(
            f"no Open X-Embodiment standardisation for dataset {name!r}; known datasets: {', '.join(sorted(SPECS))}"
        )
    spec = SPECS[name]
    check_supported(spec)
    return spec


def check_supported(spec: DatasetSpec) -> None:
    """Raise InvalidInputError if OpenVLA cannot train on `spec`'s dataset (its action encoding is not EEF_POS)."""
    if not spec.supported:
        raise InvalidInputError(
            f"dataset {spec.name!r} has {spec.action_encoding.name} actions; OpenVLA only "
            "loads EEF_POS (and EEF_R6) datasets and skips this one, so it cannot be "
            "standardised to 7-D end-effector actions. Remove it from the mixture."
        )
