"""combine() and the Gram regulariser on hand-worked examples."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mosvla_jax.skills.combine import combine
from mosvla_jax.skills.gram import gram_loss, gram_matrix


def test_combine_shapes_and_values():
    basis = jnp.arange(2 * 3 * 4, dtype=jnp.float32).reshape(2, 3, 4)  # (B=2, k=3, d_a=4)
    per_sample = jnp.array([[1.0, 0.0, 0.0], [0.0, 0.0, 2.0]])
    out = combine(per_sample, basis)
    assert out.shape == (2, 4)
    np.testing.assert_allclose(out[0], basis[0, 0])
    np.testing.assert_allclose(out[1], 2 * basis[1, 2])
    shared = combine(jnp.array([1.0, -1.0, 0.5]), basis)  # one alpha for every sample
    np.testing.assert_allclose(shared, basis[:, 0] - basis[:, 1] + 0.5 * basis[:, 2])


def test_combine_keeps_numpy_in_numpy_and_jax_in_jax():
    basis = np.arange(2 * 3 * 4, dtype=np.float32).reshape(2, 3, 4)
    alpha = np.array([1.0, -1.0, 0.5], np.float32)
    on_host = combine(alpha, basis)
    assert isinstance(on_host, np.ndarray)  # no jax dispatch, so no compile per row count
    on_device = combine(jnp.asarray(alpha), basis)
    assert isinstance(on_device, jax.Array)
    np.testing.assert_allclose(on_host, np.asarray(on_device), rtol=1e-6)
    traced = jax.jit(combine)(alpha, basis)
    np.testing.assert_allclose(on_host, np.asarray(traced), rtol=1e-6)


def test_gram_hand_example():
    # two samples, k = 2, d_a = 2: g_1 = e_1 always, g_2 = (1, 1) then (0, 1)
    basis = jnp.array([[[1.0, 0.0], [1.0, 1.0]], [[1.0, 0.0], [0.0, 1.0]]])
    np.testing.assert_allclose(gram_matrix(basis), [[1.0, 0.5], [0.5, 1.5]])
    # (1-1)^2 + 2 * 0.5^2 + (1.5-1)^2 = 0.75
    np.testing.assert_allclose(gram_loss(basis), 0.75)


@settings(max_examples=20, deadline=None)
@given(st.integers(1, 6), st.integers(0, 1000))
def test_gram_loss_is_zero_for_orthonormal_basis(k, seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(7, 7)))
    basis = jnp.asarray(q[:k])[None]  # one sample whose k basis rows are orthonormal in R^7
    assert float(gram_loss(basis)) < 1e-10
    assert float(gram_loss(2 * basis)) > 1.0


def test_gram_gradient_matches_finite_differences_and_descends():
    """jax.grad of the Gram loss against central differences (float64 numpy, the formula written out), and one
    small step against the gradient lowers the loss (a sign error on the term would raise it)."""
    rng = np.random.default_rng(1)
    basis = rng.normal(size=(5, 3, 2))

    def by_hand(b: np.ndarray) -> float:
        gram = np.einsum("bid,bjd->ij", b, b) / len(b)
        return float(np.sum((gram - np.eye(3)) ** 2))

    grad = np.asarray(jax.grad(gram_loss)(jnp.asarray(basis, jnp.float32)))
    numeric = np.zeros_like(basis)
    for index in np.ndindex(basis.shape):
        step = np.zeros_like(basis)
        step[index] = 1e-5
        numeric[index] = (by_hand(basis + step) - by_hand(basis - step)) / 2e-5
    np.testing.assert_allclose(grad, numeric, rtol=1e-3, atol=1e-3)
    assert by_hand(basis - 1e-3 * grad) < by_hand(basis)
