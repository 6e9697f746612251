"""Load the lab datasets a run needs, by name, with clear errors for unknown names or missing data."""

from __future__ import annotations

from ml_collections import ConfigDict

from mosvla_jax.data.frames import FrameSet, load_frames
from mosvla_jax.errors import UnknownDatasetError


def lab_names(data_config: ConfigDict, held_out: bool | None = None) -> list[str]:
    """Sorted lab names of the config; `held_out` True/False selects held-out/training labs, None all."""
    return sorted(n for n, lab in data_config.labs.items() if held_out is None or bool(lab.held_out) == held_out)


def check_dataset_names(data_config: ConfigDict, names: list[str]) -> None:
    """Raise UnknownDatasetError listing the known labs if any of `names` is not a lab of the config."""
    known = lab_names(data_config)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise UnknownDatasetError(f"unknown dataset(s) {unknown}; the config's labs are {known}")


def load_split(config: ConfigDict, names: list[str], split: str) -> list[FrameSet]:
    """Load `split` of each dataset in `names` at the model's image size and prompt length."""
    check_dataset_names(config.data, names)
    return [load_frames(config.data.data_dir, name, split, image_size=config.model.image_size,
                        max_tokens=config.data.max_prompt_tokens) for name in names]
