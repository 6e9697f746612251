"""Count a config's parameters without allocating them (jax.eval_shape), per part of the model.

python -m mosvla_jax.models.param_count --config configs/openvla_7b.py
"""

from __future__ import annotations

import math
from typing import Any, cast

import jax
from flax import nnx
from ml_collections import ConfigDict

from mosvla_jax.models.lora import trainable_filter
from mosvla_jax.models.mosvla import create_model


def parameter_counts(model_config: ConfigDict) -> dict[str, int]:
    """Parameters of MoSVLA(model_config) by top-level part ("vision", "projector", "llm", "head"), "total"
    (LoRA factors excluded) and "trainable" (what the optimizer updates), from abstract shapes only."""
    abstract = nnx.eval_shape(lambda: create_model(model_config, seed=0))
    counts: dict[str, int] = {}
    for path, leaf in jax.tree_util.tree_leaves_with_path(nnx.state(abstract, nnx.Not(nnx.LoRAParam))):
        part = str(getattr(path[0], "key", path[0]))
        counts[part] = counts.get(part, 0) + math.prod(leaf.shape)
    counts["total"] = sum(counts.values())
    lora = cast(Any, model_config.get("lora", {"rank": 0}))  # a ConfigDict, or the default dict
    trainable = nnx.state(abstract, trainable_filter(lora["rank"]))
    counts["trainable"] = sum(math.prod(leaf.shape) for leaf in jax.tree.leaves(trainable))
    return counts


def main() -> None:
    """CLI: print the parameter counts of `--config`."""
    from absl import app, flags
    from ml_collections import config_flags

    from mosvla_jax.cli import parse_flags, run_main

    config_flags.DEFINE_config_file("config", "configs/openvla_7b.py", "Config file.")

    def run(argv: list[str]) -> None:
        del argv
        from mosvla_jax.training.config_checks import validate_model_config

        validate_model_config(flags.FLAGS.config)
        counts = parameter_counts(flags.FLAGS.config.model)
        for part, count in counts.items():
            print(f"{part:10s} {count:>15,d}  ({count / 1e9:.3f} B)")

    app.run(run_main(run), flags_parser=parse_flags)


if __name__ == "__main__":
    main()
