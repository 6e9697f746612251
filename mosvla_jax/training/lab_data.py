"""Load the lab datasets a run needs, by name, with clear errors for unknown names or missing data."""

from __future__ import annotations

from pathlib import Path

from ml_collections import ConfigDict

from mosvla_jax.data.frames import FrameSet, load_frames
from mosvla_jax.data.prompts import TOKENIZER_FILE, Tokenizer
from mosvla_jax.data.rlds import GENERATE_HINT, require_data_dir
from mosvla_jax.errors import DataNotFoundError, InvalidInputError, UnknownDatasetError


def lab_names(data_config: ConfigDict, held_out: bool | None = None) -> list[str]:
    """Sorted lab names of the config; `held_out` True/False selects held-out/training labs, None all."""
    return sorted(n for n, lab in data_config.labs.items() if held_out is None or bool(lab.held_out) == held_out)


def check_dataset_names(data_config: ConfigDict, names: list[str]) -> None:
    """Raise UnknownDatasetError listing the known labs if any of `names` is not a lab of the config."""
    known = lab_names(data_config)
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


def dataset_statistics_for(config: ConfigDict, names: list[str]) -> dict[str, dict]:
    """{name: statistics} of each dataset (stream.pipeline.dataset_statistics: one pass, then cached). Actions
    are normalised with them when `config.data.normalize_actions` is on; the train loop saves them with every
    checkpoint either way, so a run's policy can be un-normalised for deployment."""
    from mosvla_jax.data.stream.pipeline import StreamConfig, dataset_statistics

    cfg = StreamConfig(
        data_dir=str(config.data.data_dir),
        datasets=tuple((n, 1.0) for n in names),
        image_size=config.model.image_size,
        batch_size=1,
        statistics_cache=config.data.get("statistics_cache", ""),
    )
    return {name: dataset_statistics(cfg, name) for name in names}


def load_split(
    config: ConfigDict, names: list[str], split: str, statistics: dict[str, dict] | None = None
) -> list[FrameSet]:
    """Load `split` of each dataset in `names` at the model's image size and prompt length (actions normalised
    with each dataset's statistics when `config.data.normalize_actions` is on; pass `statistics` when they are
    already at hand)."""
    check_dataset_names(config.data, names)
    require_data_dir(config.data.data_dir)
    tokenizer = load_tokenizer(config)
    if not config.data.get("normalize_actions", False):
        statistics = {}
    elif statistics is None:
        statistics = dataset_statistics_for(config, names)
    return [
        load_frames(
            config.data.data_dir,
            name,
            split,
            image_size=config.model.image_size,
            max_tokens=config.data.max_prompt_tokens,
            tokenizer=tokenizer,
            statistics=statistics.get(name),
            on_bad_data=config.data.on_bad_data,
            num_parallel_reads=config.data.num_parallel_reads,
        )
        for name in names
    ]
