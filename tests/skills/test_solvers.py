"""Least-absolute-error coefficient solvers: agreement, invariances, hand-solved fits, degenerate input."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.skills import SOLVERS, SolveResult, l1_objective, solve_coefficients

# One shape for most irls calls: every new shape costs a few seconds of compilation.
SHAPE = (3, 40, 6, 3)  # datasets, samples, basis functions, action dims
EXACT = ("highs", "cvxpy")
L1_SOLVERS = ("highs", "cvxpy", "irls")
FEW = settings(max_examples=8, deadline=None)


def f32(x: np.ndarray) -> np.ndarray:
    """Round to float32 and back, so that float32 and float64 solvers see the same problem."""
    return np.asarray(x, np.float32).astype(np.float64)


def make_problem(
    seed: int, shape: tuple = SHAPE, noise: float = 0.5, outliers: float = 0.05, outlier_scale: float = 20.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """basis (D, m, k, d_a), targets (D, m, d_a) = basis . alpha + Laplace noise + gross outliers, alpha."""
    rng = np.random.default_rng(seed)
    datasets, m, k, d_a = shape
    basis = rng.normal(size=shape)
    alpha = rng.normal(size=(datasets, k))
    targets = np.einsum("dmkj,dk->dmj", basis, alpha) + rng.laplace(scale=noise, size=(datasets, m, d_a))
    targets += (rng.random(targets.shape) < outliers) * rng.normal(scale=outlier_scale, size=targets.shape)
    return f32(basis), f32(targets), alpha


def objective(result: SolveResult, basis: np.ndarray, targets: np.ndarray, mask=None) -> np.ndarray:
    """The float64 objective of a result's coefficients, whatever precision the solver used."""
    return l1_objective(np.asarray(result.coefficients, np.float64), basis, targets, mask)


def rel_gap(value: np.ndarray, best: np.ndarray) -> np.ndarray:
    return (value - best) / np.maximum(best, 1e-300)


# --- agreement between solvers -------------------------------------------------------------------------


@FEW
@given(
    seed=st.integers(0, 2**32 - 1),
    noise=st.floats(0.3, 1.0),
    outliers=st.floats(0.0, 0.1),
    outlier_scale=st.floats(5.0, 50.0),
)
def test_solvers_agree_on_random_problems_with_outliers(seed, noise, outliers, outlier_scale):
    basis, targets, _ = make_problem(seed, noise=noise, outliers=outliers, outlier_scale=outlier_scale)
    highs = objective(solve_coefficients(basis, targets, solver="highs"), basis, targets)
    cvx = objective(solve_coefficients(basis, targets, solver="cvxpy"), basis, targets)
    irls = objective(solve_coefficients(basis, targets, solver="irls"), basis, targets)
    assert np.all(np.abs(rel_gap(highs, cvx)) <= 1e-8)
    assert np.all(rel_gap(irls, highs) <= 1e-5)
    assert np.all(rel_gap(irls, highs) >= -1e-9)  # nothing beats the exact optimum


def test_reported_diagnostics_match_the_coefficients():
    basis, targets, _ = make_problem(0)
    for solver in SOLVERS:
        result = solve_coefficients(basis, targets, solver=solver)
        assert result.solver == solver
        assert np.asarray(result.coefficients).shape == (SHAPE[0], SHAPE[2])
        np.testing.assert_allclose(np.asarray(result.objective), objective(result, basis, targets), rtol=1e-5)
        np.testing.assert_allclose(
            np.asarray(result.relative_residual),
            np.asarray(result.objective) / np.abs(targets).sum(axis=(1, 2)),
            rtol=1e-5,
        )
        assert np.all(np.asarray(result.iterations) >= 1)


def test_host_solvers_return_float64_numpy_and_irls_float32_jax():
    basis, targets, _ = make_problem(1)
    for solver in EXACT:
        result = solve_coefficients(jnp.asarray(basis), jnp.asarray(targets), solver=solver)
        assert isinstance(result.coefficients, np.ndarray)
        assert result.coefficients.dtype == np.float64
    result = solve_coefficients(basis, targets, solver="irls")
    assert isinstance(result.coefficients, jax.Array)
    assert result.coefficients.dtype == jnp.float32
    assert len(jax.tree.leaves(result)) == 4  # a pytree: jit can return it


# --- invariances ---------------------------------------------------------------------------------------


@FEW
@given(seed=st.integers(0, 2**32 - 1))
def test_row_permutation_invariance(seed):
    basis, targets, _ = make_problem(seed)
    order = np.random.default_rng(seed).permutation(SHAPE[1])
    for solver in ("highs", "irls"):
        plain = solve_coefficients(basis, targets, solver=solver)
        permuted = solve_coefficients(basis[:, order], targets[:, order], solver=solver)
        tol = 1e-9 if solver == "highs" else 1e-5
        assert np.all(np.abs(rel_gap(objective(permuted, basis, targets), objective(plain, basis, targets))) <= tol)
    exact = solve_coefficients(basis, targets, solver="highs").coefficients
    np.testing.assert_allclose(
        solve_coefficients(basis[:, order], targets[:, order], solver="highs").coefficients, exact, rtol=1e-7, atol=1e-9
    )


@FEW
@given(seed=st.integers(0, 2**32 - 1), scale=st.sampled_from([-3.0, 1e-3, 0.5, 1e3]))
def test_scaling_the_targets_scales_alpha(seed, scale):
    basis, targets, _ = make_problem(seed)
    exact = solve_coefficients(basis, targets, solver="highs").coefficients
    np.testing.assert_allclose(
        solve_coefficients(basis, scale * targets, solver="highs").coefficients,
        scale * exact,
        rtol=1e-7,
        atol=1e-9 * abs(scale),
    )
    scaled_targets = f32(scale * targets)
    best = np.abs(scale) * objective(solve_coefficients(basis, targets, solver="highs"), basis, targets)
    irls = objective(solve_coefficients(basis, scaled_targets, solver="irls"), basis, scaled_targets)
    assert np.all(rel_gap(irls, best) <= 1e-5)
    lstsq = solve_coefficients(basis, targets, solver="lstsq").coefficients
    np.testing.assert_allclose(
        solve_coefficients(basis, scaled_targets, solver="lstsq").coefficients,
        scale * np.asarray(lstsq),
        rtol=1e-4,
        atol=1e-5 * abs(scale),
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gross_outliers_barely_move_l1_but_move_least_squares(seed):
    rng = np.random.default_rng(seed)
    basis, clean, alpha = make_problem(seed, noise=0.05, outliers=0.0)
    corrupted = clean + (rng.random(clean.shape) < 0.05) * rng.normal(scale=100.0, size=clean.shape)
    for solver in ("highs", "irls"):
        moved = np.asarray(solve_coefficients(basis, corrupted, solver=solver).coefficients) - np.asarray(
            solve_coefficients(basis, clean, solver=solver).coefficients
        )
        ls_moved = np.asarray(solve_coefficients(basis, corrupted, solver="lstsq").coefficients) - np.asarray(
            solve_coefficients(basis, clean, solver="lstsq").coefficients
        )
        l1_shift = np.linalg.norm(moved, axis=1)
        ls_shift = np.linalg.norm(ls_moved, axis=1)
        assert np.all(l1_shift < 0.05 * np.linalg.norm(alpha, axis=1))
        assert np.all(ls_shift > 10 * l1_shift)


@FEW
@given(seed=st.integers(0, 2**32 - 1))
def test_a_mask_equals_dropping_the_rows(seed):
    rng = np.random.default_rng(seed)
    basis, targets, _ = make_problem(seed)
    mask = rng.random(SHAPE[:2]) < 0.6
    mask[:, : SHAPE[2]] = True  # enough valid samples for a unique fit
    garbage_basis, garbage_targets = basis.copy(), targets.copy()
    garbage_basis[~mask] = np.nan  # invalid samples may hold anything
    garbage_targets[~mask] = 1e30
    highs = solve_coefficients(garbage_basis, garbage_targets, mask, solver="highs")
    irls = solve_coefficients(garbage_basis, garbage_targets, mask, solver="irls")
    lstsq = solve_coefficients(garbage_basis, garbage_targets, mask, solver="lstsq")
    for d in range(SHAPE[0]):
        kept_basis, kept_targets = basis[d : d + 1, mask[d]], targets[d : d + 1, mask[d]]
        dropped = solve_coefficients(kept_basis, kept_targets, solver="highs")
        np.testing.assert_allclose(highs.coefficients[d], dropped.coefficients[0], rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(highs.objective[d], dropped.objective[0], rtol=1e-10)
        irls_objective = objective(irls, basis, targets, mask)[d]
        assert rel_gap(irls_objective, dropped.objective[0]) <= 1e-5
        G = kept_basis[0].transpose(0, 2, 1).reshape(-1, SHAPE[2])
        samples = mask[d].sum()
        expected = np.linalg.solve(G.T @ G / samples + 1e-3 * np.eye(SHAPE[2]), G.T @ kept_targets[0].ravel() / samples)
        np.testing.assert_allclose(np.asarray(lstsq.coefficients[d]), expected, rtol=2e-4, atol=1e-5)
    assert np.all(np.isfinite(np.asarray(irls.coefficients)))


# --- hand-solved problems ------------------------------------------------------------------------------


def tiny(column0, column1, y) -> tuple[np.ndarray, np.ndarray]:
    """One dataset, 5 samples, 2 basis functions, 1 action dim."""
    basis = np.stack([column0, column1], axis=-1).astype(np.float64)[None, :, :, None]
    return basis, np.asarray(y, np.float64)[None, :, None]


@pytest.mark.parametrize("solver", L1_SOLVERS)
def test_l1_fit_of_a_constant_is_the_median(solver):
    y = [1.0, 2.0, 7.0, 100.0, -3.0]
    basis, targets = tiny(np.ones(5), np.zeros(5), y)  # the zero column must get coefficient 0
    result = solve_coefficients(basis, targets, solver=solver)
    np.testing.assert_allclose(np.asarray(result.coefficients)[0], [2.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(result.objective)[0], 109.0, rtol=1e-6)


def test_least_squares_fit_of_a_constant_is_the_ridge_mean():
    basis, targets = tiny(np.ones(5), np.zeros(5), [1.0, 2.0, 7.0, 100.0, -3.0])
    result = solve_coefficients(basis, targets, solver="lstsq")
    np.testing.assert_allclose(np.asarray(result.coefficients)[0], [21.4 / (1 + 1e-3), 0.0], rtol=1e-6)


@pytest.mark.parametrize("solver", L1_SOLVERS)
def test_weighted_median(solver):
    # min_a sum |y - a g|: ratios y/g = 1, 2, 1, 5, -4 with weights |g| = 1, 1, 3, 1, 1 -> weighted median 1.
    basis, targets = tiny([1.0, 1.0, 3.0, 1.0, 1.0], np.zeros(5), [1.0, 2.0, 3.0, 5.0, -4.0])
    result = solve_coefficients(basis, targets, solver=solver)
    np.testing.assert_allclose(np.asarray(result.coefficients)[0, 0], 1.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(result.objective)[0], 10.0, rtol=1e-6)


@pytest.mark.parametrize("solver", L1_SOLVERS)
def test_l1_line_through_four_collinear_points_ignores_the_fifth(solver):
    # y = a0 + a1 x through (0,0) (1,1) (2,2) (3,3) and the outlier (4,20): the L1 line is y = x, objective 16;
    # any other line leaves at least two of the collinear points off it and costs more.
    x = np.arange(5.0)
    basis, targets = tiny(np.ones(5), x, [0.0, 1.0, 2.0, 3.0, 20.0])
    result = solve_coefficients(basis, targets, solver=solver)
    np.testing.assert_allclose(np.asarray(result.coefficients)[0], [0.0, 1.0], atol=1e-5)
    np.testing.assert_allclose(np.asarray(result.objective)[0], 16.0, rtol=1e-6)


@pytest.mark.parametrize("solver", EXACT)
def test_one_coefficient_shared_by_the_action_dims(solver):
    # One sample, g = (1, 2, 4) over 3 action dims, y = (1, 1, 10): ratios 1, 0.5, 2.5 with weights 1, 2, 4;
    # the weighted median is 2.5 and the objective 1.5 + 4 + 0 = 5.5.
    basis = np.array([1.0, 2.0, 4.0])[None, None, None, :]
    targets = np.array([1.0, 1.0, 10.0])[None, None, :]
    result = solve_coefficients(basis, targets, solver=solver)
    np.testing.assert_allclose(result.coefficients[0, 0], 2.5, rtol=1e-7)
    np.testing.assert_allclose(result.objective[0], 5.5, rtol=1e-7)


# --- degenerate input ----------------------------------------------------------------------------------


@pytest.mark.parametrize("solver", SOLVERS)
def test_duplicate_columns(solver):
    basis, targets, _ = make_problem(3)
    basis[:, :, 1] = basis[:, :, 0]
    result = solve_coefficients(basis, targets, solver=solver)
    coefficients = np.asarray(result.coefficients, np.float64)
    assert np.all(np.isfinite(coefficients))
    assert np.all(np.abs(coefficients) < 100)
    if solver != "lstsq":
        reduced = solve_coefficients(np.delete(basis, 1, axis=2), targets, solver="highs").objective
        gap = rel_gap(objective(result, basis, targets), reduced)
        assert np.all(np.abs(gap) <= (1e-5 if solver == "irls" else 1e-8))


@pytest.mark.parametrize("solver", SOLVERS)
def test_all_zero_column(solver):
    basis, targets, _ = make_problem(4)
    basis[:, :, 2] = 0.0
    result = solve_coefficients(basis, targets, solver=solver)
    coefficients = np.asarray(result.coefficients, np.float64)
    np.testing.assert_allclose(coefficients[:, 2], 0.0, atol=1e-6)
    if solver != "lstsq":
        reduced = solve_coefficients(np.delete(basis, 2, axis=2), targets, solver="highs").objective
        gap = rel_gap(objective(result, basis, targets), reduced)
        assert np.all(np.abs(gap) <= (1e-5 if solver == "irls" else 1e-8))


@pytest.mark.parametrize("solver", SOLVERS)
def test_fewer_rows_than_unknowns(solver):
    rng = np.random.default_rng(5)
    basis, targets = rng.normal(size=(2, 1, 8, 3)), rng.normal(size=(2, 1, 3))  # 3 rows, 8 unknowns
    result = solve_coefficients(basis, targets, solver=solver)
    assert np.all(np.isfinite(np.asarray(result.coefficients)))
    if solver != "lstsq":  # an exact fit exists
        assert np.all(np.asarray(result.relative_residual) <= 1e-5)


@pytest.mark.parametrize("solver", SOLVERS)
def test_a_short_demo_through_the_mask(solver):
    basis, targets, _ = make_problem(6)
    mask = np.ones(SHAPE[:2], bool)
    mask[1, 1:] = False  # dataset 1 keeps one sample: 3 rows for 6 unknowns
    result = solve_coefficients(basis, targets, mask, solver=solver)
    assert np.all(np.isfinite(np.asarray(result.coefficients)))
    if solver != "lstsq":
        assert np.asarray(result.relative_residual)[1] <= 1e-5


@pytest.mark.parametrize("solver", SOLVERS)
def test_all_zero_targets_and_an_all_zero_basis(solver):
    basis, targets, _ = make_problem(7)
    zero = solve_coefficients(basis, np.zeros_like(targets), solver=solver)
    np.testing.assert_allclose(np.asarray(zero.coefficients), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(zero.objective), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(zero.relative_residual), 0.0, atol=1e-12)
    basis[0] = 0.0
    result = solve_coefficients(basis, targets, solver=solver)
    np.testing.assert_allclose(np.asarray(result.coefficients)[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(result.relative_residual)[0], 1.0, rtol=1e-6)


# --- errors --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("solver", SOLVERS)
def test_empty_mask_names_the_dataset(solver):
    basis, targets, _ = make_problem(8)
    mask = np.ones(SHAPE[:2], bool)
    mask[1] = False
    with pytest.raises(InvalidInputError, match=r"mask selects no samples for dataset 1") as err:
        solve_coefficients(basis, targets, mask, solver=solver)
    assert isinstance(err.value, ValueError)


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize(("array", "bad"), [("basis", np.nan), ("targets", np.inf)])
def test_non_finite_input_names_dataset_sample_and_array(solver, array, bad):
    basis, targets, _ = make_problem(9)
    (basis if array == "basis" else targets)[2, 3] = bad
    with pytest.raises(ValueError, match=rf"{array} contains NaN or inf in dataset 2 \(first at sample 3\)"):
        solve_coefficients(basis, targets, solver=solver)


def test_bad_names_and_shapes():
    basis, targets, _ = make_problem(10)
    with pytest.raises(InvalidInputError, match="unknown coefficient solver 'simplex'"):
        solve_coefficients(basis, targets, solver="simplex")
    with pytest.raises(InvalidInputError, match="targets must have shape"):
        solve_coefficients(basis, targets[:, :, :2], solver="highs")
    with pytest.raises(InvalidInputError, match="mask must have shape"):
        solve_coefficients(basis, targets, np.ones((2, 2), bool), solver="highs")
    with pytest.raises(InvalidInputError, match="basis must have shape"):
        solve_coefficients(basis[0], targets, solver="highs")


# --- on device, inside jit -----------------------------------------------------------------------------


def test_irls_runs_inside_jit_and_never_returns_nan():
    basis, targets, _ = make_problem(11)
    mask = np.ones(SHAPE[:2], bool)
    solve = jax.jit(partial(solve_coefficients, solver="irls"))
    eager = solve_coefficients(basis, targets, mask, solver="irls")
    jitted = solve(jnp.asarray(basis), jnp.asarray(targets), jnp.asarray(mask))
    assert isinstance(jitted, SolveResult)
    assert jitted.solver == "irls"
    np.testing.assert_allclose(np.asarray(jitted.coefficients), np.asarray(eager.coefficients), rtol=1e-5, atol=1e-6)
    basis[1, 4, 2, 0] = np.nan  # under jit nothing can raise: dataset 1 gets zeros and a NaN objective
    poisoned = solve(jnp.asarray(basis), jnp.asarray(targets), jnp.asarray(mask))
    coefficients = np.asarray(poisoned.coefficients)
    assert np.all(coefficients[1] == 0)
    assert np.isnan(np.asarray(poisoned.objective)[1])
    np.testing.assert_allclose(coefficients[[0, 2]], np.asarray(eager.coefficients)[[0, 2]], rtol=1e-5, atol=1e-6)
    with pytest.raises(InvalidInputError, match="cannot be traced"):
        jax.jit(partial(solve_coefficients, solver="highs"))(jnp.asarray(basis), jnp.asarray(targets))


def test_irls_warm_start():
    basis, targets, _ = make_problem(12)
    exact = solve_coefficients(basis, targets, solver="highs")
    best = objective(exact, basis, targets)
    from_optimum = solve_coefficients(basis, targets, solver="irls", warm_start=exact.coefficients)
    assert np.all(rel_gap(objective(from_optimum, basis, targets), best) <= 1e-6)
    previous = exact.coefficients + 0.1 * np.random.default_rng(12).normal(size=exact.coefficients.shape)
    from_previous = solve_coefficients(basis, targets, solver="irls", warm_start=previous)
    assert np.all(rel_gap(objective(from_previous, basis, targets), best) <= 1e-5)
    with pytest.raises(InvalidInputError, match="warm_start must have shape"):
        solve_coefficients(basis, targets, solver="irls", warm_start=previous[:, :2])
