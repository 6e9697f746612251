"""Small helpers of the training loop: the guard against diverging steps and the metrics of each log interval."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from mosvla_jax.errors import TrainingDivergedError


class DivergenceGuard:
    """Counts the steps the train step skipped (NaN/inf loss or gradient) and stops the run after
    `max_in_a_row` of them in a row (0: never; the skip flag is then not read, which would sync with the device).

    `on_stop(step)` runs before the error is raised and returns the text that says where the last good
    checkpoint is.
    """

    def __init__(self, max_in_a_row: int, on_stop: Callable[[int], str]):
        self.max_in_a_row, self.on_stop = int(max_in_a_row), on_stop
        self.in_a_row, self.total, self.observed = 0, 0, 0

    @property
    def every_step_bad(self) -> bool:
        """True when this process has run steps and the train step skipped every one of them (a run, e.g. one
        resumed from a damaged state, that has learned nothing must not save)."""
        return self.max_in_a_row > 0 and self.observed > 0 and self.in_a_row == self.observed

    def observe(self, metrics: dict, step: int) -> None:
        """Record the step's "skipped" flag; raises TrainingDivergedError after too many in a row."""
        if self.max_in_a_row <= 0:
            return
        skipped = bool(metrics["skipped"])
        self.observed += 1
        self.in_a_row = self.in_a_row + 1 if skipped else 0
        self.total += int(skipped)
        if self.in_a_row > self.max_in_a_row:
            where = self.on_stop(step)
            raise TrainingDivergedError(
                f"{self.in_a_row} steps in a row had a NaN/inf loss or gradient (at step {step}); stopped. "
                f"{where}; lower train.learning_rate or check the data, then rerun to resume"
            )


class IntervalMetrics:
    """The metrics of one log interval: the train step's metrics averaged over its steps, and its timings
    (step time without calibration, throughput, the run's calibration share so far)."""

    def __init__(self, batch_size: int, run_start: float):
        self.batch_size, self.run_start = batch_size, run_start
        self.history: list[dict] = []
        self.started, self.calibration = time.time(), 0.0
        self.calibration_total = 0.0

    def add_step(self, metrics: dict) -> None:
        """Keep one train step's metrics (device arrays; read only when the interval is summarised)."""
        self.history.append(metrics)

    def add_calibration(self, seconds: float) -> None:
        """Count `seconds` of calibration (left out of the step time)."""
        self.calibration += seconds
        self.calibration_total += seconds

    def summarise(self, skipped_total: int) -> dict[str, float]:
        """The interval's metrics, then start the next interval."""
        now = time.time()
        logged = {k: float(np.mean([float(m[k]) for m in self.history])) for k in self.history[0]}
        logged["step_seconds"] = (now - self.started - self.calibration) / len(self.history)
        logged["samples_per_second"] = self.batch_size / max(logged["step_seconds"], 1e-9)
        logged["calibration_share"] = self.calibration_total / max(now - self.run_start, 1e-9)
        logged["skipped_steps_total"] = float(skipped_total)
        self.history, self.started, self.calibration = [], time.time(), 0.0
        return logged
