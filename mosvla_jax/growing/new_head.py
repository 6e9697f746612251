"""The new basis functions of a grown model, m of them, trained on the cached features of the new settings'
demonstrations while the parent's k functions stay fixed. What a new function is (KINDS): a change of action
convention of an in-span policy (ConventionHead, the default), a linear map of the parent's functions
(ActionMapHead), or a basis head on the trunk's features (FeatureHead); benchmarks/README.md, "Growing the skill
space", measures them.

The loss is the method's: the L1 error of each setting's coefficients times the k + m functions, plus the Gram
regulariser over all k + m functions (so the new ones are pushed away from the old span and from each other).
A setting's coefficients are, for the first `one_hot_steps` (by default all), one-hot on its own new function
(the training loop's one-hot warm-up: each new function learns its setting's actions), and after them refitted
at every step by ridge least squares over all k + m functions on that setting's samples (the function encoder's
fit, through which the gradient flows), so the new functions learn what the old span leaves unexplained.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from ml_collections import ConfigDict
from tqdm import tqdm

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.models.basis_head import BasisHead
from mosvla_jax.skills import gram_loss

# what the new functions are: a change of convention of an in-span policy, linear maps of the parent's k functions,
# or a head on the trunk's features
KINDS = ("convention", "action_map", "mlp")
INITS = ("copy", "scratch")  # an "mlp" head's body: the parent head's layers, or a fresh initialisation
TRAINED = ("all", "readout")  # what of an "mlp" head is trained: all of it, or its output layers only


@dataclasses.dataclass(frozen=True)
class GrowSettings:
    """How a skill space is grown.

    new_basis: m, the functions added; kind: KINDS, what the new functions are (see `make_new_head`); steps:
    Adam steps on the cached features (full batch); learning_rate; gram_weight: weight of the Gram regulariser
    over all k + m functions; one_hot_steps: the first steps with one-hot coefficients (needs m >= the number
    of settings when > 0); squared_steps: the first steps whose action term is the mean squared error instead
    of the L1 (the training loop's L2 warm-up); ridge: the refit's ridge, relative to the mean diagonal of the
    normal matrix; augment_copies: augmented copies of every demonstration frame whose features are cached
    besides the frame itself (the training's image augmentation); init / trained: INITS and TRAINED (an "mlp"
    head); seed: the new head's initialisation and the augmentation's seeds.
    """

    new_basis: int = 1
    kind: str = "convention"
    steps: int = 1500
    learning_rate: float = 1e-3
    gram_weight: float = 1e-4
    one_hot_steps: int = 1500
    squared_steps: int = 0
    ridge: float = 1e-3
    augment_copies: int = 8
    init: str = "copy"
    trained: str = "all"
    seed: int = 0

    def check(self, settings: int) -> None:
        """Raise InvalidInputError naming the field that is out of range (for `settings` new settings)."""
        if self.new_basis < 1:
            raise InvalidInputError(f"new_basis must be >= 1 (the functions to add), got {self.new_basis}")
        if self.steps < 1 or min(self.one_hot_steps, self.squared_steps, self.augment_copies) < 0:
            raise InvalidInputError(
                f"steps must be >= 1 and one_hot_steps, squared_steps, augment_copies >= 0; got {self.steps}, "
                f"{self.one_hot_steps}, {self.squared_steps}, {self.augment_copies}"
            )
        if not (self.learning_rate > 0 and self.gram_weight >= 0 and self.ridge > 0):
            raise InvalidInputError("learning_rate and ridge must be > 0 and gram_weight >= 0")
        if self.one_hot_steps and self.new_basis < settings:
            raise InvalidInputError(
                f"one-hot steps give each of the {settings} settings a new function of its own: new_basis must be "
                f">= {settings} (got {self.new_basis}), or set one_hot_steps=0"
            )
        if self.kind not in KINDS or self.init not in INITS or self.trained not in TRAINED:
            raise InvalidInputError(f"kind must be one of {KINDS}, init one of {INITS} and trained one of {TRAINED}")

    def to_json(self) -> dict[str, Any]:
        """The settings as a JSON dict (recorded in the grown run)."""
        return dataclasses.asdict(self)


def new_head_config(parent_head: ConfigDict, new_basis: int) -> ConfigDict:
    """`config.model.head` of an "mlp" new head: the parent's width and depth with `new_basis` functions."""
    return ConfigDict(
        dict(num_basis=int(new_basis), hidden=int(parent_head.hidden), num_blocks=int(parent_head.num_blocks))
    )


class FeatureHead(nnx.Module):
    """New functions from the trunk's features: a BasisHead (features (B, F) -> (B, m, d_a))."""

    def __init__(self, head: BasisHead):
        self.head = head

    def __call__(self, features: jax.Array, parent_basis: jax.Array) -> jax.Array:
        """(B, m, d_a) from features (B, F); the parent's basis is not read."""
        return self.head(features)


class ActionMapHead(nnx.Module):
    """New functions as linear maps of the parent's functions' actions: g_new_j(s) = sum_i A_ji g_i(s) + b_j with
    A_ji a (d_a, d_a) matrix. A change of the robot's action convention (a reflection, an axis swap) applied to
    an in-span policy is such a map, and it reuses what the old functions learned to see from all the training
    data, where a head on the features learns it again from a few demonstrations."""

    def __init__(self, num_basis: int, new_basis: int, action_dim: int):
        self.new_basis, self.action_dim = int(new_basis), int(action_dim)
        self.map = nnx.Linear(
            num_basis * action_dim,
            new_basis * action_dim,
            kernel_init=nnx.initializers.zeros,
            param_dtype=jnp.float32,
            rngs=nnx.Rngs(params=0),
        )

    def __call__(self, features: jax.Array, parent_basis: jax.Array) -> jax.Array:
        """(B, m, d_a) from the parent's basis (B, k, d_a); the features are not read."""
        out = self.map(parent_basis.reshape(parent_basis.shape[0], -1).astype(jnp.float32))
        return out.reshape(parent_basis.shape[0], self.new_basis, self.action_dim)


class ConventionHead(nnx.Module):
    """New functions as a change of action convention of an in-span policy: g_new_j(s) = T_j (sum_i c_ji g_i(s))
    with T_j a (d_a, d_a) matrix and c_j (k,) coefficients of the parent's functions. A reflection, an axis swap
    or a gripper flip of a policy the parent can act is one such function, and its d_a^2 + k numbers are few
    enough to be pinned down by a few demonstrations (an ActionMapHead's k d_a^2 fit their noise). T starts at the
    identity and c at zero: the new functions start at zero, the grown model as its parent."""

    def __init__(self, num_basis: int, new_basis: int, action_dim: int):
        eye = jnp.broadcast_to(jnp.eye(action_dim, dtype=jnp.float32), (new_basis, action_dim, action_dim))
        self.transform = nnx.Param(jnp.array(eye))
        self.mix = nnx.Param(jnp.zeros((new_basis, num_basis), jnp.float32))

    def __call__(self, features: jax.Array, parent_basis: jax.Array) -> jax.Array:
        """(B, m, d_a) from the parent's basis (B, k, d_a); the features are not read."""
        policies = jnp.einsum("jk,bkd->bjd", self.mix[...], parent_basis.astype(jnp.float32))
        return jnp.einsum("jed,bjd->bje", self.transform[...], policies)


def make_new_head(
    parent_head: BasisHead,
    parent_head_config: ConfigDict,
    settings: GrowSettings,
    dtype: str = "float32",
) -> nnx.Module:
    """The new head of `settings.new_basis` functions, a module (features (B, F), parent basis (B, k, d_a)) ->
    (B, m, d_a). kind "convention": a ConventionHead; "action_map": an ActionMapHead (both start at zero: the
    grown model starts as its parent).
    kind "mlp": a BasisHead on the parent head's input; with init "copy" its layers before the output are the
    parent head's (copied) and the output layer starts at zero; with "scratch", all is drawn from settings.seed."""
    if settings.kind == "convention":
        return ConventionHead(parent_head.num_basis, settings.new_basis, parent_head.action_dim)
    if settings.kind == "action_map":
        return ActionMapHead(parent_head.num_basis, settings.new_basis, parent_head.action_dim)
    in_dim = int(parent_head.fc1.kernel.shape[0])
    head = BasisHead(
        in_dim,
        new_head_config(parent_head_config, settings.new_basis),
        parent_head.action_dim,
        dtype=dtype,
        rngs=nnx.Rngs(params=settings.seed),
    )
    if settings.init == "copy":
        for name in ("layer_norm1", "fc1", "blocks", "layer_norm2"):
            nnx.update(getattr(head, name), nnx.state(getattr(parent_head, name)))
        head.fc2.kernel[...] = jnp.zeros_like(head.fc2.kernel[...])
        assert head.fc2.bias is not None  # nnx.Linear's default use_bias
        head.fc2.bias[...] = jnp.zeros_like(head.fc2.bias[...])
    return FeatureHead(head)


def _trained_filter(settings: GrowSettings) -> Any:
    if settings.kind != "mlp" or settings.trained == "all":
        return nnx.Param
    return nnx.All(nnx.Param, nnx.Any(nnx.PathContains("fc2"), nnx.PathContains("layer_norm2")))


def grow_loss(
    head: nnx.Module,
    features: jax.Array,
    parent_basis: jax.Array,
    targets: jax.Array,
    setting_ids: jax.Array,
    one_hot: jax.Array,
    num_settings: int,
    gram_weight: float,
    ridge: float,
    squared: jax.Array | float = 0.0,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The growing loss on cached samples.

    Args:
      head: the new head; features: (N, F); parent_basis: (N, k, d_a) the frozen functions; targets: (N, d_a);
      setting_ids: (N,) int in [0, S); one_hot: scalar 1.0 (one-hot coefficients) or 0.0 (ridge refit);
      squared: scalar weight of the mean squared error in the action term (1 - squared: the L1).
    Returns:
      (loss, {"l1", "gram", "loss"}).
    """
    basis = jnp.concatenate([parent_basis, head(features, parent_basis)], axis=1)  # (N, K, d_a)
    k, total = parent_basis.shape[1], basis.shape[1]
    member = jax.nn.one_hot(setting_ids, num_settings, dtype=basis.dtype)  # (N, S)
    normal = jnp.einsum("ns,nkd,njd->skj", member, basis, basis)
    scale = jnp.mean(jnp.diagonal(normal, axis1=1, axis2=2), axis=1)[:, None, None]
    normal = normal + ridge * scale * jnp.eye(total, dtype=basis.dtype)
    moments = jnp.einsum("ns,nkd,nd->sk", member, basis, targets)
    refit = jnp.linalg.solve(normal, moments[..., None])[..., 0]  # (S, K)
    slots = jnp.minimum(k + jnp.arange(num_settings), total - 1)
    fixed = jax.nn.one_hot(slots, total, dtype=basis.dtype)  # setting s on new function s
    alpha = one_hot * fixed + (1.0 - one_hot) * refit
    error = jnp.einsum("nk,nkd->nd", alpha[setting_ids], basis) - targets
    l1 = jnp.mean(jnp.abs(error))
    gram = gram_loss(basis) if gram_weight else jnp.zeros(())
    loss = squared * jnp.mean(jnp.square(error)) + (1.0 - squared) * l1 + gram_weight * gram
    return loss, {"loss": loss, "l1": l1, "gram": gram}


def train_new_head(
    head: nnx.Module,
    features: np.ndarray,
    parent_basis: np.ndarray,
    targets: np.ndarray,
    setting_ids: np.ndarray,
    num_settings: int,
    settings: GrowSettings,
    progress: bool = True,
) -> list[dict[str, float]]:
    """Train `head` in place on cached samples (full batch, Adam).

    Takes features (N, F), parent_basis (N, k, d_a), targets (N, d_a), setting_ids (N,). Returns the history:
    one {"step", "l1", "gram"} every 50 steps and at the last. Raises InvalidInputError if the loss stops being
    finite (nothing of the head is kept from such a step on: the caller saves nothing).
    """
    optimizer = nnx.Optimizer(head, optax.adam(settings.learning_rate), wrt=_trained_filter(settings))
    data = [jnp.asarray(a) for a in (features, parent_basis, targets, setting_ids)]

    @nnx.jit
    def step(
        head: nnx.Module, optimizer: nnx.Optimizer, one_hot: jax.Array, squared: jax.Array
    ) -> dict[str, jax.Array]:
        grad_fn = nnx.value_and_grad(grow_loss, argnums=nnx.DiffState(0, _trained_filter(settings)), has_aux=True)
        (_, metrics), grads = grad_fn(head, *data, one_hot, num_settings, settings.gram_weight, settings.ridge, squared)
        optimizer.update(head, grads)
        return metrics

    history = []
    for t in tqdm(range(settings.steps), desc="growing", unit="step", disable=not progress):
        metrics = step(
            head, optimizer, jnp.float32(t < settings.one_hot_steps), jnp.float32(t < settings.squared_steps)
        )
        if t % 50 == 0 or t == settings.steps - 1:
            record = {"step": t, **{key: float(metrics[key]) for key in ("l1", "gram")}}
            if not np.isfinite(record["l1"]):
                raise InvalidInputError(
                    f"growing diverged at step {t} (the loss is not finite); lower learning_rate (now "
                    f"{settings.learning_rate}) or check the demonstrations' actions"
                )
            history.append(record)
    return history
