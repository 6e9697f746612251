"""Closed-loop evaluation in the tabletop world (the paper's Table 1): policies act, the lab's robot executes.

A policy sees the rendered images and instructions of a batch of episodes and returns one action per episode in
the lab's reporting convention; `execute_reported_action` turns it back into the canonical action the robot
performs. All episodes of one (lab, task) are stepped in lockstep with one policy call per step, so a neural
policy runs batched. Results are written as a CSV, a markdown table and filmstrips of example episodes.
"""

from __future__ import annotations

import csv
import dataclasses
import zlib
from collections.abc import Callable
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from ml_collections import ConfigDict
from tqdm import tqdm

from mosvla_jax.data.world.scene import (
    ACTION_DIM,
    TASKS,
    View,
    WorldState,
    corrective_expert_action,
    execute_reported_action,
    render,
    report_action,
    sample_view,
    sample_world,
    task_name,  # noqa: F401  (re-exported: the task column of closed-loop rows)
    task_success,
)

# policy(images (B, S, S, 3) uint8, instructions (B,), worlds (B,)) -> actions (B, 7) in the lab's convention
Policy = Callable[[np.ndarray, list[str], list[WorldState]], np.ndarray]


def expert_policy(lab: ConfigDict, rng: np.random.Generator) -> Policy:
    """The scripted expert as a policy: `corrective_expert_action` per world, reported in the lab's convention
    with the lab's action noise drawn from `rng` (the expert's imperfection stays in the loop, as in the data).

    The expert is the only policy that reads the `worlds` argument; learned policies use images and instructions.
    """

    def policy(images: np.ndarray, instructions: list[str], worlds: list[WorldState]) -> np.ndarray:
        return np.stack([report_action(corrective_expert_action(w)[0], lab, rng) for w in worlds])

    return policy


@dataclasses.dataclass
class Rollouts:
    """Closed-loop episodes of one (lab, task).

    success: (E,) bool; steps_to_success: (E,) int, the number of actions until success (0 if it held at the
    start, -1 if never); frames: (E, max_steps + 1, S, S, 3) uint8 observations, each episode padded with its
    last frame, or None when not recorded; instructions: (E,) str.
    """

    success: np.ndarray
    steps_to_success: np.ndarray
    frames: np.ndarray | None
    instructions: list[str]

    def episode(self, index: int) -> tuple[np.ndarray, bool]:
        """Episode `index` for `filmstrip`: its frames (T, S, S, 3) up to its end, without padding, and success."""
        if self.frames is None:
            raise ValueError("frames were not recorded (run with record=True)")
        end = self.steps_to_success[index] if self.success[index] else self.frames.shape[1] - 1
        return self.frames[index, : end + 1], bool(self.success[index])


def sample_scenes(
    lab: ConfigDict, generator: ConfigDict, task: int, episodes: int, seed: int, lab_name: str = ""
) -> tuple[list[WorldState], list[View]]:
    """The evaluation scenes of one (lab, task): `episodes` worlds with the task fixed and their views.

    Seeded by (seed, crc32 of `lab_name` or else of the task text, task), independent of the dataset's seeds.
    """
    key = zlib.crc32((lab_name or TASKS[task]).encode())
    rng = np.random.default_rng([seed, key, task, 7])
    worlds, views = [], []
    for _ in range(episodes):
        worlds.append(sample_world(rng, task=task))
        views.append(sample_view(rng, lab, generator))
    return worlds, views


def rollout_lockstep(
    policy: Policy,
    worlds: list[WorldState],
    views: list[View],
    lab: ConfigDict,
    image_size: int,
    max_steps: int,
    record: bool = False,
    progress: bool = False,
) -> Rollouts:
    """Run `policy` on the given scenes (modified in place), one batched policy call per step over the episodes
    still running. An episode ends at its first state where `task_success` holds (checked at the start and after
    every executed action) or after `max_steps` actions. Returns the Rollouts (frames only if `record`)."""
    count = len(worlds)
    current = np.stack([render(w, image_size, v) for w, v in zip(worlds, views, strict=True)])
    frames = [[image.copy()] for image in current] if record else None  # current is overwritten
    success = np.array([task_success(w) for w in worlds])
    steps = np.where(success, 0, -1)
    running = [e for e in range(count) if not success[e]]
    bar = tqdm(total=max_steps, desc="closed loop", unit="step", disable=not progress)
    for t in range(1, max_steps + 1):
        if not running:
            break
        actions = np.asarray(
            policy(current[running], [worlds[e].instruction for e in running], [worlds[e] for e in running]), np.float64
        )
        if actions.shape != (len(running), ACTION_DIM):
            raise ValueError(f"policy returned shape {actions.shape}, expected {(len(running), ACTION_DIM)}")
        for action, e in zip(actions, running, strict=True):
            execute_reported_action(worlds[e], action, lab)
            if task_success(worlds[e]):
                success[e], steps[e] = True, t
            current[e] = render(worlds[e], image_size, views[e])
            if frames is not None:
                frames[e].append(current[e].copy())
        running = [e for e in running if not success[e]]
        bar.update(1)
    bar.close()
    stacked = None
    if frames is not None:
        stacked = np.stack([np.stack(f + [f[-1]] * (max_steps + 1 - len(f))) for f in frames])
    return Rollouts(
        success=success, steps_to_success=steps, frames=stacked, instructions=[w.instruction for w in worlds]
    )


def run_episodes(
    policy: Policy,
    lab: ConfigDict,
    generator: ConfigDict,
    image_size: int,
    task: int,
    episodes: int,
    seed: int,
    max_steps: int,
    record: bool = False,
    lab_name: str = "",
    progress: bool = False,
) -> Rollouts:
    """Closed-loop evaluation of `policy` on `episodes` fresh scenes of `task` (index into TASKS) in `lab`.

    Scenes come from `sample_scenes(lab, generator, task, episodes, seed, lab_name)` (pass the lab's name so labs
    get different scenes); episodes run as in `rollout_lockstep` at `image_size` px. Returns the Rollouts.
    """
    worlds, views = sample_scenes(lab, generator, task, episodes, seed, lab_name)
    return rollout_lockstep(policy, worlds, views, lab, image_size, max_steps, record, progress)


@dataclasses.dataclass
class ClosedLoopRow:
    """One success rate: a dataset (lab), a task (template text, e.g. "pick up"), a method and calibration."""

    dataset: str
    held_out: bool
    task: str
    method: str
    calibration: str
    episodes: int
    success_rate: float


CLOSED_LOOP_COLUMNS = ("dataset", "held_out", "task", "method", "calibration", "episodes", "success_rate")


def write_closed_loop_csv(rows: list[ClosedLoopRow], path: Path) -> None:
    """A CSV with the columns `dataset,held_out,task,method,calibration,episodes,success_rate`, one line per row."""
    with Path(path).open("w", newline="") as handle:
        writer: csv.DictWriter[str] = csv.DictWriter(handle, fieldnames=CLOSED_LOOP_COLUMNS)
        writer.writeheader()
        for row in rows:
            record = dataclasses.asdict(row)
            record["held_out"] = str(row.held_out).lower()
            record["success_rate"] = f"{row.success_rate:.4f}"
            writer.writerow(record)


def variant_label(method: str, calibration: str) -> str:
    """The column label of a method variant in the tables: "method (calibration)", or the method alone for
    calibration "none"."""
    return method if calibration == "none" else f"{method} ({calibration})"


def _variant(row: ClosedLoopRow) -> str:
    return variant_label(row.method, row.calibration)


def closed_loop_markdown(rows: list[ClosedLoopRow]) -> str:
    """A markdown table of success rates in %: one line per (dataset, task), one column per method variant
    ("method (calibration)", or the method alone for calibration "none"), then the means over training and over
    held-out labs per task."""
    variants = list(dict.fromkeys(_variant(r) for r in rows))
    tasks = list(dict.fromkeys(r.task for r in rows))
    datasets = list(dict.fromkeys(r.dataset for r in sorted(rows, key=lambda r: (r.held_out, r.dataset))))
    value = {(r.dataset, r.task, _variant(r)): 100.0 * r.success_rate for r in rows}
    held = {r.dataset: r.held_out for r in rows}
    lines = ["| dataset | held out | task | " + " | ".join(variants) + " |", "|---|---|---|" + "---|" * len(variants)]
    for name in datasets:
        for task in tasks:
            cells = [f"{value[(name, task, v)]:.0f}%" if (name, task, v) in value else "" for v in variants]
            if any(cells):
                lines.append(f"| {name} | {'yes' if held[name] else 'no'} | {task} | " + " | ".join(cells) + " |")
    for label, keep in (("mean (training labs)", False), ("mean (held-out labs)", True)):
        for task in tasks:
            cells = []
            for v in variants:
                vals = [value[(n, task, v)] for n in datasets if held[n] == keep and (n, task, v) in value]
                cells.append(f"{np.mean(vals):.0f}%" if vals else "")
            if any(cells):
                lines.append(f"| **{label}** | | {task} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def filmstrip(strips: dict[str, tuple[np.ndarray, bool]], path: Path, title: str, frames: int = 8) -> None:
    """A PNG with one row per method: `frames` evenly spaced frames of its episode, labelled with the method and
    success or failure. `strips` maps method -> (episode frames (T, S, S, 3) uint8, success). The image is
    (160 * rows + 60) x (160 * frames + 160) pixels (height x width); frames are upscaled nearest-neighbour."""
    dpi, panel = 80, 2.0  # 160 px per frame
    fig, axes = plt.subplots(
        len(strips), frames, squeeze=False, dpi=dpi, figsize=(panel * frames + panel, panel * len(strips) + 0.75)
    )
    fig.subplots_adjust(
        left=panel / (panel * frames + panel),
        right=1.0,
        bottom=0.0,
        top=1.0 - 0.75 / (panel * len(strips) + 0.75),
        wspace=0.05,
        hspace=0.05,
    )
    for row, (method, (episode, ok)) in enumerate(strips.items()):
        scale = max(1, 128 // episode.shape[1])
        for col, index in enumerate(np.linspace(0, len(episode) - 1, frames).round().astype(int)):
            ax = axes[row, col]
            ax.imshow(episode[index].repeat(scale, axis=0).repeat(scale, axis=1), interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.text(0.03, 0.97, f"t={index}", transform=ax.transAxes, fontsize=7, color="white", va="top")
        axes[row, 0].set_ylabel(
            f"{method}\n{'success' if ok else 'failure'}", fontsize=9, color="tab:green" if ok else "tab:red"
        )
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
