"""Adapting to a lab: which samples a fit sees (demonstrations or random samples) and how alpha is fitted.

A calibration set is named by what it holds: "one_shot" (one whole demonstration episode of one task),
"demos<N>" (N demonstrations of one task), "samples<N>" (N random training samples of every task). A fit is
one of FITS:
  lad:        alpha = argmin sum |y - G a| (the paper's fit);
  lad_prior:  + prior_weight * ||alpha - mean of the training table||_1 (still an LP, k extra rows);
  lad_span:   alpha restricted to the affine span of the training table's rows;
  lad_span_prior: both: alpha in the span, pulled towards the table's mean (the span's centre) with
              prior_weight, so that span directions one demonstration does not determine stay at the centre;
  lstsq:      ridge least squares (the ablation against LAD).
"""

from __future__ import annotations

import dataclasses
import zlib
from typing import Any

import numpy as np

from mosvla_jax.data.samples import calibration_picks
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.skills import affine_span, combine, solve_coefficients

FITS = ("lad", "lad_prior", "lad_span", "lad_span_prior", "lstsq")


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


def fit_alpha(
    basis: np.ndarray,
    targets: np.ndarray,
    mask: np.ndarray,
    fit: str,
    table: np.ndarray,
    prior_weight: float,
    solver: str,
) -> tuple[np.ndarray, float]:
    """Fit one lab's coefficients.

    Args:
      basis: (n, k, d_a) basis outputs on the calibration samples; targets: (n, d_a); mask: (n,) bool.
      fit: one of FITS; table: (D, k) the run's training coefficient table (the prior's mean and the span);
      prior_weight: the pull of "lad_prior"; solver: the LAD solver ("highs", "cvxpy", "irls").
    Returns:
      alpha (k,) float32 and the fit's relative residual sum|y - G alpha| / sum|y| on the samples (high when
      the demonstration does not lie in the learned span).
    """
    if fit not in FITS:
        raise InvalidInputError(f"unknown fit {fit!r}; choose one of {FITS}")
    args: dict[str, Any] = dict(solver="lstsq" if fit == "lstsq" else solver)
    if fit in ("lad_prior", "lad_span_prior"):
        args.update(prior=table.mean(axis=0), prior_weight=float(prior_weight))
    if fit in ("lad_span", "lad_span_prior"):
        args.update(span=affine_span(table))
    if args["solver"] in JITTED_SOLVERS:  # masked padding rows to a power of two: a few shapes, a few compiles
        basis, targets, mask = _pad_rows(basis, targets, mask)
    result = solve_coefficients(basis[None], targets[None], mask[None], **args)
    return np.asarray(result.coefficients[0], np.float32), float(result.relative_residual[0])


def unexplained_share(basis: np.ndarray, targets: np.ndarray, mask: np.ndarray, alpha: np.ndarray) -> float:
    """The span diagnostic of one fit: the share of the samples' spread that alpha leaves unexplained.

    sum |y - sum_i alpha_i g_i| / sum |y - median(y)| over the valid samples, the median taken per action
    dimension: 0 for an exact fit, 1 for a fit no better than the best constant action (an L1 analogue of
    1 - R^2). Unlike the solver's relative residual (divided by sum |y|), it does not depend on where a lab's
    actions sit (an inverted gripper reports 1 where another lab reports 0) or on its gain.

    Args:
      basis: (n, k, d_a); targets: (n, d_a); mask: (n,) bool; alpha: (k,).
    Returns:
      The share (a float >= 0; above 1 when a constant would fit better); 0 when the valid targets are constant
      and fitted exactly, inf when they are constant and not.
    """
    rows = np.asarray(mask, bool)
    y = np.asarray(targets, np.float64)[rows]
    error = np.abs(y - combine(np.asarray(alpha, np.float64), np.asarray(basis, np.float64)[rows]))
    spread = np.abs(y - np.median(y, axis=0)).sum()
    if spread == 0:
        return 0.0 if error.sum() == 0 else float("inf")
    return float(error.sum() / spread)


JITTED_SOLVERS = ("lstsq", "irls")  # compiled per input shape; every demonstration has its own length


def _pad_rows(basis: np.ndarray, targets: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pad (n, k, d_a), (n, d_a), (n,) with masked rows up to the next power of two (at least 16)."""
    n = len(mask)
    padded = max(16, 1 << max(n - 1, 0).bit_length())
    extra = padded - n
    return (
        np.concatenate([basis, np.zeros((extra, *basis.shape[1:]), basis.dtype)]),
        np.concatenate([targets, np.zeros((extra, *targets.shape[1:]), targets.dtype)]),
        np.concatenate([np.asarray(mask, bool), np.zeros(extra, bool)]),
    )
