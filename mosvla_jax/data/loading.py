"""A run's datasets by name: which ones its config lists, their tokenizer and statistics, and their splits held
in memory, each built from the run config (so every `config.data` field reaches every reader)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from ml_collections import ConfigDict

from mosvla_jax.data.data_dir import GENERATE_HINT, require_data_dir
from mosvla_jax.data.frame_set import FrameSet, materialise
from mosvla_jax.data.pipeline.config import PipelineConfig
from mosvla_jax.data.pipeline.trajectories import dataset_statistics
from mosvla_jax.data.prompts import TOKENIZER_FILE, PromptEncoder, Tokenizer
from mosvla_jax.data.rlds import check_datasets
from mosvla_jax.data.samples import episode_index, steps_of_frames
from mosvla_jax.errors import DataNotFoundError, InvalidInputError, UnknownDatasetError


def dataset_names(data_config: ConfigDict, held_out: bool | None = None) -> list[str]:
    """Sorted lab names of the config; `held_out` True/False selects held-out/training labs, None all."""
    return sorted(n for n, lab in data_config.datasets.items() if held_out is None or bool(lab.held_out) == held_out)


def check_dataset_names(data_config: ConfigDict, names: Sequence[str]) -> None:
    """Raise UnknownDatasetError listing the known labs if any of `names` is not a lab of the config."""
    known = dataset_names(data_config)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise UnknownDatasetError(f"unknown dataset(s) {unknown}; the config's labs are {known}")


def load_tokenizer(config: ConfigDict) -> Tokenizer:
    """The prompt tokenizer of `config.data` (default: the generator's `<data_dir>/tokenizer.model`)."""
    path = Path(config.data.tokenizer or Path(config.data.data_dir) / TOKENIZER_FILE)
    if not path.is_file():
        raise DataNotFoundError(
            f"no tokenizer model at {str(path)!r}; {GENERATE_HINT}, or set "
            "config.data.tokenizer to a sentencepiece model file"
        )
    tokenizer = Tokenizer(path)
    if tokenizer.vocab_size > config.model.llm.vocab_size:
        raise InvalidInputError(
            f"the tokenizer at {str(path)!r} has {tokenizer.vocab_size} ids but the model "
            f"embeds only model.llm.vocab_size={config.model.llm.vocab_size}; raise it"
        )
    return tokenizer


def prompt_encoder(config: ConfigDict) -> PromptEncoder:
    """The run's prompt tokeniser: `load_tokenizer(config)` at `config.data.max_prompt_tokens`."""
    return PromptEncoder(load_tokenizer(config), config.data.max_prompt_tokens)


def dataset_statistics_for(config: ConfigDict, names: Sequence[str]) -> dict[str, dict]:
    """{name: statistics} of each dataset (pipeline.trajectories.dataset_statistics: one pass, then cached).
    Actions are normalised with them when `config.data.normalize_actions` is on; the train loop saves them with
    every checkpoint either way, so a run's policy can be un-normalised for deployment."""
    cfg = PipelineConfig.from_config(config, names)
    check_datasets(cfg.data_dir, names)
    return {name: dataset_statistics(cfg.single(name), name) for name in names}


def load_split(
    config: ConfigDict, names: Sequence[str], split: str, statistics: dict[str, dict] | None = None
) -> list[FrameSet]:
    """`split` of each dataset in `names` held in memory, at the model's image size and prompt length (actions
    normalised with each dataset's statistics when `config.data.normalize_actions` is on; pass `statistics`
    when they are already at hand)."""
    return [load_frames(config, name, split, None, statistics) for name in names]


def split_index(config: ConfigDict, name: str, split: str) -> tuple[np.ndarray, list[str]]:
    """The steps (E,) and first instruction (E,) of each episode of one dataset's `split`, in file order, read
    without decoding an image (samples.episode_index): what seeded picks of a streamed split are drawn from."""
    check_dataset_names(config.data, [name])
    require_data_dir(config.data.data_dir)
    return episode_index(PipelineConfig.from_config(config, [name]).single(name), name, split)


def load_frames(
    config: ConfigDict,
    name: str,
    split: str,
    frames: np.ndarray | None = None,
    statistics: dict[str, dict] | None = None,
    lengths: np.ndarray | None = None,
) -> FrameSet:
    """Frames `frames` (sorted positions among the split's frames in file order; None: every frame) of one
    dataset's `split`, read in one pass that decodes only those images; as `load_split` otherwise. `lengths`:
    the split's episode lengths when already at hand (`split_index`), else counted first. The FrameSet's
    frame_index says which position each returned frame is."""
    check_dataset_names(config.data, [name])
    require_data_dir(config.data.data_dir)
    encoder = prompt_encoder(config)
    if not config.data.normalize_actions:
        statistics = {}
    elif statistics is None or name not in statistics:
        statistics = dataset_statistics_for(config, [name])
    cfg = PipelineConfig.from_config(config, [name]).single(name)
    steps = None
    if frames is not None:
        lengths = split_index(config, name, split)[0] if lengths is None else lengths
        steps = steps_of_frames(lengths, np.asarray(frames, np.int64))
    return materialise(cfg, name, split, encoder, statistics.get(name), steps)
