"""The train step: L1 action loss of the coefficient-weighted basis plus the Gram regulariser."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from mosvla_jax.data.batch import Batch
from mosvla_jax.models import MoSVLA
from mosvla_jax.models.sharding_hints import activation_sharding
from mosvla_jax.skills import combine, gram_loss


def model_inputs(batch: Batch) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(images float32 in [0, 1] (B, S, S, 3), tokens (B, L), token_mask (B, L)) from a uint8 batch."""
    return batch.images.astype(jnp.float32) / 255.0, batch.tokens, batch.token_mask


def loss_terms(
    model: MoSVLA,
    batch: Batch,
    coefficients: jax.Array,
    gram_weight: float,
    squared_weight: jax.Array | float = 0.0,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Loss for one batch.

    Args:
      model: MoSVLA; batch: a Batch of B samples; coefficients: (n_datasets, k) frozen table (no gradient).
      gram_weight: weight of the Gram regulariser (0 for the single-head baseline).
      squared_weight: w in [0, 1] (a number or a traced scalar): the action term is w * mean squared error +
        (1 - w) * mean L1 (the optional L2 warm-up, `train.l2_warmup_steps`); 0 is the method's L1, and "l1"
        is reported either way.
    Returns:
      (total loss, {"loss", "l1", "gram"}) scalars.
    """
    loss, (metrics, _) = loss_terms_and_basis(model, batch, coefficients, gram_weight, squared_weight)
    return loss, metrics


def loss_terms_and_basis(
    model: MoSVLA,
    batch: Batch,
    coefficients: jax.Array,
    gram_weight: float,
    squared_weight: jax.Array | float = 0.0,
) -> tuple[jax.Array, tuple[dict[str, jax.Array], jax.Array]]:
    """`loss_terms`, with the basis outputs (B, k, d_a) it computed: (loss, (metrics, basis))."""
    basis = model(*model_inputs(batch))
    alpha = jax.lax.stop_gradient(coefficients)[batch.dataset_id]
    error = combine(alpha, basis) - batch.actions
    l1 = jnp.mean(jnp.abs(error))
    action_loss = squared_weight * jnp.mean(jnp.square(error)) + (1.0 - squared_weight) * l1
    gram = gram_loss(basis) if gram_weight else jnp.zeros(())
    loss = action_loss + gram_weight * gram
    return loss, ({"loss": loss, "l1": l1, "gram": gram}, basis)


def make_train_step(
    graphdef: nnx.GraphDef,
    gram_weight: float,
    schedule: optax.Schedule,
    *,
    l2_warmup_steps: int = 0,
    l2_blend_steps: int = 0,
    state_shardings: Any = None,
    batch_sharding: Any = None,
    replicated: Any = None,
    return_recent: bool = False,
) -> Callable[..., Any]:
    """Return jit(step)(state, batch, coefficients) -> (new state, metrics); `state` is donated. With
    `return_recent`, a third output (basis (B, k, d_a), actions (B, d_a), dataset ids (B,)) of the whole batch,
    replicated: the pairs the "recent" calibration keeps (training/recent_pairs.py).

    For the first `l2_warmup_steps` optimizer steps the action term is the mean squared error; over the next
    `l2_blend_steps` it moves linearly to the mean L1 (the method's loss), which it is from then on. A sudden
    switch multiplies the gradient's scale while Adam's second moments still hold the squared loss's, a burst of
    oversized steps. The schedule reads the optimizer's step count, so it survives a resume.

    A step whose loss or gradient is not finite changes nothing (parameters, optimizer moments and step count
    stay as they were) and reports `metrics["skipped"] = 1`.

    Args:
      state_shardings: pytree of shardings matching `state` (see training.sharding.state_shardings); with
        `batch_sharding` (one sharding for every (B, ...) batch array) and `replicated` (for the coefficient
        table (D, k) and the scalar metrics) it pins the step's in/out shardings. All None: jit decides.
    """

    def step(state: nnx.State, batch: Batch, coefficients: jax.Array):
        previous = jax.tree.map(lambda x: x, state)  # own copy: merge shares Variables that update mutates
        model, optimizer = nnx.merge(graphdef, state)
        # gradients only of what the optimizer trains (with LoRA: the factors and the head, not the frozen base)
        grad_fn = nnx.value_and_grad(loss_terms_and_basis, argnums=nnx.DiffState(0, optimizer.wrt), has_aux=True)
        with activation_sharding(batch_sharding):  # keep activations split by batch (see models.sharding_hints)
            count = optimizer.step.value
            if l2_blend_steps > 0:
                squared = jnp.clip((l2_warmup_steps + l2_blend_steps - count) / l2_blend_steps, 0.0, 1.0)
            else:
                squared = (count < l2_warmup_steps).astype(jnp.float32)
            (loss, (metrics, basis)), grads = grad_fn(model, batch, coefficients, gram_weight, squared)
        metrics["grad_norm"] = optax.global_norm(grads)
        metrics["learning_rate"] = schedule(optimizer.step.value)
        finite = jnp.isfinite(loss) & jnp.isfinite(metrics["grad_norm"])
        optimizer.update(model, grads)
        updated = nnx.state((model, optimizer))
        metrics["skipped"] = (~finite).astype(jnp.float32)
        kept = jax.tree.map(lambda new, old: jnp.where(finite, new, old), updated, previous)
        if return_recent:
            return kept, metrics, (basis, batch.actions, batch.dataset_id)
        return kept, metrics

    if state_shardings is None:
        return jax.jit(step, donate_argnums=0)
    outputs = (state_shardings, replicated) + ((replicated,) if return_recent else ())
    return jax.jit(
        step,
        donate_argnums=0,
        in_shardings=(state_shardings, batch_sharding, replicated),
        out_shardings=outputs,
    )


def make_basis_fn(
    graphdef: nnx.GraphDef, *, state_shardings: Any = None, batch_sharding: Any = None
) -> Callable[[nnx.State, Batch], jax.Array]:
    """Return jit(basis)(state, batch) -> basis outputs (B, k, d_a) of the model inside a TrainState.

    state_shardings / batch_sharding (both or neither) pin where the state and the batch live; the output
    follows the batch's sharding.
    """

    def basis(state: nnx.State, batch: Batch) -> jax.Array:
        model, _ = nnx.merge(graphdef, state)
        return model(*model_inputs(batch))

    if state_shardings is None:
        return jax.jit(basis)
    return jax.jit(basis, in_shardings=(state_shardings, batch_sharding), out_shardings=batch_sharding)


def bind_basis_fn(graphdef: nnx.GraphDef, state: nnx.State) -> Callable[[Batch], jax.Array]:
    """jit(basis) with `state` bound: batch -> basis outputs (B, k, d_a).

    The state's arrays are flattened once here and every call passes that flat list, which jax's C++ dispatch
    takes as it is. Passing the nnx.State itself walks its Variables in Python on every call: a one-row
    `MoSVLAPolicy.act` took 0.85-0.96 ms that way and takes 0.60-0.68 ms this way (benchmarks/README.md,
    "Policy server").
    """
    leaves, treedef = jax.tree.flatten(state)

    def basis(flat: list[jax.Array], batch: Batch) -> jax.Array:
        model, _ = nnx.merge(graphdef, jax.tree.unflatten(treedef, flat))
        return model(*model_inputs(batch))

    jitted = jax.jit(basis)
    return lambda batch: jitted(leaves, batch)


def make_device_calibration(
    graphdef: nnx.GraphDef,
    chunk: int,
    *,
    iterations: int = 5,
    pivots: int = 48,
    state_shardings: Any = None,
    replicated: Any = None,
) -> Callable[..., Any]:
    """Return calibrate(state, buffers, mask, warm_start=None) -> SolveResult, jitted: the whole
    recalibration as one computation on the mesh: the basis forward over every dataset's buffer (in chunks of
    `chunk` samples, a lax.map) and the on-device "irls" solver, with no round trip through the host.

    buffers: the calibration buffers as one Batch of (D, m, ...) fields (D datasets, m samples, m*D divisible by
    `chunk`; its actions (D, m, d_a) are the targets); mask (D, m) bool; warm_start (D, k) or None (irls then
    starts from its own initial fit; two programs are compiled). The result's coefficients are (D, k).
    """
    from mosvla_jax.skills import solve_coefficients

    def calibrate(
        state: nnx.State,
        buffers: Batch,
        mask: jax.Array,
        warm_start: jax.Array | None,
    ) -> Any:
        D, m = mask.shape
        chunks = jax.tree.map(lambda v: v.reshape((D * m // chunk, chunk, *v.shape[2:])), buffers)

        def forward(carried: nnx.State, batch: Batch) -> tuple[nnx.State, jax.Array]:
            model, _ = nnx.merge(graphdef, carried)  # the state is carried so its modules live in the loop body
            return carried, model(*model_inputs(batch))

        _, basis = jax.lax.scan(forward, state, chunks)  # (D*m/chunk, chunk, k, d_a)
        basis = basis.reshape((D, m, *basis.shape[2:]))
        return solve_coefficients(
            basis,
            buffers.actions,
            mask,
            solver="irls",
            warm_start=warm_start,
            iterations=iterations,
            pivots=pivots,
            check=False,
        )

    if state_shardings is None:
        cold = jax.jit(lambda s, b, m: calibrate(s, b, m, None))
        warm = jax.jit(calibrate)
    else:
        cold = jax.jit(
            lambda s, b, m: calibrate(s, b, m, None),
            in_shardings=(state_shardings,) + (replicated,) * 2,
            out_shardings=replicated,
        )
        warm = jax.jit(calibrate, in_shardings=(state_shardings,) + (replicated,) * 3, out_shardings=replicated)

    def run(state: nnx.State, buffers: Batch, mask: jax.Array, warm_start: Any = None) -> Any:
        """Recalibrate; `warm_start` (D, k) is the previous table, or None for the first fit."""
        return cold(state, buffers, mask) if warm_start is None else warm(state, buffers, mask, warm_start)

    return run
