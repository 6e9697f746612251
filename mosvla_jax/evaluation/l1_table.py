"""Mean L1 action error per dataset, for every calibration set (demonstrations or samples) and fit.

The basis is evaluated once on every training and val frame of a dataset; every fit after that is a small LP
on those outputs, so many draws cost little. A demonstration draw is scored on the val episodes of the task it
demonstrates; a sample draw on the whole val split.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mosvla_jax.data.frame_set import FrameSet
from mosvla_jax.data.world.scene import task_family
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.evaluation.adaptation import CalibrationSet, draw_calibration, episode_tasks
from mosvla_jax.policy import MoSVLAPolicy
from mosvla_jax.skills import combine
from mosvla_jax.skills.fits import fit_alpha, unexplained_share


@dataclasses.dataclass
class ResultRow:
    """One line of results.csv: the median (and quartiles) of the val L1 over `draws` calibration draws."""

    dataset: str
    held_out: bool
    method: str
    calibration: str
    num_calib: int
    l1: float
    l1_q25: float = float("nan")
    l1_q75: float = float("nan")
    draws: int = 1
    fit: str = "none"
    relative_residual: float = float("nan")
    unexplained: float = float("nan")  # median over the draws of skills.fits.unexplained_share
    run: str = ""  # which evaluated run: its method, or "method:workdir" when several runs share a method


def frame_tasks(frames: FrameSet) -> np.ndarray:
    """The task (scene.task_family of its instruction) of every frame, (N,) str."""
    return np.array([task_family(i) for i in frames.instructions])[frames.prompt_ids]


@dataclasses.dataclass
class LabBasis:
    """One dataset's frames with the run's basis outputs on every training frame and on the scored val frames
    (all of them, or a seeded subset of `eval.max_val_samples`)."""

    train: FrameSet
    train_basis: np.ndarray  # (N_train, k, d_a)
    train_tasks: list[str]  # (E_train,) task of each training episode
    val_basis: np.ndarray  # (V, k, d_a) on the scored val frames
    val_actions: np.ndarray  # (V, d_a)
    val_tasks: np.ndarray  # (V,) task of each scored val frame

    @classmethod
    def compute(cls, run: MoSVLAPolicy, train: FrameSet, val: FrameSet) -> LabBasis:
        """Forward the run's basis over both splits (batches of the policy's forward_batch, `eval.batch_size`)."""
        scored = np.arange(len(val))
        if len(val) > run.config.eval.max_val_samples:
            rng = np.random.default_rng([run.config.seed + 1, 7])
            scored = np.sort(rng.choice(len(val), run.config.eval.max_val_samples, replace=False))
        return cls(
            train=train,
            train_basis=run.frame_basis(train, np.arange(len(train))),
            train_tasks=episode_tasks(train.episode_ids, list(frame_tasks(train))),
            val_basis=run.frame_basis(val, scored),
            val_actions=val.actions[scored],
            val_tasks=frame_tasks(val)[scored],
        )

    def val_l1(self, alpha: np.ndarray, task: str | None = None) -> float:
        """Mean |alpha . g(s) - y| over the scored val frames (of `task` only, when given) and action dims."""
        rows = np.flatnonzero(self.val_tasks == task) if task is not None else np.arange(len(self.val_actions))
        if len(rows) == 0:
            raise InvalidInputError(
                f"{self.train.name}: the val split has no episode of task {task!r}; generate more "
                "val episodes (config.data.generator.val_episodes)"
            )
        predictions = np.asarray(combine(alpha, self.val_basis[rows]))
        return float(np.mean(np.abs(predictions - self.val_actions[rows])))


@dataclasses.dataclass
class Adapted:
    """The coefficients of every draw of one calibration set: alphas (draws, k), tasks (draws,), l1s (draws,)."""

    calibration: CalibrationSet
    fit: str
    alphas: np.ndarray
    tasks: list[str | None]
    l1s: np.ndarray
    residuals: np.ndarray
    unexplained: np.ndarray
    num_calib: int


def adapt(run: MoSVLAPolicy, lab: LabBasis, calibration: CalibrationSet, fit: str, draws: int) -> Adapted:
    """Fit `draws` draws of one calibration set with `fit` and score each on the val split."""
    seed = run.config.seed + 1  # a different draw from the training buffers
    alphas, tasks, l1s, residuals, unexplained, used = [], [], [], [], [], []
    for draw in range(draws):
        indices, mask, task = draw_calibration(
            lab.train.name,
            lab.train.episode_ids,
            lab.train_tasks,
            calibration,
            draw,
            seed,
            run.config.eval.one_shot_min_steps,
        )
        alpha, residual = fit_alpha(
            lab.train_basis[indices],
            lab.train.actions[indices],
            mask,
            fit,
            run.coefficients,
            run.config.eval.prior_weight,
            run.config.calibration.solver,
        )
        alphas.append(alpha)
        tasks.append(task)
        l1s.append(lab.val_l1(alpha, task))
        residuals.append(residual)
        unexplained.append(unexplained_share(lab.train_basis[indices], lab.train.actions[indices], mask, alpha))
        used.append(int(mask.sum()))
    return Adapted(
        calibration,
        fit,
        np.stack(alphas),
        tasks,
        np.asarray(l1s),
        np.asarray(residuals),
        np.asarray(unexplained),
        int(np.median(used)),
    )


def result_row(name: str, held_out: bool, method: str, adapted: Adapted) -> ResultRow:
    """The results.csv line of one calibration set: median and quartiles over its draws."""
    q25, median, q75 = np.percentile(adapted.l1s, [25, 50, 75])
    return ResultRow(
        dataset=name,
        held_out=held_out,
        method=method,
        calibration=adapted.calibration.name,
        num_calib=adapted.num_calib,
        l1=float(median),
        l1_q25=float(q25),
        l1_q75=float(q75),
        draws=len(adapted.l1s),
        fit=adapted.fit,
        relative_residual=float(np.median(adapted.residuals)),
        unexplained=float(np.median(adapted.unexplained)),
    )


def baseline_row(run: MoSVLAPolicy, name: str, held_out: bool, lab: LabBasis) -> ResultRow:
    """The single-head baseline has no coefficients (alpha = [1]): one row, scored on the whole val split."""
    l1 = lab.val_l1(np.ones(run.coefficients.shape[1], np.float32))
    return ResultRow(
        dataset=name, held_out=held_out, method=run.method, calibration="none", num_calib=0, l1=l1, l1_q25=l1, l1_q75=l1
    )
