"""The parts of growing that need no trained run: the loss, the grown policy's combination of old and new
functions, and the checks of what grow takes."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from hypothesis import given, settings
from hypothesis import strategies as st
from ml_collections import ConfigDict

from mosvla_jax import MoSVLAPolicy
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.growing.demonstrations import Demonstration, check_demonstrations, demonstrations_fingerprint
from mosvla_jax.growing.new_head import GrowSettings, grow_loss, make_new_head
from mosvla_jax.models.basis_head import BasisHead
from mosvla_jax.policy.trained_run import TrainedRun
from mosvla_jax.skills import combine

HEAD = ConfigDict(dict(num_basis=4, hidden=16, num_blocks=1))


def _head(new_basis: int, kind: str = "mlp", init: str = "scratch") -> tuple[BasisHead, nnx.Module]:
    parent = BasisHead(12, HEAD, 3, rngs=nnx.Rngs(params=0))
    return parent, make_new_head(parent, HEAD, GrowSettings(new_basis=new_basis, kind=kind, init=init, seed=1))


@pytest.mark.parametrize("kind", ["convention", "mlp", "action_map"])
def test_a_new_head_starts_as_zero_functions(kind) -> None:
    parent, head = _head(2, kind=kind, init="copy")
    x = jnp.asarray(np.random.default_rng(0).normal(size=(5, 12)), jnp.float32)
    out = head(x, parent(x))
    assert out.shape == (5, 2, 3)
    assert np.all(np.asarray(out) == 0.0)  # the grown model starts as its parent
    if kind == "mlp":  # on the parent head's layers
        np.testing.assert_array_equal(head.head.fc1.kernel[...], parent.fc1.kernel[...])


def test_a_convention_head_is_a_transform_of_an_in_span_policy() -> None:
    """T (c . g): with c one parent function's indicator and T a reflection of x, that function reflected."""
    parent, head = _head(1, kind="convention")
    head.mix[...] = jnp.asarray([[0.0, 0.5, 0.0, 0.5]], jnp.float32)
    head.transform[...] = jnp.diag(jnp.asarray([-1.0, 1.0, 1.0]))[None]
    x = jnp.asarray(np.random.default_rng(2).normal(size=(4, 12)), jnp.float32)
    basis = parent(x)
    policy = 0.5 * (basis[:, 1] + basis[:, 3])
    np.testing.assert_allclose(head(x, basis)[:, 0], policy * jnp.asarray([-1.0, 1.0, 1.0]), rtol=1e-5, atol=1e-6)


def test_an_action_map_can_reflect_a_parent_function() -> None:
    """The new function -x of the parent's first function's x axis: a map the kind can hold exactly."""
    parent, head = _head(1, kind="action_map")
    kernel = np.zeros(head.map.kernel[...].shape, np.float32)
    for dim in range(3):
        kernel[dim, dim] = -1.0 if dim == 0 else 1.0  # function 0's action, x negated
    head.map.kernel[...] = jnp.asarray(kernel)
    x = jnp.asarray(np.random.default_rng(1).normal(size=(4, 12)), jnp.float32)
    basis = parent(x)
    np.testing.assert_allclose(head(x, basis)[:, 0], basis[:, 0] * jnp.asarray([-1.0, 1.0, 1.0]), rtol=1e-6)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), settings_count=st.integers(1, 3))
def test_the_refit_explains_targets_inside_the_old_span_whatever_the_new_functions(seed, settings_count) -> None:
    rng = np.random.default_rng(seed)
    _, head = _head(settings_count)
    n, k, d = 60, 4, 3
    features = jnp.asarray(rng.normal(size=(n, 12)), jnp.float32)
    parent = rng.normal(size=(n, k, d)).astype(np.float32)
    ids = rng.integers(0, settings_count, n)
    alphas = rng.normal(size=(settings_count, k)).astype(np.float32)
    targets = np.einsum("nk,nkd->nd", alphas[ids], parent).astype(np.float32)
    loss, metrics = grow_loss(head, features, parent, targets, ids, jnp.float32(0.0), settings_count, 0.0, 1e-7)
    assert float(metrics["l1"]) < 1e-3 * float(np.mean(np.abs(targets)))
    # one-hot: each setting reads its own new function alone, which knows nothing of the targets yet
    one_hot = grow_loss(head, features, parent, targets, ids, jnp.float32(1.0), settings_count, 0.0, 1e-7)[1]["l1"]
    new = np.asarray(head(features, parent))[np.arange(n), ids]
    np.testing.assert_allclose(float(one_hot), np.mean(np.abs(new - targets)), rtol=1e-5)
    assert float(loss) == pytest.approx(float(metrics["l1"]))


def _grown_policy(k: int, m: int) -> MoSVLAPolicy:
    run = TrainedRun(
        config=ConfigDict(), step=0, datasets=[], coefficients=np.zeros((1, k + m), np.float32), basis=None,  # type: ignore[arg-type]
        parent_num_basis=k, lineage=("parent",),
    )  # fmt: skip
    return MoSVLAPolicy(run, None, 1)  # type: ignore[arg-type]


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000), k=st.integers(1, 24), m=st.integers(1, 4), rows=st.integers(1, 9),
    broken=st.sampled_from([0.0, np.inf, np.nan]),
)  # fmt: skip
def test_rows_without_new_coefficients_combine_bit_for_bit_as_the_parent(seed, k, m, rows, broken) -> None:
    """Even where a new function's output overflows: an old skill never reads the new functions."""
    rng = np.random.default_rng(seed)
    basis = rng.normal(size=(rows, k + m, 7)).astype(np.float32)
    if broken:
        basis[0, k + m - 1, int(rng.integers(7))] = broken
    coefficients = rng.normal(size=(rows, k + m)).astype(np.float32)
    old_rows = rng.random(rows) < 0.5
    coefficients[old_rows, k:] = 0.0
    actions = _grown_policy(k, m)._combine(coefficients, basis)
    parent = np.asarray(combine(coefficients[:, :k], basis[:, :k]), np.float32)
    assert np.array_equal(actions[old_rows].view(np.uint32), parent[old_rows].view(np.uint32))
    with np.errstate(invalid="ignore"):
        new = np.asarray(combine(coefficients[:, k:], basis[:, k:]), np.float32)
    np.testing.assert_array_equal(actions[~old_rows], (parent + new)[~old_rows])


def _demo(steps: int = 3, **changes) -> Demonstration:
    fields = dict(
        images=np.zeros((steps, 8, 8, 3), np.uint8),
        instruction="pick up the red block",
        actions=np.zeros((steps, 7), np.float32),
        setting="mirror",
    )
    fields.update(changes)
    return Demonstration(**fields)


@pytest.mark.parametrize(
    ("demos", "message"),
    [
        ([], "non-empty list"),
        ("demo", "non-empty list"),
        ([{"images": 1}], "wrap each episode"),
        ([_demo(setting=" ")], "no setting name"),
        ([_demo(), _demo(actions=np.full((3, 7), np.nan))], "demonstration 1: actions hold NaN"),
        ([_demo(actions=np.zeros((2, 7)))], "3 frames but 2 actions"),
        ([_demo(images=np.zeros((3, 8, 8, 3), np.float32))], "demonstration 0: images must be uint8"),
        ([_demo(instruction="")], "instruction is empty"),
    ],
)
def test_bad_demonstrations_get_one_error_naming_the_demonstration(demos, message) -> None:
    with pytest.raises(InvalidInputError, match=message):
        check_demonstrations(demos, 7)


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        (dict(new_basis=0), "new_basis must be >= 1"),
        (dict(steps=0), "steps must be >= 1"),
        (dict(learning_rate=0.0), "learning_rate"),
        (dict(new_basis=1, one_hot_steps=10), "new_basis must be >= 2"),
        (dict(init="random"), "init one of"),
        (dict(kind="transformer"), "kind must be one of"),
    ],
)
def test_bad_grow_settings_name_the_field(fields, message) -> None:
    with pytest.raises(InvalidInputError, match=message):
        GrowSettings(**{"new_basis": 2, **fields}).check(settings=2)
    GrowSettings(new_basis=2).check(settings=2)


def test_the_fingerprint_changes_with_any_byte_of_the_demonstrations() -> None:
    demos = [_demo(), _demo(setting="other")]
    reference = demonstrations_fingerprint(demos)
    assert demonstrations_fingerprint([_demo(), _demo(setting="other")]) == reference
    flipped = np.zeros((3, 8, 8, 3), np.uint8)
    flipped[2, 7, 7, 2] = 1
    assert demonstrations_fingerprint([_demo(images=flipped), _demo(setting="other")]) != reference
    assert demonstrations_fingerprint([_demo(), _demo(setting="another")]) != reference
    assert demonstrations_fingerprint(demos[::-1]) != reference
