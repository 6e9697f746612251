"""fit_alpha pads the rows it hands a jitted solver and compiles the solve; neither may change the fit."""

import numpy as np
import pytest

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.skills import solve_coefficients
from mosvla_jax.skills.fits import _pad_rows, fit_alpha


@pytest.mark.parametrize("n", [5, 16, 37])
def test_padded_lstsq_fit_equals_the_plain_one(n):
    """Least squares on rows padded to a power of two (masked) gives the unpadded coefficients and residual."""
    rng = np.random.default_rng(n)
    basis = rng.normal(size=(n, 4, 7)).astype(np.float32)
    targets = rng.normal(size=(n, 7)).astype(np.float32)
    mask = np.ones(n, bool)
    mask[0] = False
    table = rng.normal(size=(3, 4)).astype(np.float32)
    alpha, residual = fit_alpha(basis, targets, mask, "lstsq", table, 1.0, "highs")
    plain = solve_coefficients(basis[None], targets[None], mask[None], solver="lstsq")
    np.testing.assert_allclose(alpha, np.asarray(plain.coefficients[0]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(residual, float(plain.relative_residual[0]), rtol=1e-5)


def test_pad_rows_shapes():
    """Rows are padded with masked zeros up to the next power of two, at least 16."""
    basis, targets, mask = _pad_rows(np.ones((17, 2, 3)), np.ones((17, 3)), np.ones(17, bool))
    assert basis.shape == (32, 2, 3)
    assert targets.shape == (32, 3)
    assert mask.sum() == 17
    assert not mask[17:].any()
    assert _pad_rows(np.ones((3, 2, 3)), np.ones((3, 3)), np.ones(3, bool))[2].shape == (16,)


@pytest.mark.parametrize("fit", ["lad", "lad_span", "lad_span_prior"])
def test_compiled_irls_fit_matches_the_exact_lp(fit):
    """The compiled IRLS solve (one jitted call per padded shape) reaches HiGHS's optimum on the same fit."""
    rng = np.random.default_rng(3)
    table = rng.normal(size=(5, 4)).astype(np.float32)
    basis = rng.normal(size=(37, 4, 7)).astype(np.float32)
    targets = np.einsum("k,nkd->nd", table[1], basis) + 0.05 * rng.laplace(size=(37, 7)).astype(np.float32)
    mask = np.ones(37, bool)
    exact, exact_residual = fit_alpha(basis, targets, mask, fit, table, 0.1, "highs")
    irls, irls_residual = fit_alpha(basis, targets, mask, fit, table, 0.1, "irls")
    assert irls_residual == pytest.approx(exact_residual, rel=1e-3)
    np.testing.assert_allclose(irls, exact, atol=1e-2)


def test_compiled_irls_fit_still_refuses_nan():
    """The traced solve cannot check values, so fit_alpha checks them before the call."""
    basis = np.ones((8, 2, 7), np.float32)
    targets = np.ones((8, 7), np.float32)
    targets[3, 2] = np.nan
    with pytest.raises(InvalidInputError, match="NaN"):
        fit_alpha(basis, targets, np.ones(8, bool), "lad", np.ones((2, 2), np.float32), 0.0, "irls")
