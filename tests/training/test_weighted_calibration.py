"""calibration.warmup_dim_weights: the weighted LAD fit minimises sum_d w_d |residual_d| over the buffers."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mosvla_jax.skills import solve_coefficients
from mosvla_jax.training.calibration import weight_dimensions


def _two_explanations(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Basis (1, m, 2, 4) and targets (1, m, 4) where dims 0-1 are fitted exactly by alpha_xy and dims 2-3 by
    alpha_rest, two different coefficient vectors."""
    rng = np.random.default_rng(seed)
    basis = rng.normal(size=(1, 40, 2, 4)).astype(np.float32)
    alpha_xy, alpha_rest = np.array([1.0, -0.5]), np.array([-0.3, 2.0])
    targets = np.concatenate(
        [np.einsum("k,smkd->smd", alpha_xy, basis[..., :2]), np.einsum("k,smkd->smd", alpha_rest, basis[..., 2:])],
        axis=-1,
    )
    return basis, targets.astype(np.float32), alpha_xy, alpha_rest


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**16))
def test_zero_weights_drop_dimensions_from_the_fit(seed):
    basis, targets, alpha_xy, alpha_rest = _two_explanations(seed)
    xy_only = solve_coefficients(*weight_dimensions(basis, targets, np.array([1.0, 1.0, 0.0, 0.0])))
    rest_only = solve_coefficients(*weight_dimensions(basis, targets, np.array([0.0, 0.0, 3.0, 3.0])))
    np.testing.assert_allclose(np.asarray(xy_only.coefficients)[0], alpha_xy, atol=1e-4)
    np.testing.assert_allclose(np.asarray(rest_only.coefficients)[0], alpha_rest, atol=1e-4)
    # the unweighted fit cannot explain both blocks: its objective is far from zero
    assert float(np.asarray(solve_coefficients(basis, targets).objective)[0]) > 1e-2


def test_weighting_scales_each_dimension_and_none_is_the_identity():
    basis, targets, _, _ = _two_explanations(0)
    weights = np.array([2.0, 0.0, 1.0, 0.5])
    scaled_basis, scaled_targets = weight_dimensions(basis, targets, weights)
    np.testing.assert_allclose(scaled_basis, basis * weights[None, None, None, :])
    np.testing.assert_allclose(scaled_targets, targets * weights[None, None, :])
    same_basis, same_targets = weight_dimensions(basis, targets, None)
    assert same_basis is basis
    assert same_targets is targets
