"""Mean L1 action error per dataset, with coefficients fitted on training samples or on one demonstration."""

from __future__ import annotations

import dataclasses

import numpy as np

from mosvla_jax.data.buffers import calibration_indices, one_shot_indices
from mosvla_jax.data.frames import FrameSet
from mosvla_jax.evaluation.trained_run import TrainedRun
from mosvla_jax.skills import combine
from mosvla_jax.training.calibration import calibrate_table, evaluate_basis

CALIBRATIONS = ("samples", "one_shot")


@dataclasses.dataclass
class ResultRow:
    """One line of results.csv."""

    dataset: str
    held_out: bool
    method: str
    calibration: str
    num_calib: int
    l1: float


def fit_alpha(run: TrainedRun, frames: FrameSet, calibration: str, num_calib: int, seed: int
              ) -> tuple[np.ndarray, int]:
    """Adapt to one dataset: fit alpha (k,) on `num_calib` random training samples or one whole trajectory
    (of at least `eval.one_shot_min_steps` steps).

    Returns (alpha (k,), number of samples used).
    """
    if calibration == "samples":
        indices, mask = calibration_indices(frames, num_calib, seed)
    elif calibration == "one_shot":
        indices = one_shot_indices(frames, seed, run.config.eval.one_shot_min_steps)
        mask = np.ones(len(indices), bool)
    else:
        raise ValueError(f"unknown calibration {calibration!r}; choose one of {CALIBRATIONS}")
    table, _ = calibrate_table(run.basis, [frames], [(indices, mask)], solver=run.config.calibration.solver,
                               batch_size=run.config.eval.batch_size)
    return table[0], int(mask.sum())


def validation_l1(run: TrainedRun, frames: FrameSet, alpha: np.ndarray, max_samples: int, seed: int) -> float:
    """Mean |pi(s) - y| over val samples (at most `max_samples`, seeded subset) and action dimensions."""
    rng = np.random.default_rng([seed, 7])
    indices = np.arange(len(frames))
    if len(indices) > max_samples:
        indices = np.sort(rng.choice(len(frames), max_samples, replace=False))
    basis = evaluate_basis(run.basis, frames, indices, run.config.eval.batch_size)
    predictions = np.asarray(combine(alpha, basis))
    return float(np.mean(np.abs(predictions - frames.actions[indices])))


def evaluate_dataset(run: TrainedRun, name: str, held_out: bool, train: FrameSet, val: FrameSet,
                     calibration: str) -> ResultRow:
    """Score one run on one dataset. The baseline has no coefficients (alpha = [1]); MoS-VLA fits alpha first."""
    seed = run.config.seed + 1  # a different draw from the training buffers
    if run.method == "mos_vla":
        alpha, used = fit_alpha(run, train, calibration, run.config.eval.num_calib, seed)
        label = f"samples{run.config.eval.num_calib}" if calibration == "samples" else "one_shot"
    else:
        alpha, used, label = np.ones(run.coefficients.shape[1], np.float32), 0, "none"
    l1 = validation_l1(run, val, alpha, run.config.eval.max_val_samples, seed)
    return ResultRow(dataset=name, held_out=held_out, method=run.method, calibration=label, num_calib=used, l1=l1)
