"""The pretrained OpenVLA as a method of the L1 table (Figure 5's reference): its `predict_action` on the same
scored val frames as MoS-VLA's rows, in the same action space.

MoS-VLA's rows are scored in its run's action space: BOUNDS_Q99-normalised with each dataset's own statistics
when `config.data.normalize_actions` is on (the gripper untouched, in [0, 1]), raw otherwise. OpenVLA's actions
are brought into that space: un-normalised with the checkpoint's statistics of the dataset (its unnorm_key)
where the checkpoint has them, else with the dataset's own statistics (an unseen dataset: OpenVLA is then judged
on its normalised output itself, with no second statistics mismatch added), then normalised with the dataset's
own statistics like the targets. The gripper is clipped to [0, 1], the targets' range.
"""

from __future__ import annotations

import copy

import numpy as np
from ml_collections import ConfigDict
from tqdm import tqdm

from mosvla_jax.data.loading import dataset_statistics_for, load_frames, split_index
from mosvla_jax.data.pipeline.statistics import normalize_bounds_q99, unnormalize_bounds_q99
from mosvla_jax.evaluation.l1_table import ResultRow, scored_val_frames
from mosvla_jax.policy.openvla import PretrainedPolicy

GRIPPER = 6  # the gripper dim of the 7-D EEF action (never normalised)


def scored_openvla_frames(config: ConfigDict, policy: PretrainedPolicy, name: str):
    """The val frames MoS-VLA's rows score (`scored_val_frames` of the run's config), read at OpenVLA's image
    size: a FrameSet of V frames."""
    at_openvla_size = copy.deepcopy(config)
    at_openvla_size.model.image_size = int(policy.model.image_size)
    lengths, _ = split_index(config, name, "val")
    scored = scored_val_frames(int(lengths.sum()), config.eval.max_val_samples, config.seed)
    return load_frames(at_openvla_size, name, "val", scored, lengths=lengths)


def unnorm_statistics(policy: PretrainedPolicy, name: str, own: dict) -> tuple[dict, str]:
    """The action statistics OpenVLA's output is un-normalised with for dataset `name`, and where they come from:
    the checkpoint's entry for `name` ("checkpoint"), else the dataset's own `own` ("dataset")."""
    if name in policy.info.statistics:
        return policy.info.statistics[name]["action"], "checkpoint"
    return own["action"], "dataset"


def to_run_space(normalized: np.ndarray, unnorm: dict, own: dict, normalizes: bool) -> np.ndarray:
    """OpenVLA's (B, 7) bin centres in [-1, 1] -> the run's action space (see the module docstring)."""
    mask = np.asarray(own["action"]["mask"], bool)
    raw = unnormalize_bounds_q99(normalized, unnorm, mask)
    out = normalize_bounds_q99(raw, own["action"], mask) if normalizes else raw
    out = np.array(out, np.float32)
    out[:, GRIPPER] = np.clip(out[:, GRIPPER], 0.0, 1.0)
    return out


def openvla_predictions(
    policy: PretrainedPolicy, config: ConfigDict, name: str, batch_size: int, progress: bool = True
) -> tuple[np.ndarray, np.ndarray, str]:
    """OpenVLA's actions (V, 7) on the scored val frames of `name`, in the run's action space, the targets
    (V, 7), and where the un-normalisation statistics came from. Batches of `batch_size`, padded so that one
    shape is compiled."""
    frames = scored_openvla_frames(config, policy, name)
    own = dataset_statistics_for(config, [name])[name]
    unnorm, origin = unnorm_statistics(policy, name, own)
    instructions = np.asarray(frames.instructions, dtype=object)[frames.prompt_ids]
    chunks = []
    starts = range(0, len(frames), batch_size)
    for start in tqdm(starts, desc=f"openvla {name}", unit="batch", disable=not progress, leave=False):
        rows = slice(start, start + batch_size)
        chunks.append(policy.normalized_actions(frames.images[rows], list(instructions[rows]), pad_to=batch_size))
    predictions = to_run_space(np.concatenate(chunks), unnorm, own, bool(config.data.normalize_actions))
    return predictions, frames.actions, origin


def openvla_row(
    policy: PretrainedPolicy, config: ConfigDict, name: str, held_out: bool, batch_size: int, label: str = "openvla"
) -> ResultRow:
    """The results.csv line of OpenVLA on dataset `name`: mean |a_hat - a| over the scored val frames and dims."""
    predictions, targets, _ = openvla_predictions(policy, config, name, batch_size)
    l1 = float(np.mean(np.abs(predictions - targets)))
    return ResultRow(
        dataset=name,
        held_out=held_out,
        method="openvla",
        calibration="none",
        num_calib=0,
        l1=l1,
        l1_q25=l1,
        l1_q75=l1,
        run=label,
    )
