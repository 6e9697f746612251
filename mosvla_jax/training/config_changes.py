"""What a resumed run may change in its config, and the history of the changes it made.

A run resumes only with the config its checkpoint was trained with. `train.allow_config_change=True` accepts
the changes that leave the checkpoint meaningful (more steps, the learning-rate schedule, how often to log,
save or recalibrate, where the data lives, the mesh); changes of what was learned (architecture, seed, method,
datasets, losses) are refused either way, since the restored state would not be that run's.
"""

from __future__ import annotations

import json
from typing import Any

from ml_collections import ConfigDict

from mosvla_jax.errors import ConfigMismatchError

# never compared: where this copy of the run lives and how its processes find each other
IGNORED = ("workdir", "distributed.", "train.allow_config_change")
# accepted with train.allow_config_change=True
COMPATIBLE = (
    "train.steps",
    "train.learning_rate",
    "train.warmup_steps",
    "train.lr_decay_steps",
    "train.log_every",
    "train.checkpoint_every",
    "train.keep_checkpoints",
    "train.keep_every",
    "train.max_bad_steps_in_a_row",
    "calibration.every",
    "calibration.buffer_size",
    "calibration.samples",
    "calibration.max_age",
    "calibration.stagger",
    "calibration.solver",
    "calibration.forward_batch",
    "calibration.on_device",
    "calibration.on_restore",
    "data.data_dir",
    "data.statistics_cache",
    "data.num_parallel_reads",
    "model.remat",
    "mesh.",
    "eval.",
)
ABSENT = "(absent)"


def flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    """{"a.b.c": leaf} of a nested dict (a config's JSON form); lists stay leaves."""
    if not isinstance(tree, dict):
        return {prefix[:-1]: tree}
    out: dict[str, Any] = {}
    for key, value in tree.items():
        out.update(flatten(value, f"{prefix}{key}."))
    return out


def _matches(field: str, patterns: tuple[str, ...]) -> bool:
    return any(field == p or (p.endswith(".") and field.startswith(p)) for p in patterns)


def config_differences(stored_json: str, config: ConfigDict) -> dict[str, tuple[Any, Any]]:
    """{field: (stored value, current value)} for every compared field that differs (ABSENT where a side lacks it).

    Args:
      stored_json: the checkpoint's `meta["config"]`; config: the config of the run being resumed.
    """
    stored, current = flatten(json.loads(stored_json)), flatten(json.loads(config.to_json()))
    fields = sorted(set(stored) | set(current))
    return {
        f: (stored.get(f, ABSENT), current.get(f, ABSENT))
        for f in fields
        if not _matches(f, IGNORED) and stored.get(f, ABSENT) != current.get(f, ABSENT)
    }


def _listing(changes: dict[str, tuple[Any, Any]]) -> str:
    return "; ".join(f"{field}: {old!r} -> {new!r}" for field, (old, new) in changes.items())


def check_resume_config(
    meta: dict[str, Any], config: ConfigDict, step: int, *, finished: bool = False
) -> list[dict[str, Any]]:
    """The config history to save with the resumed run's checkpoints, after checking the config may resume.

    Args:
      meta: the restored checkpoint's metadata ("config", optional "config_history"); config: the new run's;
      step: the restored step; finished: the checkpoint has reached config.train.steps, so nothing will train:
        only the fields that change what was learned are checked (the run is restored into the new config's
        architecture to be reported).
    Returns:
      the stored history, plus {"step": step, "changes": {field: [old, new]}} when changes were accepted.
    Raises:
      ConfigMismatchError listing the differing fields: always for incompatible ones, and for compatible ones
      unless config.train.allow_config_change is True.
    """
    history = list(meta.get("config_history", []))
    changes = config_differences(meta["config"], config)
    if not changes:
        return history
    incompatible = {f: v for f, v in changes.items() if not _matches(f, COMPATIBLE)}
    if incompatible:
        raise ConfigMismatchError(
            f"the checkpoint at step {step} was trained with another config, and these fields cannot change on "
            f"resume: {_listing(incompatible)}. Use the original values, or a new --config.workdir for a new run"
        )
    if finished:
        return history
    if not bool(config.train.allow_config_change):
        raise ConfigMismatchError(
            f"the checkpoint at step {step} was trained with another config: {_listing(changes)}. To resume with "
            "these changes, add --config.train.allow_config_change=True (they are then recorded in the "
            "checkpoint's config_history); otherwise use the original values"
        )
    return [*history, {"step": step, "changes": {f: [old, new] for f, (old, new) in changes.items()}}]
