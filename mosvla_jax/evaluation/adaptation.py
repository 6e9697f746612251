"""Adapting to a lab in the evaluation: which samples a fit sees (demonstrations or random samples).

A calibration set is named by what it holds: "one_shot" (one whole demonstration episode of one task),
"demos<N>" (N demonstrations of one task), "samples<N>" (N random training samples of every task). How a set
is fitted: mosvla_jax/skills/fits.py.
"""

from __future__ import annotations

import dataclasses
import zlib

import numpy as np

from mosvla_jax.data.samples import calibration_picks
from mosvla_jax.errors import InvalidInputError


@dataclasses.dataclass(frozen=True)
class CalibrationSet:
    """What one fit sees: `demos` whole episodes of one task, or `samples` random training samples (one is 0)."""

    demos: int = 0
    samples: int = 0

    @property
    def name(self) -> str:
        """ "one_shot", "demos<N>" or "samples<N>" (the calibration column of results.csv)."""
        if self.demos:
            return "one_shot" if self.demos == 1 else f"demos{self.demos}"
        return f"samples{self.samples}"


def calibration_sets(demo_counts: tuple[int, ...], sample_counts: tuple[int, ...]) -> list[CalibrationSet]:
    """The calibration sets of `config.eval.demo_counts` and `config.eval.sample_counts`, in that order."""
    if any(int(n) < 1 for n in (*demo_counts, *sample_counts)):
        raise InvalidInputError(
            f"eval.demo_counts and eval.sample_counts must be positive, got {demo_counts} and {sample_counts}"
        )
    return [CalibrationSet(demos=int(n)) for n in demo_counts] + [CalibrationSet(samples=int(n)) for n in sample_counts]


def draw_count(calibration: CalibrationSet, eval_config) -> int:
    """How many draws of `calibration` eval.py fits: `eval.draws` for a demonstration set, `eval.sample_draws`
    for a sample set (`eval_config` is a run's config.eval)."""
    return int(eval_config.draws if calibration.demos else eval_config.sample_draws)


def episode_tasks(episode_ids: np.ndarray, frame_tasks: list[str]) -> list[str]:
    """The task of each episode (E,) from the task of each frame (N,) and the frames' episode ids (N,)."""
    first = np.unique(episode_ids, return_index=True)[1]
    return [frame_tasks[i] for i in first]


def draw_calibration(
    name: str,
    episode_ids: np.ndarray,
    tasks: list[str],
    calibration: CalibrationSet,
    draw: int,
    seed: int,
    min_steps: int = 1,
) -> tuple[np.ndarray, np.ndarray, str | None]:
    """Draw `draw` (0, 1, ...) of one calibration set from a dataset's training split.

    Args:
      name: dataset name (part of the seed); episode_ids: (N,) episode of each training frame, in file order;
      tasks: (E,) the task of each episode; min_steps: demonstrations are episodes of at least this many steps
        (all episodes of the task when none is that long).
    Returns:
      indices (n,) into the training frames, mask (n,) bool (False marks padding of a split smaller than the
      sample count) and the demonstrated task (None for sample sets). Demonstration draws cycle through the
      dataset's tasks (draw d shows task d mod #tasks), so every task is demonstrated.
    """
    if calibration.samples:
        indices, mask = calibration_picks(name, len(episode_ids), calibration.samples, seed + 1000 * draw)
        return indices, mask, None
    names = sorted(set(tasks))
    task = names[draw % len(names)]
    lengths = np.bincount(episode_ids, minlength=len(tasks))
    of_task = np.flatnonzero(np.asarray(tasks) == task)
    candidates = of_task[lengths[of_task] >= min_steps]
    if len(candidates) == 0:
        candidates = of_task
    rng = np.random.default_rng([seed, zlib.crc32(name.encode()), draw, calibration.demos])
    episodes = rng.choice(candidates, size=min(calibration.demos, len(candidates)), replace=False)
    indices = np.flatnonzero(np.isin(episode_ids, episodes))
    return indices, np.ones(len(indices), bool), task
