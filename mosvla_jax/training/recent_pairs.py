"""The "recent" calibration samples: the (basis output, action) pairs that the training steps' own forwards
computed, kept per dataset, so that a recalibration needs no forward pass of its own.

Each dataset keeps its latest `capacity` pairs in a ring, with the step that computed each. A fit at step t reads
the pairs computed at steps t - max_age .. t - 1: the basis they hold was at most `max_age` updates older than
the parameters being calibrated. The pairs are part of every checkpoint (`state` / `load`), so that a resumed run
fits on the very samples the uninterrupted one would have.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np

from mosvla_jax.training.calibration import Rows
from mosvla_jax.training.distributed import local_rows

STATE_KEYS = ("recent_basis", "recent_actions", "recent_steps", "recent_written")


class RecentPairs:
    """Per dataset, a ring of its latest `capacity` (basis (k, d_a), action (d_a,)) pairs and their steps.

    `add` takes a train step's outputs as device arrays and reads nothing (no sync with the device); they are
    copied into the rings by the next `rows`, `count` or `state`, or once `flush_after` steps are waiting.
    """

    def __init__(
        self,
        num_datasets: int,
        capacity: int,
        num_basis: int,
        action_dim: int,
        max_age: int,
        flush_after: int = 64,
    ):
        self.capacity, self.max_age, self.flush_after = int(capacity), int(max_age), int(flush_after)
        self.basis = np.zeros((num_datasets, capacity, num_basis, action_dim), np.float32)
        self.actions = np.zeros((num_datasets, capacity, action_dim), np.float32)
        self.steps = np.full((num_datasets, capacity), -1, np.int64)  # -1: an empty slot
        self.written = np.zeros(num_datasets, np.int64)  # pairs ever written per dataset; the next slot: % capacity
        self.pending: list[tuple[int, Any, Any, Any]] = []

    def add(self, step: int, basis: Any, actions: Any, dataset_id: Any) -> None:
        """Keep train step `step`'s global batch, replicated on every process: basis outputs (B, k, d_a), actions
        (B, d_a), dataset ids (B,)."""
        self.pending.append((step, basis, actions, dataset_id))
        if len(self.pending) >= self.flush_after:
            self.flush()

    def flush(self) -> None:
        """Copy the waiting steps into the rings, in step order. Rows whose basis is not finite (a skipped step
        diverged) are dropped; a dataset with more rows in one step than `capacity` keeps the last ones."""
        for step, basis, actions, dataset_id in self.pending:
            basis, actions, ids = _host(basis), _host(actions), _host(dataset_id)
            finite = np.isfinite(basis).all(axis=(1, 2))
            for d in np.unique(ids[finite]):
                rows = np.flatnonzero((ids == d) & finite)[-self.capacity :]
                slots = (self.written[d] + np.arange(len(rows))) % self.capacity
                self.basis[d, slots], self.actions[d, slots], self.steps[d, slots] = basis[rows], actions[rows], step
                self.written[d] += len(rows)
        self.pending = []

    def fresh(self, step: int, d: int | None = None) -> np.ndarray:
        """(D, capacity) bool, or dataset d's row (capacity,): the slots holding a pair young enough for a fit
        at `step`."""
        self.flush()
        steps = self.steps if d is None else self.steps[d]
        return (steps >= 0) & (steps >= step - self.max_age) & (steps < step)

    def count(self, step: int) -> np.ndarray:
        """(D,) the number of pairs per dataset a fit at `step` would use."""
        return self.fresh(step).sum(axis=1)

    def rows(self, d: int, step: int) -> Rows:
        """Dataset d's calibration rows for a fit at `step`: basis (capacity, k, d_a), targets (capacity, d_a),
        mask (capacity,) (False for empty or too old slots)."""
        return self.basis[d], self.actions[d], self.fresh(step, d)

    def state(self) -> dict[str, np.ndarray]:
        """Copies of the rings for a checkpoint (keys STATE_KEYS): an asynchronous save may still be reading
        them while the next steps write into the rings."""
        self.flush()
        arrays = (self.basis, self.actions, self.steps, self.written)
        return {key: array.copy() for key, array in zip(STATE_KEYS, arrays, strict=True)}

    def load(self, state: dict[str, np.ndarray]) -> bool:
        """Restore the rings from a checkpoint's `state()`; returns False (and keeps them empty) when the
        checkpoint holds none or rings of another shape (a run that used another calibration scheme)."""
        if not all(key in state for key in STATE_KEYS):
            return False
        arrays = [np.asarray(state[key]) for key in STATE_KEYS]
        if arrays[0].shape != self.basis.shape or arrays[3].shape != self.written.shape:
            return False
        self.basis, self.actions = arrays[0].astype(np.float32), arrays[1].astype(np.float32)
        self.steps, self.written = arrays[2].astype(np.int64), arrays[3].astype(np.int64)
        self.pending = []
        return True


def _host(value: Any) -> np.ndarray:
    """A replicated jax.Array (or a host array) as numpy, also where other processes hold copies of it."""
    return local_rows(value) if isinstance(value, jax.Array) else np.asarray(value)
