"""Mean L1 action error per dataset, for every calibration set (demonstrations or samples) and fit.

The basis is evaluated once on a dataset's training frames (all of them held in memory, or streamed: only the
ones the calibration draws pick) and on its scored val frames; every fit after that is a small LP on those
outputs, so many draws cost little. A demonstration draw is scored on the val episodes of the task it
demonstrates (the whole val split for a real dataset); a sample draw on the whole val split.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from mosvla_jax.data.frame_set import FrameSet
from mosvla_jax.data.loading import load_frames, split_index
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


ANY_TASK = "any task"  # the one task of a dataset whose instructions are not the generated world's


def instruction_task(instruction: str) -> str:
    """The task a fit is scored on: the generated world's task of `instruction` (scene.task_family: "pick up the
    red block" -> "pick up"), or ANY_TASK for a real dataset's free-form instruction, whose demonstrations are
    then scored on the whole val split (the dataset is the setting adapted to)."""
    task = task_family(instruction)
    return ANY_TASK if task == instruction else task


def frame_tasks(frames: FrameSet) -> np.ndarray:
    """The task (`instruction_task`) of every frame, (N,) str."""
    return np.array([instruction_task(i) for i in frames.instructions])[frames.prompt_ids]


def scored_val_frames(num_val: int, max_val_samples: int, seed: int) -> np.ndarray:
    """Positions (V,) of the val frames scored: all `num_val`, or a seeded sorted subset of `max_val_samples`."""
    if num_val <= max_val_samples:
        return np.arange(num_val)
    rng = np.random.default_rng([seed + 1, 7])
    return np.sort(rng.choice(num_val, max_val_samples, replace=False))


def calibration_draw(
    run: MoSVLAPolicy,
    name: str,
    episode_ids: np.ndarray,
    tasks: list[str],
    calibration: CalibrationSet,
    draw: int,
) -> tuple[np.ndarray, np.ndarray, str | None]:
    """Draw `draw` of `calibration` for the run (adaptation.draw_calibration with the evaluation's seed,
    config.seed + 1, a different draw from the training buffers): indices (n,), mask (n,), task."""
    seed = run.config.seed + 1
    return draw_calibration(name, episode_ids, tasks, calibration, draw, seed, run.config.eval.one_shot_min_steps)


@dataclasses.dataclass
class LabBasis:
    """One dataset's basis outputs on the training frames its fits see and on its scored val frames.

    Held in memory, every training frame is forwarded; streamed (`stream`), only those the planned calibration
    draws pick, so memory is bounded by the picks and `eval.max_val_samples` whatever the dataset's size.
    """

    name: str
    train_episode_ids: np.ndarray  # (N_train,) episode of every training frame, in file order
    train_tasks: list[str]  # (E_train,) task of each training episode
    train_rows: np.ndarray  # (M,) sorted positions (among the N_train frames) of the frames forwarded
    train_basis: np.ndarray  # (M, k, d_a)
    train_actions: np.ndarray  # (M, d_a)
    val_basis: np.ndarray  # (V, k, d_a) on the scored val frames
    val_actions: np.ndarray  # (V, d_a)
    val_tasks: np.ndarray  # (V,) task of each scored val frame
    train_dropped: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))  # picked, skipped

    @classmethod
    def compute(cls, run: MoSVLAPolicy, train: FrameSet, val: FrameSet) -> LabBasis:
        """From both splits held in memory: the run's basis on every training frame and on the scored val
        frames (`scored_val_frames`), in batches of the policy's forward_batch (`eval.batch_size`)."""
        scored = scored_val_frames(len(val), run.config.eval.max_val_samples, run.config.seed)
        return cls(
            name=train.name,
            train_episode_ids=train.episode_ids,
            train_tasks=episode_tasks(train.episode_ids, list(frame_tasks(train))),
            train_rows=np.arange(len(train)),
            train_basis=run.frame_basis(train, np.arange(len(train))),
            train_actions=train.actions,
            val_basis=run.frame_basis(val, scored),
            val_actions=val.actions[scored],
            val_tasks=frame_tasks(val)[scored],
        )

    @classmethod
    def stream(cls, run: MoSVLAPolicy, name: str, plan: Sequence[tuple[CalibrationSet, int]]) -> LabBasis:
        """Read from the dataset's files: one pass over each split that decodes no image finds the episodes
        (and the val split's size), then one pass decodes just the training frames that the `plan`'s draws
        ((calibration set, number of draws) pairs) pick, and one the scored val frames. The picks are those
        `compute` makes on the same data, so both give the same rows."""
        config = run.config
        lengths, instructions = split_index(config, name, "train")
        episode_ids = np.repeat(np.arange(len(lengths), dtype=np.int32), lengths)
        tasks = [instruction_task(i) for i in instructions]
        picked = [
            calibration_draw(run, name, episode_ids, tasks, calibration, draw)[0]
            for calibration, draws in plan
            for draw in range(draws)
        ]
        wanted = np.unique(np.concatenate(picked)) if picked else np.zeros(0, np.int64)
        k, d_a = run.num_basis, run.action_dim
        train_rows, train_basis, train_actions = wanted, np.zeros((0, k, d_a), np.float32), np.zeros((0, d_a))
        if len(wanted):
            train = load_frames(config, name, "train", wanted, lengths=lengths)
            train_rows = train.frame_index if train.frame_index is not None else wanted
            train_basis, train_actions = run.frame_basis(train, np.arange(len(train))), train.actions
        val_lengths, _ = split_index(config, name, "val")
        scored = scored_val_frames(int(val_lengths.sum()), config.eval.max_val_samples, config.seed)
        val = load_frames(config, name, "val", scored, lengths=val_lengths)
        return cls(
            name=name,
            train_episode_ids=episode_ids,
            train_tasks=tasks,
            train_rows=np.asarray(train_rows, np.int64),
            train_basis=train_basis,
            train_actions=train_actions,
            val_basis=run.frame_basis(val, np.arange(len(val))),
            val_actions=val.actions,
            val_tasks=frame_tasks(val),
            train_dropped=np.setdiff1d(wanted, train_rows),
        )

    def training(self, indices: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Basis (n, k, d_a), actions (n, d_a) and mask (n,) of training-frame positions `indices` (n,); a frame
        that was not forwarded (dropped by on_bad_data="skip") is masked out. Raises ValueError for a frame
        outside the plan the lab was streamed for."""
        rows = np.minimum(np.searchsorted(self.train_rows, indices), max(len(self.train_rows) - 1, 0))
        present = (self.train_rows[rows] == indices) if len(self.train_rows) else np.zeros(len(indices), bool)
        unplanned = mask & ~present & ~np.isin(indices, self.train_dropped)
        if unplanned.any():
            raise ValueError(f"{self.name}: training frames {indices[unplanned][:5]} were not forwarded")
        return self.train_basis[rows], self.train_actions[rows], mask & present

    def val_l1(self, alpha: np.ndarray, task: str | None = None) -> float:
        """Mean |alpha . g(s) - y| over the scored val frames (of `task` only, when given) and action dims."""
        rows = np.flatnonzero(self.val_tasks == task) if task is not None else np.arange(len(self.val_actions))
        if len(rows) == 0:
            raise InvalidInputError(
                f"{self.name}: the val split has no episode of task {task!r}; generate more "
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
    alphas, tasks, l1s, residuals, unexplained, used = [], [], [], [], [], []
    for draw in range(draws):
        indices, mask, task = calibration_draw(run, lab.name, lab.train_episode_ids, lab.train_tasks, calibration, draw)
        basis, actions, mask = lab.training(indices, mask)
        alpha, residual = fit_alpha(
            basis,
            actions,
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
        unexplained.append(unexplained_share(basis, actions, mask, alpha))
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
