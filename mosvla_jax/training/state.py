"""The train state: model and optimizer, kept as (graphdef, state) so that jitted functions see only arrays."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
import optax
from flax import nnx
from ml_collections import ConfigDict

from mosvla_jax.models import MoSVLA, create_model
from mosvla_jax.models.lora import trainable_filter
from mosvla_jax.models.pretrained import check_architecture, initialise, read_pretrained_info
from mosvla_jax.training import distributed


def learning_rate_schedule(train_config: ConfigDict) -> optax.Schedule:
    """Linear warm-up from 0 over `warmup_steps`, then constant `learning_rate` (the paper's schedule).

    With `lr_decay_steps` > 0 the rate then falls linearly to 0 over the last that many of the run's `steps`.
    """
    rate, warmup = train_config.learning_rate, max(train_config.warmup_steps, 1)
    decay = int(train_config.lr_decay_steps)
    if decay <= 0:
        return optax.join_schedules(
            [optax.linear_schedule(0.0, rate, warmup), optax.constant_schedule(rate)], boundaries=[warmup]
        )
    start = max(int(train_config.steps) - decay, warmup)
    return optax.join_schedules(
        [
            optax.linear_schedule(0.0, rate, warmup),
            optax.constant_schedule(rate),
            optax.linear_schedule(rate, 0.0, max(int(train_config.steps) - start, 1)),
        ],
        boundaries=[warmup, start],
    )


def make_optimizer(model: MoSVLA, config: ConfigDict) -> nnx.Optimizer:
    """Adam with the warm-up schedule over what `config.model.lora` makes trainable: every parameter without
    LoRA; the LoRA factors and the basis head with it (the base weights stay frozen)."""
    wrt = trainable_filter(config.model.lora.rank)
    return nnx.Optimizer(model, optax.adam(learning_rate_schedule(config.train)), wrt=wrt)


@dataclasses.dataclass
class TrainState:
    """graphdef: static structure of (model, optimizer); state: their arrays (an nnx.State pytree)."""

    graphdef: nnx.GraphDef
    state: nnx.State


def create_train_state(config: ConfigDict, shardings: Any = None) -> TrainState:
    """Initialise the model from `config.seed` (the backbone from `config.model.pretrained` when set) and its
    optimizer, as one jitted computation whose outputs land directly in `shardings`.

    Args:
      config: the run's config. shardings: None (default device), or a pytree of NamedShardings matching
        `abstract_train_state(config).state` (from `sharding.state_shardings`); on a multi-host mesh every
        process calls this and each gets only its own devices' shards, so no host ever holds the full state.
    Returns:
      the TrainState.
    """
    pretrained = config.model.pretrained
    if pretrained:
        check_architecture(config.model, read_pretrained_info(pretrained).model_config)
    place: Callable[[tuple[Any, ...], np.ndarray], jax.Array] | None = None
    if pretrained and shardings is not None:
        placements = {key: s.get_value() for key, s in nnx.to_flat_state(shardings)}

        def place_shards(key: tuple[Any, ...], array: np.ndarray) -> jax.Array:
            return distributed.global_array(array, placements[key])

        place = place_shards

    # the model is entry 0 of the (model, optimizer) pair
    graphdef, state = initialise(
        lambda: _model_and_optimizer(config), pretrained or None, model_path=(0,), shardings=shardings, place=place
    )
    return TrainState(graphdef, state)


def abstract_train_state(config: ConfigDict) -> TrainState:
    """The TrainState's structure with jax.ShapeDtypeStruct leaves (for restoring without initialising)."""
    graphdef, state = nnx.split(nnx.eval_shape(lambda: _model_and_optimizer(config)))
    return TrainState(graphdef, jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state))


def _model_and_optimizer(config: ConfigDict) -> tuple[MoSVLA, nnx.Optimizer]:
    model = create_model(config.model, seed=config.seed)
    return model, make_optimizer(model, config)
