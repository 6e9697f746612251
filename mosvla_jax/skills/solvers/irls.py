"""On-device least-absolute-error fits: iteratively reweighted least squares with an epsilon anneal.

Each iteration minimises the quadratic majoriser of the smoothed objective sum_j sqrt(r_j^2 + eps^2), i.e.
a weighted least-squares step with w_j = 1 / sqrt(r_j^2 + eps^2) (one k x k solve), and then moves along
that step by a line search on the true L1 objective, so the objective never increases. eps shrinks
geometrically from the typical residual to EPS_MIN times the mean |target| (a fixed eps stalls near 1e-6
relative gap). IRLS alone converges slowly where rows are few per unknown (1e-3 to 1e-2 relative gap on
short demos such as 28 rows for 16 unknowns), so simplex pivots (simplex.py) then finish at an optimal
vertex.

Pure jax with static iteration counts, vmapped over datasets, in float32: it runs on whatever device the
basis lives on and can be called inside jax.jit. float32 data limit the attainable relative gap to about
k * 6e-8 * mean|y| / mean|residual|: ~1e-7 for noisy fits, ~1e-5 when residuals are 1000x smaller than y.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.skills.solvers.problem import stack_rows
from mosvla_jax.skills.solvers.result import SolveResult, device_result
from mosvla_jax.skills.solvers.simplex import finish_at_vertex

DEFAULT_ITERATIONS = 5
DEFAULT_PIVOTS = 48
PIVOT_ROUNDS = 2  # rounds of pivots, each on the smallest residuals at its start
EPS_MIN = 1e-6  # smoothing floor, relative to the mean |target|
RIDGE = 1e-6  # relative to each diagonal entry of the weighted Gram; keeps rank-deficient bases solvable
MAX_STEP = 4.0  # line-search bracket [0, MAX_STEP] in units of the IRLS step
LINE_SEARCH_STEPS = 10  # bisection halvings; the pivots make the last digits exact

_HIGHEST = jax.lax.Precision.HIGHEST


def _solve_psd(H: jax.Array, g: jax.Array) -> jax.Array:
    """(H + ridge)^-1 g for a PSD k x k H, Jacobi-scaled; a zero step where the factorisation breaks down."""
    diag = jnp.diagonal(H)
    scale = jax.lax.rsqrt(jnp.where(diag > 0, diag, 1.0))
    Hs = H * scale[:, None] * scale[None, :] + RIDGE * jnp.eye(H.shape[0], dtype=H.dtype)
    step = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(Hs), (g * scale)[:, None])[:, 0] * scale
    return jnp.where(jnp.all(jnp.isfinite(step)), step, 0.0)


def _line_search(r: jax.Array, q: jax.Array) -> jax.Array:
    """argmin over s in [0, MAX_STEP] of sum_j |r_j - s q_j|, by bisection on its nondecreasing slope."""

    def slope(s):
        return -jnp.sum(q * jnp.sign(r - s * q))

    def halve(_, bracket):
        lo, hi = bracket
        mid = 0.5 * (lo + hi)
        rising = slope(mid) > 0
        return jnp.where(rising, lo, mid), jnp.where(rising, mid, hi)

    bracket = (jnp.zeros((), r.dtype), jnp.asarray(MAX_STEP, r.dtype))
    lo, hi = jax.lax.fori_loop(0, LINE_SEARCH_STEPS, halve, bracket)
    return jnp.where(jnp.sum(jnp.abs(r - hi * q)) < jnp.sum(jnp.abs(r - lo * q)), hi, lo)


def _irls_single(
    G: jax.Array, y: jax.Array, n_valid: jax.Array, start: jax.Array | None, iterations: int, pivots: int
) -> tuple[jax.Array, jax.Array]:
    """One dataset: G (n, k) with invalid rows zeroed, y (n,) likewise, n_valid (), start (k,) or None.

    Returns (alpha (k,), iterations + pivots taken ()).
    """
    y_scale = jnp.sum(jnp.abs(y)) / n_valid
    eps_min = EPS_MIN * jnp.where(y_scale > 0, y_scale, 1.0)
    gram = jnp.einsum("nk,nl->kl", G, G, precision=_HIGHEST)
    if start is None:
        a = _solve_psd(gram, jnp.einsum("nk,n->k", G, y, precision=_HIGHEST))
    else:
        a = jnp.where(jnp.isfinite(start), start, 0.0)
    r = y - jnp.einsum("nk,k->n", G, a, precision=_HIGHEST)
    eps0 = jnp.maximum(jnp.sum(jnp.abs(r)) / n_valid, eps_min)
    decay = (eps_min / eps0) ** (1.0 / max(iterations - 1, 1))

    def step(t, state):
        a, r = state
        eps = jnp.maximum(eps0 * decay**t, eps_min)
        Gw = G * jax.lax.rsqrt(r * r + eps * eps)[:, None]
        d = _solve_psd(
            jnp.einsum("nk,nl->kl", Gw, G, precision=_HIGHEST), jnp.einsum("nk,n->k", Gw, r, precision=_HIGHEST)
        )
        q = jnp.einsum("nk,k->n", G, d, precision=_HIGHEST)
        s = _line_search(r, q)
        return a + s * d, r - s * q  # the pivots recompute the residual exactly

    a, _ = jax.lax.fori_loop(0, iterations, step, (a, r))
    taken = jnp.zeros((), jnp.int32)
    if pivots > 0:
        # The pivots work on the rows with the smallest residuals at their start; when IRLS stopped far from the
        # optimum a row outside that set may have to change sign, so a second round re-selects the set around
        # the first round's vertex (it ends after one pricing where the first round already was optimal).
        for _ in range(PIVOT_ROUNDS):
            a, more = finish_at_vertex(G, y, a, gram, pivots)
            taken = taken + more
    # An all-zero basis column does not affect the fit; report 0 rather than round-off.
    return jnp.where(jnp.diagonal(gram) > 0, a, 0.0), iterations + taken


@partial(jax.jit, static_argnames=("iterations", "pivots"))
def _irls(
    basis: jax.Array, targets: jax.Array, mask: jax.Array, warm_start: jax.Array | None, iterations: int, pivots: int
) -> SolveResult:
    G, y, rows = stack_rows(basis.astype(jnp.float32), targets.astype(jnp.float32), mask, jnp)
    # Under jit nothing can raise: a dataset with NaN/inf among its valid rows gets zero coefficients and a
    # NaN objective instead (concrete input was already rejected by check_values).
    row_finite = jnp.isfinite(y) & jnp.all(jnp.isfinite(G), axis=2)
    finite = jnp.all(row_finite | ~rows, axis=1)
    rows = rows & row_finite
    G = jnp.where(rows[..., None], G, 0.0)
    y = jnp.where(rows, y, 0.0)
    n_valid = jnp.maximum(jnp.sum(rows, axis=1), 1).astype(jnp.float32)
    start = None if warm_start is None else warm_start.astype(jnp.float32)
    in_axes = (0, 0, 0, None if start is None else 0)
    solve = jax.vmap(partial(_irls_single, iterations=iterations, pivots=pivots), in_axes=in_axes)
    coefficients, steps = solve(G, y, n_valid, start)
    coefficients = jnp.where(finite[:, None], coefficients, 0.0)
    prediction = jnp.einsum("dnk,dk->dn", G, coefficients, precision=_HIGHEST)
    result = device_result(prediction, y, rows, coefficients, iterations, "irls")
    nan = jnp.where(finite, 0.0, jnp.nan)
    return dataclasses.replace(
        result, objective=result.objective + nan, iterations=steps, relative_residual=result.relative_residual + nan
    )


def solve_irls(
    basis: jax.Array,
    targets: jax.Array,
    mask: jax.Array | None = None,
    warm_start: jax.Array | None = None,
    iterations: int = DEFAULT_ITERATIONS,
    pivots: int = DEFAULT_PIVOTS,
) -> SolveResult:
    """L1 fits on device: IRLS with an epsilon anneal, then simplex pivots; float32, jit-compatible.

    No value checks happen here (solve_coefficients does them for concrete arrays).

    Args:
      basis: (datasets, m, k, d_a) basis outputs; targets: (datasets, m, d_a) actions.
      mask: optional (datasets, m) bool, True for valid samples.
      warm_start: optional (datasets, k) coefficients to start from, e.g. the previous table.
      iterations: reweighting iterations (static).
      pivots: most simplex pivots after them (static; the loop stops once every dataset is optimal); 0
        skips the pivots.
    Returns:
      SolveResult of float32 jax arrays; coefficients (datasets, k); iterations counts reweighting
      iterations plus pivots taken.
    """
    if iterations < 1 or pivots < 0:
        raise InvalidInputError(f"need iterations >= 1 and pivots >= 0; got {iterations} and {pivots}")
    if mask is None:
        mask = jnp.ones(basis.shape[:2], bool)
    return _irls(
        jnp.asarray(basis),
        jnp.asarray(targets),
        jnp.asarray(mask) != 0,
        None if warm_start is None else jnp.asarray(warm_start),
        iterations,
        pivots,
    )
