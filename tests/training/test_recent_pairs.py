"""The "recent" calibration samples: each dataset's ring of the training forwards' (basis, action) pairs."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mosvla_jax.training.recent_pairs import STATE_KEYS, RecentPairs

K, D_A = 3, 2


def _batch(rng: np.random.Generator, size: int, datasets: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A batch of `size` rows: basis (size, K, D_A), actions (size, D_A) all distinct, ids (size,)."""
    return (
        rng.normal(size=(size, K, D_A)).astype(np.float32),
        rng.normal(size=(size, D_A)).astype(np.float32),
        rng.integers(0, datasets, size),
    )


@settings(max_examples=40, deadline=None)
@given(
    datasets=st.integers(1, 4),
    capacity=st.integers(1, 12),
    max_age=st.integers(1, 6),
    steps=st.integers(1, 12),
    batch=st.integers(1, 10),
    flush_after=st.integers(1, 5),
    seed=st.integers(0, 1000),
)
def test_a_fit_reads_the_latest_young_pairs_of_each_dataset(
    datasets, capacity, max_age, steps, batch, flush_after, seed
):
    """Against a reference that keeps every pair: a fit at step t sees, per dataset, exactly those of its last
    `capacity` pairs (in the order the steps wrote them) that steps t - max_age .. t - 1 computed."""
    rng = np.random.default_rng(seed)
    pairs = RecentPairs(datasets, capacity, K, D_A, max_age, flush_after=flush_after)
    history: list[list[tuple[int, np.ndarray, np.ndarray]]] = [[] for _ in range(datasets)]
    for step in range(steps):
        basis, actions, ids = _batch(rng, batch, datasets)
        pairs.add(step, basis, actions, ids)
        for row, d in enumerate(ids):
            history[d].append((step, basis[row], actions[row]))
    t = steps  # the fit before the next train step
    for d in range(datasets):
        kept = [(s, g, y) for s, g, y in history[d][-capacity:] if s >= t - max_age]
        g_d, y_d, mask = pairs.rows(d, t)
        assert mask.sum() == len(kept) == pairs.count(t)[d]
        got = {tuple(y) for y in y_d[mask]}
        assert got == {tuple(y) for _, _, y in kept}
        for g, y in zip(g_d[mask], y_d[mask], strict=True):  # each action sits beside its own basis output
            assert any(np.array_equal(g, g_ref) and np.array_equal(y, y_ref) for _, g_ref, y_ref in kept)


def test_pairs_of_a_step_after_the_fit_or_too_old_are_not_read():
    pairs = RecentPairs(1, 8, K, D_A, max_age=2)
    rng = np.random.default_rng(0)
    for step in (3, 5, 6):
        basis, actions, _ = _batch(rng, 1, 1)
        pairs.add(step, basis, actions, np.zeros(1, int))
    assert pairs.count(6).tolist() == [1]  # step 5 (age 1); 3 is too old, 6 is the fit's own step
    assert pairs.count(7).tolist() == [2]  # steps 5 and 6
    assert pairs.count(4).tolist() == [1]  # step 3 only


def test_rows_with_a_non_finite_basis_are_dropped():
    pairs = RecentPairs(2, 8, K, D_A, max_age=4)
    basis, actions, _ = _batch(np.random.default_rng(1), 4, 2)
    basis[1, 0, 0] = np.nan
    basis[2, 1, 1] = np.inf
    pairs.add(0, basis, actions, np.array([0, 0, 1, 1]))
    assert pairs.count(1).tolist() == [1, 1]
    assert np.isfinite(pairs.basis[pairs.fresh(1)]).all()


def test_state_round_trips_and_a_foreign_state_is_refused():
    rng = np.random.default_rng(2)
    pairs = RecentPairs(3, 5, K, D_A, max_age=3)
    for step in range(4):
        pairs.add(step, *_batch(rng, 6, 3))
    state = pairs.state()
    assert set(state) == set(STATE_KEYS)
    copy = RecentPairs(3, 5, K, D_A, max_age=3)
    assert copy.load(state)
    for d in range(3):
        for ours, theirs in zip(pairs.rows(d, 4), copy.rows(d, 4), strict=True):
            np.testing.assert_array_equal(ours, theirs)
    assert not RecentPairs(3, 5, K, D_A, max_age=3).load({})  # a checkpoint of the buffer scheme
    other = RecentPairs(3, 7, K, D_A, max_age=3)  # another buffer_size
    assert not other.load(state)
    assert other.count(4).tolist() == [0, 0, 0]
