"""Finishing an approximate L1 fit exactly: simplex pivots between vertices of the L1 objective (pure jax).

An optimum of min_a sum_j |y_j - g_j.a| sits at a vertex: k linearly independent rows B with zero residual.
Starting from the vertex through the k smallest residuals of an approximate solution, each pivot
  1. prices the vertex: z solves G_B^T z = -sum_{j not in B} sign(r_j) g_j. If every |z_i| <= 1 the vertex
     is optimal (z is the dual certificate); otherwise releasing row i with the largest |z_i| is an edge
     along which the objective falls with slope 1 - |z_i|;
  2. walks that edge to its best vertex: along it residual j crosses zero at s_j = r_j / q_j and each
     crossing raises the slope by 2|q_j|, so the walk stops at the first crossing where the slope turns
     non-negative (a weighted median), and the row met there enters B.
Near an optimum only rows with small residuals can enter, so the pivots run on a working set of the
smallest residuals; the other rows keep their signs and enter as one fixed linear term. A rank-deficient
basis (duplicate or zero columns, fewer rows than unknowns) has no vertex; there each null direction v of
G gets a pseudo-row |v.a| (target 0), which pins the coefficients along v without changing the fit. A final
evaluation on the real rows keeps the result only if it beats the starting point.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

WORKING_ROWS_PER_UNKNOWN = 8  # working set = this many rows per unknown (all rows if fewer)
NULL_TOL = 1e-5  # eigenvalue of the unit-diagonal Gram below which a direction counts as null
OPTIMALITY_TOL = 1e-4  # a vertex counts as optimal when every |z_i| <= 1 + OPTIMALITY_TOL
PROGRESS_TOL = 1e-6  # a pivot may raise the float32 objective by at most this relative round-off
RATIO_CANDIDATES = 8  # crossings examined per edge (a longer walk takes several pivots)

_HIGHEST = jax.lax.Precision.HIGHEST


def _null_rows(gram: jax.Array, rows: int) -> jax.Array:
    """(k, k) pseudo-rows, one per null direction of the Gram G^T G (k, k) of `rows` rows, zero elsewhere."""
    diag = jnp.diagonal(gram)
    scale = jnp.sqrt(jnp.where(diag > 0, diag, 1.0))
    values, vectors = jnp.linalg.eigh(gram / scale[:, None] / scale[None, :])
    null = values <= NULL_TOL * jnp.maximum(jnp.max(values), 1e-30)
    # A null direction v of the unit-diagonal Gram is the coefficient direction v / scale, pinned by the
    # constraint (v * scale).a = 0; its row is sized like an average row so that it pivots like one.
    pins = vectors.T * scale[None, :]
    pins = pins / jnp.linalg.norm(pins, axis=1, keepdims=True) * jnp.sqrt(jnp.trace(gram) / rows)
    return jnp.where(null[:, None], pins, 0.0)


def finish_at_vertex(
    G: jax.Array, y: jax.Array, a: jax.Array, gram: jax.Array, max_pivots: int
) -> tuple[jax.Array, jax.Array]:
    """Improve an approximate L1 solution of one dataset by at most `max_pivots` simplex pivots.

    Args:
      G: (n, k) basis matrix, zero rows where invalid; y: (n,) targets, 0 where invalid.
      a: (k,) approximate solution, e.g. from IRLS; gram: (k, k) G^T G.
      max_pivots: static upper bound on pivots (the loop ends earlier at an optimal vertex).
    Returns:
      (alpha (k,), pivots taken ()); alpha's objective is never above a's.
    """
    n, k = G.shape
    width = min(n, WORKING_ROWS_PER_UNKNOWN * k)
    r = y - jnp.einsum("nk,k->n", G, a, precision=_HIGHEST)
    f_start = jnp.sum(jnp.abs(r))
    live = jnp.any(G != 0, axis=1)
    _, rows = jax.lax.top_k(-jnp.where(live, jnp.abs(r), jnp.inf), width)
    pseudo = _null_rows(gram, n)
    Gw = jnp.concatenate([G[rows], pseudo])
    yw = jnp.concatenate([y[rows], jnp.zeros(k, y.dtype)])
    outside = jnp.ones(n, bool).at[rows].set(False)
    # The rows outside the working set contribute sum_j sign_j (y_j - g_j.a) = const + outer.a
    outer = -jnp.einsum("nk,n->k", G, jnp.where(outside, jnp.sign(r), 0.0), precision=_HIGHEST)

    rw = yw - jnp.einsum("wk,k->w", Gw, a, precision=_HIGHEST)
    # First vertex: every pseudo-row, then the smallest residuals.
    pseudo_live = jnp.any(pseudo != 0, axis=1)
    key = jnp.concatenate([jnp.where(live[rows], jnp.abs(rw[:width]), jnp.inf), jnp.where(pseudo_live, -1.0, jnp.inf)])
    _, B = jax.lax.top_k(-key, k)
    vertex = a + jnp.linalg.solve(Gw[B], rw[B][:, None])[:, 0]
    usable = jnp.all(jnp.isfinite(vertex)) & jnp.all(jnp.isfinite(key[B]))
    vertex = jnp.where(usable, vertex, a)
    rw = yw - jnp.einsum("wk,k->w", Gw, vertex, precision=_HIGHEST)
    size = width + k

    def pivot(state):
        a, rw, B, _, count = state
        in_B = jnp.zeros(size, bool).at[B].set(True)
        price = outer - jnp.einsum("wk,w->k", Gw, jnp.where(in_B, 0.0, jnp.sign(rw)), precision=_HIGHEST)
        lu = jax.scipy.linalg.lu_factor(Gw[B])
        z = jax.scipy.linalg.lu_solve(lu, price, trans=1)
        leave = jnp.argmax(jnp.abs(z))
        optimal = jnp.abs(z[leave]) <= 1 + OPTIMALITY_TOL
        direction = jax.scipy.linalg.lu_solve(lu, -jnp.sign(z[leave]) * jax.nn.one_hot(leave, k, dtype=G.dtype))
        q = jnp.einsum("wk,k->w", Gw, direction, precision=_HIGHEST)
        # Rows behind (crossing < 0) only grow and rows ahead shrink until they cross, so the slope at s = 0+
        # is sum_B |q| + sum_behind |q| - sum_ahead |q| + outer.direction, and each crossing adds 2|q_j|.
        speed = jnp.where(in_B, 0.0, jnp.abs(q))
        moving = speed > 0
        crossing = jnp.where(moving, rw / jnp.where(moving, q, 1.0), -1.0)
        ahead = moving & (crossing >= 0)
        slope = jnp.sum(jnp.where(ahead, -speed, jnp.abs(q))) + outer @ direction
        neg_crossing, order = jax.lax.top_k(jnp.where(ahead, -crossing, -jnp.inf), min(RATIO_CANDIDATES, size))
        present = jnp.isfinite(neg_crossing)
        slopes = slope + 2 * jnp.cumsum(jnp.where(present, speed[order], 0.0))
        stop = jnp.where(jnp.any(slopes >= 0), jnp.argmax(slopes >= 0), jnp.sum(present) - 1)
        enter = order[jnp.maximum(stop, 0)]
        s = crossing[enter]
        rw_new = rw - s * q
        change = jnp.sum(jnp.abs(rw_new)) - jnp.sum(jnp.abs(rw)) + s * (outer @ direction)
        scale = jnp.sum(jnp.abs(rw)) + jnp.abs(outer @ a) + 1e-30
        take = ~optimal & jnp.any(present) & jnp.isfinite(change) & (change <= PROGRESS_TOL * scale)
        return (
            jnp.where(take, a + s * direction, a),
            jnp.where(take, rw_new, rw),
            jnp.where(take, B.at[leave].set(enter), B),
            ~take,
            count + 1,
        )

    state = (vertex, rw, B.astype(jnp.int32), ~usable, jnp.zeros((), jnp.int32))
    a_end, _, _, _, count = jax.lax.while_loop(lambda s: ~s[3] & (s[4] < max_pivots), pivot, state)
    f_end = jnp.sum(jnp.abs(y - jnp.einsum("nk,k->n", G, a_end, precision=_HIGHEST)))
    return jnp.where(f_end < f_start, a_end, a), count
