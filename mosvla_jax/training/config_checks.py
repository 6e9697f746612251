"""Every config value checked before any data is read or any directory is written.

`validate_config(config)` raises one InvalidInputError naming the first bad field, its value and what it
accepts. train() calls it first thing, and eval calls it on each run's stored config. Checks
that need the devices (the batch against the mesh) are in `validate_against_devices`, which runs right after
the distributed start-up, still before the data, with `check_batch_memory` (a batch too large for the machine).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any, NoReturn

from ml_collections import ConfigDict

from mosvla_jax.data.data_dir import require_data_dir
from mosvla_jax.errors import InvalidInputError

METHODS = ("mos_vla", "baseline")
DTYPES = ("float32", "bfloat16")
SOURCES = ("memory", "stream")
BAD_DATA_POLICIES = ("error", "skip")
CALIBRATION_SAMPLES = ("buffers", "recent")


def _fail(field: str, value: Any, wants: str) -> NoReturn:
    raise InvalidInputError(f"config.{field}={value!r} is not valid: it must be {wants}")


def _integer(config: ConfigDict, field: str, minimum: int, *, allowed: Iterable[int] = ()) -> int:
    value = _lookup(config, field)
    allowed = tuple(allowed)
    ok = isinstance(value, int) and not isinstance(value, bool) and (value >= minimum or value in allowed)
    if not ok:
        extra = f" (or {' / '.join(map(str, allowed))})" if allowed else ""
        _fail(field, value, f"an integer >= {minimum}{extra}")
    return value


def _number(config: ConfigDict, field: str, minimum: float, *, strictly_above: bool = False) -> float:
    value = _lookup(config, field)
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value > minimum if strictly_above else value >= minimum)
    if not ok:
        _fail(field, value, f"a finite number {'>' if strictly_above else '>='} {minimum}")
    return float(value)


def _choice(config: ConfigDict, field: str, choices: Iterable[str]) -> str:
    value = _lookup(config, field)
    choices = tuple(choices)
    if value not in choices:
        _fail(field, value, f"one of {choices}")
    return value


def _lookup(config: ConfigDict, field: str) -> Any:
    node: Any = config
    for part in field.split("."):
        if not isinstance(node, ConfigDict) or part not in node:
            raise InvalidInputError(
                f"config.{field} is missing; start from a config in configs/ (e.g. "
                "configs/tiny.py), which defines every field"
            )
        node = node[part]
    return node


def validate_config(config: ConfigDict) -> None:
    """Check every field a training run reads (config: a full run config, e.g. configs/tiny.py).

    Raises:
      InvalidInputError naming the first bad field, its value and what it accepts.
    """
    _no_empty_fields(config)
    method = _choice(config, "method", METHODS)
    _integer(config, "seed", 0)
    _check_workdir(config)
    _check_data(config)
    validate_model_config(config)
    _check_train(config)
    _check_mesh_and_hosts(config)
    _check_calibration(config, method)
    validate_eval_config(config)


def _no_empty_fields(config: ConfigDict, prefix: str = "") -> None:
    for key, value in config.items():
        if value is None:
            raise InvalidInputError(f"config.{prefix}{key} is None; give it a value (the config file documents it)")
        if isinstance(value, ConfigDict):
            _no_empty_fields(value, f"{prefix}{key}.")


def _flag(config: ConfigDict, field: str) -> bool:
    value = _lookup(config, field)
    if not isinstance(value, bool):
        _fail(field, value, "True or False")
    return value


def _text(config: ConfigDict, field: str, *, non_empty: bool = False) -> str:
    value = _lookup(config, field)
    if not isinstance(value, str) or (non_empty and not value.strip()):
        _fail(field, value, "a non-empty string" if non_empty else "a string")
    return value


def _numbers(
    config: ConfigDict, field: str, length: int, minimum: float, *, strictly_above: bool = False
) -> tuple[float, ...]:
    value = _lookup(config, field)
    ok = (
        isinstance(value, list | tuple)
        and len(value) == length
        and all(
            isinstance(v, int | float)
            and not isinstance(v, bool)
            and math.isfinite(v)
            and (v > minimum if strictly_above else v >= minimum)
            for v in value
        )
    )
    if not ok:
        _fail(field, value, f"{length} finite numbers {'>' if strictly_above else '>='} {minimum}")
    return tuple(value)


def _counts(config: ConfigDict, field: str) -> tuple[int, ...]:
    value = _lookup(config, field)
    if not isinstance(value, list | tuple) or not all(
        isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in value
    ):
        _fail(field, value, "a tuple of integers >= 1")
    return tuple(value)


def _check_workdir(config: ConfigDict) -> None:
    workdir = _lookup(config, "workdir")
    if not isinstance(workdir, str) or not workdir.strip():
        _fail("workdir", workdir, "a directory path")
    path = Path(workdir)
    if path.exists() and not path.is_dir():
        raise InvalidInputError(f"config.workdir={workdir!r} is a file, not a directory; choose another workdir")
    for parent in path.absolute().parents:  # the first existing ancestor must be a folder
        if parent.exists():
            if not parent.is_dir():
                raise InvalidInputError(f"config.workdir={workdir!r} cannot be created: {str(parent)!r} is a file")
            break


def _check_data(config: ConfigDict) -> None:
    _text(config, "data.data_dir", non_empty=True)
    for field in ("tokenizer", "statistics_cache"):
        _text(config, f"data.{field}")
    for field in ("normalize_actions", "augment"):
        _flag(config, f"data.{field}")
    _integer(config, "data.image_size", 1)
    _integer(config, "data.max_prompt_tokens", 2)
    _choice(config, "data.source", SOURCES)
    _integer(config, "data.shuffle_buffer", 1)
    _choice(config, "data.on_bad_data", BAD_DATA_POLICIES)
    _integer(config, "data.num_parallel_reads", 1)
    datasets = _lookup(config, "data.datasets")
    if not isinstance(datasets, ConfigDict) or not datasets:
        _fail("data.datasets", datasets, "a non-empty mapping of dataset name to its settings")
    training = [name for name in datasets if not _flag(config, f"data.datasets.{name}.held_out")]
    if not training:
        raise InvalidInputError(
            "config.data.datasets has no training dataset (every one is held_out); mark at least one "
            "with held_out=False"
        )
    for name in training:
        weight = _lookup(config, f"data.datasets.{name}.weight")
        if not isinstance(weight, int | float) or isinstance(weight, bool) or not math.isfinite(weight) or weight <= 0:
            _fail(f"data.datasets.{name}.weight", weight, "a finite number > 0 for a training dataset")


def validate_model_config(config: ConfigDict) -> None:
    """Check the `config.model` fields (and the tokenizer size against the vocabulary).

    Raises:
      InvalidInputError naming the first bad field.
    """
    size = _integer(config, "model.image_size", 1)
    _integer(config, "model.action_dim", 1)
    _integer(config, "model.proprio_dim", 0)
    _choice(config, "model.dtype", DTYPES)
    _flag(config, "model.remat")
    _text(config, "model.pretrained")
    for encoder in _lookup(config, "model.vision"):
        prefix = f"model.vision.{encoder}"
        for field in ("class_token", "layerscale"):
            _flag(config, f"{prefix}.{field}")
        _numbers(config, f"{prefix}.mean", 3, 0.0)
        _numbers(config, f"{prefix}.std", 3, 0.0, strictly_above=True)
        _number(config, f"{prefix}.norm_eps", 0.0, strictly_above=True)
        _choice(config, f"{prefix}.pos_embed_init", ("normal", "sincos"))
        _number(config, f"{prefix}.pos_embed_init_std", 0.0)
        _number(config, f"{prefix}.layerscale_init", 0.0)
        width = _integer(config, f"{prefix}.width", 1)
        _integer(config, f"{prefix}.depth", 1)
        heads = _integer(config, f"{prefix}.heads", 1)
        _integer(config, f"{prefix}.mlp_dim", 1)
        patch = _integer(config, f"{prefix}.patch_size", 1)
        _integer(config, f"{prefix}.num_registers", 0)
        if width % heads:
            _fail(f"{prefix}.heads", heads, f"a divisor of {prefix}.width={width}")
        if size % patch:
            _fail(f"{prefix}.patch_size", patch, f"a divisor of model.image_size={size}")
    _integer(config, "model.projector_hidden", 1)
    vocab = _integer(config, "model.llm.vocab_size", 1)
    width = _integer(config, "model.llm.width", 1)
    _integer(config, "model.llm.depth", 1)
    heads = _integer(config, "model.llm.heads", 1)
    kv_heads = _integer(config, "model.llm.kv_heads", 1)
    _integer(config, "model.llm.mlp_dim", 1)
    if width % heads or (width // heads) % 2:
        _fail("model.llm.heads", heads, f"a divisor of model.llm.width={width} giving an even head width (rotary)")
    if heads % kv_heads:
        _fail("model.llm.kv_heads", kv_heads, f"a divisor of model.llm.heads={heads}")
    _number(config, "model.llm.rope_theta", 0.0, strictly_above=True)
    _number(config, "model.llm.norm_eps", 0.0, strictly_above=True)
    if "tokenizer_vocab_size" in config.data and config.data.tokenizer_vocab_size > vocab:
        _fail(
            "data.tokenizer_vocab_size",
            config.data.tokenizer_vocab_size,
            f"at most model.llm.vocab_size={vocab} (the model embeds that many ids)",
        )
    _integer(config, "model.lora.rank", 0)
    _number(config, "model.lora.alpha", 0.0, strictly_above=True)
    _choice(config, "model.lora.frozen_dtype", DTYPES)
    _integer(config, "model.head.num_basis", 1)
    _integer(config, "model.head.hidden", 1)
    _integer(config, "model.head.num_blocks", 0)


def _check_train(config: ConfigDict) -> None:
    _integer(config, "train.steps", 1)
    _integer(config, "train.batch_size", 1)
    _number(config, "train.learning_rate", 0.0, strictly_above=True)
    for field in (
        "warmup_steps",
        "lr_decay_steps",
        "l2_warmup_steps",
        "l2_blend_steps",
        "keep_every",
        "max_bad_steps_in_a_row",
    ):
        _integer(config, f"train.{field}", 0)
    _number(config, "train.gram_weight", 0.0)
    for field in ("log_every", "checkpoint_every"):
        _integer(config, f"train.{field}", 1)
    # 0 would make orbax delete every checkpoint, the resumed run's included
    _integer(config, "train.keep_checkpoints", 1)
    _flag(config, "train.allow_config_change")


def _check_mesh_and_hosts(config: ConfigDict) -> None:
    data = _integer(config, "mesh.data", 1, allowed=(-1,))
    fsdp = _integer(config, "mesh.fsdp", 1, allowed=(-1,))
    if data == -1 and fsdp == -1:
        raise InvalidInputError("config.mesh.data and config.mesh.fsdp are both -1; at most one may be -1")
    _integer(config, "mesh.min_shard_size", 1)
    _integer(config, "distributed.num_processes", 0, allowed=(-1,))
    _integer(config, "distributed.process_id", 0, allowed=(-2,))
    _text(config, "distributed.coordinator_address")


def _check_calibration(config: ConfigDict, method: str) -> None:
    from mosvla_jax.skills.solvers.api import SOLVERS

    _integer(config, "calibration.every", 1)
    _integer(config, "calibration.buffer_size", 1)
    solver = _choice(config, "calibration.solver", SOLVERS)
    _integer(config, "calibration.forward_batch", 1)
    one_hot = _integer(config, "calibration.one_hot_warmup_steps", 0)
    weighted = _integer(config, "calibration.warmup_dim_weights_steps", 0)
    if weighted:
        _numbers(config, "calibration.warmup_dim_weights", config.model.action_dim, 0.0)
    _flag(config, "calibration.on_restore")
    on_device = _flag(config, "calibration.on_device")
    samples = _choice(config, "calibration.samples", CALIBRATION_SAMPLES)
    _integer(config, "calibration.max_age", 1)
    stagger = _integer(config, "calibration.stagger", 1)
    if on_device and (samples != "buffers" or stagger != 1):
        raise InvalidInputError(
            "config.calibration.on_device forwards and refits every dataset's fixed buffer at once; it needs "
            f"calibration.samples='buffers' and calibration.stagger=1 (got {samples!r} and {stagger}); "
            "set on_device off for the cheaper schemes"
        )
    if on_device and solver != "irls":
        raise InvalidInputError(
            f"config.calibration.on_device needs calibration.solver='irls' (the on-device solver), not {solver!r}"
        )
    if on_device and weighted:
        raise InvalidInputError(
            "config.calibration.warmup_dim_weights_steps is not supported with "
            "calibration.on_device; set one of them off"
        )
    training = sum(not bool(lab.held_out) for lab in config.data.datasets.values())
    if method == "mos_vla" and one_hot and config.model.head.num_basis < training:
        raise InvalidInputError(
            f"config.calibration.one_hot_warmup_steps needs one basis function per training "
            f"dataset: model.head.num_basis={config.model.head.num_basis} < {training} "
            "datasets; raise num_basis or set one_hot_warmup_steps=0"
        )


def validate_generator_config(config: ConfigDict) -> None:
    """Check what the dataset generator reads: `config.data` (image size, data_dir), `config.data.generator`
    and every lab's convention fields (mosvla_jax/data/world/labs.py).

    Raises:
      InvalidInputError naming the first bad field.
    """
    _no_empty_fields(config)
    _text(config, "data.data_dir", non_empty=True)
    _integer(config, "data.image_size", 8)
    _integer(config, "data.tokenizer_vocab_size", 64)
    for field, minimum in (
        ("seed", 0),
        ("train_episodes", 1),
        ("val_episodes", 1),
        ("max_episode_steps", 2),
        ("max_camera_shift", 0),
    ):
        _integer(config, f"data.generator.{field}", minimum)
    _choice(config, "data.generator.camera", ("top_down", "gripper"))
    distractors = _integer(config, "data.generator.distractors", 0)
    if distractors > 2:
        _fail("data.generator.distractors", distractors, "0, 1 or 2")
    _number(config, "data.generator.block_size", 0.0, strictly_above=True)
    _number(config, "data.generator.execution_noise", 0.0)
    _number(config, "data.generator.camera_height", 0.0)
    tints = _lookup(config, "data.generator.tints")
    if (
        not isinstance(tints, list | tuple)
        or not tints
        or not all(
            isinstance(t, list | tuple)
            and len(t) == 3
            and all(isinstance(v, int | float) and math.isfinite(v) and v >= 0 for v in t)
            for t in tints
        )
    ):
        _fail("data.generator.tints", tints, "a non-empty tuple of RGB multipliers (3 finite numbers >= 0 each)")
    datasets = _lookup(config, "data.datasets")
    if not isinstance(datasets, ConfigDict) or not datasets:
        _fail("data.datasets", datasets, "a non-empty mapping of dataset name to its settings")
    for name in datasets:
        prefix = f"data.datasets.{name}"
        _number(config, f"{prefix}.rotation_deg", -math.inf)
        _number(config, f"{prefix}.gain", 0.0, strictly_above=True)
        _number(config, f"{prefix}.action_noise", 0.0)
        for field in ("mirror_x", "gripper_inverted", "held_out"):
            _flag(config, f"{prefix}.{field}")
        _numbers(config, f"{prefix}.tint", 3, 0.0)
        shift = _lookup(config, f"{prefix}.camera_shift")
        if (
            not isinstance(shift, list | tuple)
            or len(shift) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in shift)
        ):
            _fail(f"{prefix}.camera_shift", shift, "two integers (pixels in x and y)")


def validate_eval_config(config: ConfigDict) -> None:
    """Check the `config.eval` fields that eval.py reads.

    Raises:
      InvalidInputError naming the first bad field.
    """
    from mosvla_jax.skills.fits import FITS

    for field in ("demo_counts", "sample_counts"):
        _counts(config, f"eval.{field}")
    for field in (
        "draws",
        "sample_draws",
        "one_shot_min_steps",
        "max_val_samples",
        "batch_size",
        "closed_loop_episodes",
        "closed_loop_max_steps",
    ):
        _integer(config, f"eval.{field}", 1)
    _choice(config, "eval.fit", FITS)
    _number(config, "eval.prior_weight", 0.0)
    fits = _lookup(config, "eval.ablation_fits")
    if not isinstance(fits, list | tuple) or any(fit not in FITS for fit in fits):
        _fail("eval.ablation_fits", fits, f"a tuple of fits from {FITS}")


def check_before_loading(config: ConfigDict) -> None:
    """The checks of a training config that read the machine but need neither jax nor TensorFlow, so that train.py
    refuses in a second what the training loop would find only after loading both, in the loop's order: one
    batch's images (this process's share) fit in host memory, the workdir can be created (it is, as training would
    a moment later), and the data directory is there. The images are a lower bound of what a batch needs on any
    devices; `validate_against_devices` checks the activations too once jax knows the devices.

    Raises:
      InvalidInputError naming config.train.batch_size when its images alone cannot fit in memory, or
      config.workdir when it cannot be created; DataNotFoundError for a missing or empty config.data.data_dir
      (saying how to generate it).
    """
    check_batch_memory(config, max(int(config.distributed.num_processes), 1), devices_share_host_memory=False)
    try:
        Path(config.workdir).mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise unwritable_workdir_error(config.workdir, error) from None
    require_data_dir(config.data.data_dir)


def unwritable_workdir_error(workdir: str | os.PathLike[str], error: OSError) -> InvalidInputError:
    """The error for a config.workdir that cannot be created or locked (`error`: what the OS said)."""
    return InvalidInputError(
        f"config.workdir={str(workdir)!r} cannot be written ({error.strerror or error}); choose a writable directory"
    )


def validate_against_devices(config: ConfigDict, device_count: int, process_count: int) -> None:
    """Check the batch against the devices and processes (after jax.distributed starts, before any data).

    Raises:
      InvalidInputError if the global batch does not split over the processes or the devices.
    """
    from mosvla_jax.training.sharding import mesh_shape

    mesh_shape(config.mesh, device_count)
    batch = config.train.batch_size
    if batch % device_count:
        raise InvalidInputError(
            f"config.train.batch_size={batch} is not divisible by the {device_count} devices "
            f"of the mesh; use a multiple of {device_count}"
        )
    if batch % process_count:
        raise InvalidInputError(f"config.train.batch_size={batch} does not split over {process_count} processes")
    training = sum(not bool(entry.get("held_out", False)) for entry in config.data.datasets.values())
    if config.method == "mos_vla" and not config.calibration.on_device and process_count > training:
        # each process calibrates the training datasets d with d % process_count == its index
        raise InvalidInputError(
            f"{process_count} processes but {training} training datasets: the host calibration splits the "
            "datasets over the processes, so each needs at least one; run on at most "
            f"{training} processes, or set config.calibration.on_device=True"
        )
    check_batch_memory(config, process_count, device_count=device_count)


def batch_bytes_per_sample(config: ConfigDict) -> tuple[int, int]:
    """A lower bound of the memory one training sample takes, as (host bytes, device bytes).

    Host: its uint8 model.image_size^2 x 3 image, as the data pipeline assembles a batch. Device: that image in
    float32 and one residual stream (tokens x width in model.dtype) of each vision encoder and of the llm; the
    whole model keeps one per layer and much more besides, so a batch that needs more than this cannot fit.
    """
    size = int(config.model.image_size)
    pixels = size * size * 3
    itemsize = 2 if config.model.dtype == "bfloat16" else 4
    device = 4 * pixels
    patch_tokens = []
    for encoder in config.model.vision.values():
        patches = (size // int(encoder.patch_size)) ** 2
        patch_tokens.append(patches)
        tokens = patches + int(encoder.num_registers) + int(bool(encoder.class_token))
        device += tokens * int(encoder.width) * itemsize
    llm_tokens = min(patch_tokens, default=0) + int(config.data.max_prompt_tokens) + int(config.model.proprio_dim > 0)
    device += llm_tokens * int(config.model.llm.width) * itemsize
    return pixels, device


def host_memory_bytes() -> int | None:
    """This machine's physical memory in bytes, or None where the OS does not say."""
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_batch_memory(
    config: ConfigDict,
    process_count: int = 1,
    *,
    device_count: int = 1,
    host_memory: int | None = None,
    devices_share_host_memory: bool | None = None,
) -> None:
    """Refuse a config.train.batch_size whose one batch (this process's share) cannot fit in memory, before
    any data is read (`batch_bytes_per_sample`, a lower bound, against the machine's physical memory).

    Args:
      process_count / device_count: the run's processes and devices (the suggested batch is a multiple of the
        devices). host_memory: bytes (default: this machine's). devices_share_host_memory: whether the devices
        are the host's CPUs, whose activations take host memory too (default: asked of jax). On accelerators
        only the host's part is checked: their own memory holds the activations.
    Raises:
      InvalidInputError naming config.train.batch_size, the estimate and the memory, with a smaller batch.
    """
    memory = host_memory if host_memory is not None else host_memory_bytes()
    if not memory:
        return
    if devices_share_host_memory is None:
        import jax

        devices_share_host_memory = all(d.platform == "cpu" for d in jax.local_devices())
    host, device = batch_bytes_per_sample(config)
    per_sample = host + device if devices_share_host_memory else host
    batch = int(config.train.batch_size)
    needed = -(-batch // max(process_count, 1)) * per_sample
    if needed <= memory:
        return
    fits = memory // per_sample * max(process_count, 1)
    fits -= fits % max(device_count, 1)
    advice = (
        f"use a smaller value, at most about {fits}"
        if fits >= max(device_count, 1)
        else "even the smallest batch does not fit: lower config.model.image_size or use a larger machine"
    )
    what = "images and activations" if devices_share_host_memory else "images"
    size = int(config.model.image_size)
    raise InvalidInputError(
        f"config.train.batch_size={batch} cannot fit in memory: one batch of {size}x{size}x3 {what} needs at "
        f"least {_size_text(needed)} per process (about {per_sample} bytes a sample), but this machine has "
        f"{_size_text(memory)}; {advice}"
    )


def _size_text(count: int) -> str:
    return f"{count / 1024**3:.1f} GiB" if count >= 1024**3 else f"{count / 1024**2:.1f} MiB"
