"""Every config value checked before any data is read or any directory is written.

`validate_config(config)` raises one InvalidInputError naming the first bad field, its value and what it
accepts. train() calls it first thing; eval calls `validate_eval_config` on each run's stored config. Checks
that need the devices (the batch against the mesh) are in `validate_against_devices`, which runs right after
the distributed start-up, still before the data.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from ml_collections import ConfigDict

from mosvla_jax.errors import InvalidInputError

METHODS = ("mos_vla", "baseline")
DTYPES = ("float32", "bfloat16")
SOURCES = ("memory", "stream")
BAD_DATA_POLICIES = ("error", "skip")


def _fail(field: str, value: Any, wants: str) -> None:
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
            raise InvalidInputError(f"config.{field} is missing; start from a config in configs/ (e.g. "
                                    "configs/tiny.py), which defines every field")
        node = node[part]
    return node


def validate_config(config: ConfigDict) -> None:
    """Check every field a training run reads (config: a full run config, e.g. configs/tiny.py).

    Raises:
      InvalidInputError naming the first bad field, its value and what it accepts.
    """
    method = _choice(config, "method", METHODS)
    _integer(config, "seed", 0)
    _check_workdir(config)
    _check_data(config)
    _check_model(config)
    _check_train(config)
    _check_mesh_and_hosts(config)
    _check_calibration(config, method)
    validate_eval_config(config)


def _check_workdir(config: ConfigDict) -> None:
    workdir = _lookup(config, "workdir")
    if not isinstance(workdir, str) or not workdir.strip():
        _fail("workdir", workdir, "a directory path")
    path = Path(workdir)
    if path.exists() and not path.is_dir():
        raise InvalidInputError(f"config.workdir={workdir!r} is a file, not a directory; choose another workdir")
    for parent in path.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise InvalidInputError(f"config.workdir={workdir!r} cannot be created: {str(parent)!r} is a file")
            break


def _check_data(config: ConfigDict) -> None:
    data_dir = _lookup(config, "data.data_dir")
    if not isinstance(data_dir, str) or not data_dir.strip():
        _fail("data.data_dir", data_dir, "a directory path")
    _integer(config, "data.image_size", 1)
    _integer(config, "data.max_prompt_tokens", 2)
    _choice(config, "data.source", SOURCES)
    _integer(config, "data.shuffle_buffer", 1)
    _choice(config, "data.on_bad_data", BAD_DATA_POLICIES)
    _integer(config, "data.num_parallel_reads", 1)
    labs = _lookup(config, "data.labs")
    if not isinstance(labs, ConfigDict) or not labs:
        _fail("data.labs", labs, "a non-empty mapping of dataset name to its settings")
    training = [name for name, lab in labs.items() if not bool(lab.get("held_out", False))]
    if not training:
        raise InvalidInputError("config.data.labs has no training dataset (every one is held_out); mark at least "
                                "one with held_out=False")
    for name in training:
        weight = labs[name].get("weight", None)
        if not isinstance(weight, int | float) or isinstance(weight, bool) or not math.isfinite(weight) or weight <= 0:
            _fail(f"data.labs.{name}.weight", weight, "a finite number > 0 for a training dataset")


def _check_model(config: ConfigDict) -> None:
    size = _integer(config, "model.image_size", 1)
    _integer(config, "model.action_dim", 1)
    _integer(config, "model.proprio_dim", 0)
    _choice(config, "model.dtype", DTYPES)
    for encoder in _lookup(config, "model.vision"):
        prefix = f"model.vision.{encoder}"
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
        _fail("data.tokenizer_vocab_size", config.data.tokenizer_vocab_size,
              f"at most model.llm.vocab_size={vocab} (the model embeds that many ids)")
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
    for field in ("warmup_steps", "lr_decay_steps", "l2_warmup_steps", "l2_blend_steps", "keep_every",
                  "max_bad_steps_in_a_row"):
        _integer(config, f"train.{field}", 0)
    _number(config, "train.gram_weight", 0.0)
    for field in ("log_every", "checkpoint_every"):
        _integer(config, f"train.{field}", 1)
    # 0 would make orbax delete every checkpoint, the resumed run's included
    _integer(config, "train.keep_checkpoints", 1)


def _check_mesh_and_hosts(config: ConfigDict) -> None:
    data = _integer(config, "mesh.data", 1, allowed=(-1,))
    fsdp = _integer(config, "mesh.fsdp", 1, allowed=(-1,))
    if data == -1 and fsdp == -1:
        raise InvalidInputError("config.mesh.data and config.mesh.fsdp are both -1; at most one may be -1")
    _integer(config, "mesh.min_shard_size", 1)
    _integer(config, "distributed.num_processes", 0, allowed=(-1,))
    _integer(config, "distributed.process_id", 0, allowed=(-2,))
    if not isinstance(_lookup(config, "distributed.coordinator_address"), str):
        _fail("distributed.coordinator_address", config.distributed.coordinator_address, "a host:port string")


def _check_calibration(config: ConfigDict, method: str) -> None:
    from mosvla_jax.skills.solvers.api import SOLVERS

    _integer(config, "calibration.every", 1)
    _integer(config, "calibration.buffer_size", 1)
    solver = _choice(config, "calibration.solver", SOLVERS)
    _integer(config, "calibration.forward_batch", 1)
    one_hot = _integer(config, "calibration.one_hot_warmup_steps", 0)
    weighted = _integer(config, "calibration.warmup_dim_weights_steps", 0)
    weights = tuple(_lookup(config, "calibration.warmup_dim_weights"))
    action_dim = config.model.action_dim
    if weighted and (len(weights) != action_dim or not all(isinstance(w, int | float) and math.isfinite(w)
                                                           and w >= 0 for w in weights)):
        _fail("calibration.warmup_dim_weights", weights, f"{action_dim} finite weights >= 0 (one per action "
              "dimension)")
    on_device = bool(_lookup(config, "calibration.on_device"))
    if on_device and solver != "irls":
        raise InvalidInputError(f"config.calibration.on_device needs calibration.solver='irls' (the on-device "
                                f"solver), not {solver!r}")
    if on_device and weighted:
        raise InvalidInputError("config.calibration.warmup_dim_weights_steps is not supported with "
                                "calibration.on_device; set one of them off")
    training = sum(not bool(lab.get("held_out", False)) for lab in config.data.labs.values())
    if method == "mos_vla" and one_hot and config.model.head.num_basis < training:
        raise InvalidInputError(f"config.calibration.one_hot_warmup_steps needs one basis function per training "
                                f"dataset: model.head.num_basis={config.model.head.num_basis} < {training} "
                                "datasets; raise num_basis or set one_hot_warmup_steps=0")


def validate_eval_config(config: ConfigDict) -> None:
    """Check the `config.eval` fields that eval.py reads.

    Raises:
      InvalidInputError naming the first bad field.
    """
    from mosvla_jax.evaluation.adaptation import FITS

    for field in ("demo_counts", "sample_counts"):
        counts = _lookup(config, f"eval.{field}")
        if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in counts):
            _fail(f"eval.{field}", counts, "a tuple of integers >= 1")
    for field in ("draws", "sample_draws", "one_shot_min_steps", "max_val_samples", "batch_size",
                  "closed_loop_episodes", "closed_loop_max_steps"):
        _integer(config, f"eval.{field}", 1)
    _choice(config, "eval.fit", FITS)
    _number(config, "eval.prior_weight", 0.0)
    fits = tuple(_lookup(config, "eval.ablation_fits"))
    if any(fit not in FITS for fit in fits):
        _fail("eval.ablation_fits", fits, f"a tuple of fits from {FITS}")


def validate_against_devices(config: ConfigDict, device_count: int, process_count: int) -> None:
    """Check the batch against the devices and processes (after jax.distributed starts, before any data).

    Raises:
      InvalidInputError if the global batch does not split over the processes or the devices.
    """
    from mosvla_jax.training.sharding import mesh_shape

    mesh_shape(config.mesh, device_count)
    batch = config.train.batch_size
    if batch % device_count:
        raise InvalidInputError(f"config.train.batch_size={batch} is not divisible by the {device_count} devices "
                                f"of the mesh; use a multiple of {device_count}")
    if batch % process_count:
        raise InvalidInputError(f"config.train.batch_size={batch} does not split over {process_count} processes")
