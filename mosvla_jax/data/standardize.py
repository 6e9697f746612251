"""Per-dataset standardisation: map one raw RLDS episode to (primary images, 7-D EEF actions, instruction).

Actions come out as OpenVLA uses them: xyz delta (3), rpy delta (3), gripper with 1 = open, 0 = closed. The
registry is keyed by dataset name; facts per dataset are in shared/oxe/DATASETS.md.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from mosvla_jax.errors import InvalidInputError

Standardized = dict[str, np.ndarray | str]  # {"images": (T, H, W, 3) uint8, "actions": (T, 7), "instruction"}


def binarize_gripper(values: np.ndarray, high: float = 0.95, low: float = 0.05) -> np.ndarray:
    """OpenVLA's gripper binarisation of a (T,) trajectory.

    Above `high` becomes 1, below `low` becomes 0; a value in between takes the value of the next step that is
    not in between (scanning from the end); in-between values at the very end keep their raw value.
    """
    out = np.asarray(values, np.float32).copy()
    upcoming: float | None = None
    for t in range(len(out) - 1, -1, -1):
        if out[t] > high:
            out[t] = upcoming = 1.0
        elif out[t] < low:
            out[t] = upcoming = 0.0
        elif upcoming is not None:
            out[t] = upcoming
    return out


def _instruction(episode: dict, name: str) -> str:
    return episode["language_instruction"][0].decode("utf-8").lower() if len(episode["action"]) else ""


def generated_lab(episode: dict, name: str) -> Standardized:
    """The generated default dataset is stored already standardised (image key `image`)."""
    return {"images": episode["observation"]["image"], "actions": episode["action"].astype(np.float32),
            "instruction": _instruction(episode, name)}


def bridge(episode: dict, name: str) -> Standardized:
    """BridgeData V2 as OpenVLA reads `bridge_orig`: primary camera `image_0`; drop the first step (its action
    is all zero); gripper = binarize(action[6]); dims 0-5 relabelled as state[t+1, :6] - state[t, :6]; drop the
    last step (it has no successor)."""
    for key in ("image_0", "state"):
        if key not in episode["observation"]:
            raise InvalidInputError(f"dataset {name!r}: the Bridge standardisation needs observation/{key}, "
                                    f"which this dataset's features lack (it has {sorted(episode['observation'])})")
    images = episode["observation"]["image_0"][1:]
    state = episode["observation"]["state"][1:].astype(np.float32)
    raw = episode["action"][1:].astype(np.float32)
    actions = np.concatenate([state[1:, :6] - state[:-1, :6], binarize_gripper(raw[:, 6])[:-1, None]], axis=1)
    return {"images": images[:-1], "actions": actions, "instruction": _instruction(episode, name)}


STANDARDIZATIONS: dict[str, Callable[[dict, str], Standardized]] = {
    "bridge_orig": bridge,
    "bridge_dataset": bridge,
}


def standardization_for(name: str) -> Callable[[dict, str], Standardized]:
    """The standardisation of dataset `name`; datasets not in the registry are read as generated labs."""
    return STANDARDIZATIONS.get(name, generated_lab)
