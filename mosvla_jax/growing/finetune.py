"""What growing is compared with: fine-tuning a trained run's weights on the same demonstrations (the way out
the paper argues against). All weights, or LoRA factors on the backbone with the head (OpenVLA's recipe).

The fine-tuned model is returned in memory as a policy of its own (a new model id); it is a measurement, not a
run to keep, so nothing is saved.
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from tqdm import tqdm

from mosvla_jax.data.batch import Batch
from mosvla_jax.data.pipeline.frames import resize_images
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.growing.demonstrations import (
    Demonstration,
    check_demonstrations,
    demonstrations_fingerprint,
    with_augmented_copies,
)
from mosvla_jax.models.lora import add_lora, trainable_filter
from mosvla_jax.training.step import bind_basis_fn, loss_terms

if TYPE_CHECKING:
    from mosvla_jax.policy.policy import MoSVLAPolicy


@dataclasses.dataclass(frozen=True)
class FinetuneSettings:
    """steps / batch_size / learning_rate of Adam; lora_rank: 0 trains every weight, > 0 the LoRA factors of
    that rank (alpha `lora_alpha`) on the backbone and the whole head; augment_copies: augmented copies of every
    frame in the pool batches are drawn from (as growing caches them); seed."""

    steps: int = 300
    batch_size: int = 64
    learning_rate: float = 1e-4
    lora_rank: int = 0
    lora_alpha: float = 16.0
    augment_copies: int = 8
    seed: int = 0


def finetune_policy(
    policy: MoSVLAPolicy, demos: list[Demonstration], settings: FinetuneSettings, progress: bool = True
) -> tuple[MoSVLAPolicy, float]:
    """Fine-tune `policy`, a run of one head (the baseline), on the demonstrations' frames (and `augment_copies`
    augmented copies of each) with the L1 action loss, in batches drawn at random from that pool.

    Returns:
      (the fine-tuned policy, seconds spent training). Raises InvalidInputError for a run of more than one
      function, or a model trained on normalised actions (whose units the demonstrations do not share).
    """
    from mosvla_jax.policy.policy import MoSVLAPolicy

    if policy.num_basis != 1:
        raise InvalidInputError("fine-tuning is the baseline's way to a new setting: pass a run of one head")
    if policy.normalizes:
        raise InvalidInputError("fine-tune a model trained on actions in the robots' own units")
    if policy.run.model_parts is None:
        raise InvalidInputError("this policy holds no model parameters; load it with MoSVLAPolicy.load")
    demos = check_demonstrations(demos, policy.action_dim)
    start = time.perf_counter()
    pixels = np.concatenate([resize_images(d.images, policy.image_size) for d in demos])
    instructions = [d.instruction for d in demos for _ in range(len(d.images))]
    actions = np.concatenate([d.actions for d in demos]).astype(np.float32)
    rng = np.random.default_rng([settings.seed, 23])
    pixels = with_augmented_copies(pixels, settings.augment_copies, rng)
    repeat = settings.augment_copies + 1
    actions, instructions = np.tile(actions, (repeat, 1)), instructions * repeat
    prompts = sorted(set(instructions))
    tokens, mask = policy.encoder(prompts)
    rows = np.array([prompts.index(i) for i in instructions])

    model, _ = nnx.merge(*policy.run.model_parts)
    if settings.lora_rank > 0:
        add_lora(model, ("vision", "projector", "llm"), settings.lora_rank, settings.lora_alpha, seed=settings.seed)
    wrt = trainable_filter(settings.lora_rank)
    optimizer = nnx.Optimizer(model, optax.adam(settings.learning_rate), wrt=wrt)
    ones = jnp.ones((1, 1), jnp.float32)

    @nnx.jit
    def step(model, optimizer, batch: Batch) -> jax.Array:
        grad_fn = nnx.value_and_grad(loss_terms, argnums=nnx.DiffState(0, wrt), has_aux=True)
        (loss, _), grads = grad_fn(model, batch, ones, 0.0)
        optimizer.update(model, grads)
        return loss

    for _ in tqdm(range(settings.steps), desc="fine-tuning", unit="step", disable=not progress):
        take = rng.integers(0, len(pixels), settings.batch_size)
        batch = Batch(pixels[take], tokens[rows[take]], mask[rows[take]], actions[take], np.zeros(len(take), np.int32))
        loss = step(model, optimizer, batch)
    if not np.isfinite(float(loss)):
        raise InvalidInputError("fine-tuning diverged (the loss is not finite); lower the learning rate")
    seconds = time.perf_counter() - start
    graphdef, state = nnx.split((model, optimizer))
    tag = hashlib.sha256(
        f"{policy.model_id}|{demonstrations_fingerprint(demos)}|{dataclasses.asdict(settings)}".encode()
    ).hexdigest()[:16]
    run = dataclasses.replace(
        policy.run, basis=bind_basis_fn(graphdef, state), model_id=tag, model_parts=(graphdef, state), workdir=""
    )
    return MoSVLAPolicy(run, policy.encoder, policy.forward_batch, policy.poor_fit_residual), seconds
