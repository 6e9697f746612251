"""Closed loop with trained runs: a run's basis and a lab's coefficients drive the lab's robot in the world.

Methods per (lab, task): the scripted expert, the baseline (no coefficients), MoS-VLA with one-shot
coefficients (one demonstration of that task; episode e uses demonstration draw e mod #draws of the task, and
eval.py gives every episode a draw of its own) and MoS-VLA with coefficients from the largest sample set. All
episodes of a lab (every task) run in lockstep, one batched forward per step.
"""

from __future__ import annotations

import numpy as np
from ml_collections import ConfigDict

from mosvla_jax.data.world.scene import TASKS, WorldState
from mosvla_jax.evaluation.closed_loop import (
    ClosedLoopRow,
    Policy,
    Rollouts,
    expert_policy,
    rollout_lockstep,
    sample_scenes,
    task_name,
)
from mosvla_jax.policy import MoSVLAPolicy


def model_policy(run: MoSVLAPolicy, alphas: dict[int, np.ndarray], batch: int) -> Policy:
    """A trained run as a closed-loop policy.

    Args:
      run: the trained policy; alphas: {id(world): alpha (k,)}, the coefficients each episode acts with (the
        lockstep rollout hands the policy the running episodes' worlds, whose identity names the episode);
        batch: forward batch (inputs are padded to it, so one shape compiles).
    Returns:
      policy(images (B, S, S, 3) uint8 at the data resolution, instructions (B,), worlds (B,)) -> (B, 7)
      actions in the lab's convention: alpha . g(s) (the lab's statistics are not known to the run, so a run
      trained on normalised actions acts in normalised units here, as its L1 rows are scored).
    """

    def policy(images: np.ndarray, instructions: list[str], worlds: list[WorldState]) -> np.ndarray:
        coefficients = np.stack([alphas[id(w)] for w in worlds])
        return run.act_with_coefficients(images, instructions, coefficients, pad_to=batch)

    return policy


def run_lab(
    lab_name: str,
    lab: ConfigDict,
    generator: ConfigDict,
    image_size: int,
    policies: dict[str, Policy],
    alphas: dict[str, tuple[dict[int, np.ndarray], list[np.ndarray]]],
    episodes: int,
    seed: int,
    max_steps: int,
    record: bool,
) -> dict[str, list[Rollouts]]:
    """Roll out every method on `episodes` fresh scenes of each task of one lab.

    Args:
      policies: {method label: policy}; alphas: for model policies (absent for the expert), {method label:
        (the lookup its model_policy reads, per task (episodes, k) coefficients of each episode)}; the
        lookup is filled with the scenes' worlds before the rollout.
    Returns:
      {method label: one Rollouts per task (TASKS order)}; the scenes are the same for every method.
    """
    out = {}
    for label, policy in policies.items():
        worlds, views = [], []  # drawn again for each method: a rollout moves its worlds
        for task in range(len(TASKS)):
            w, v = sample_scenes(lab, generator, task, episodes, seed, lab_name)
            worlds += w
            views += v
        if label in alphas:
            lookup, per_task = alphas[label]
            lookup.clear()
            lookup.update({id(world): alpha for world, alpha in zip(worlds, np.concatenate(per_task), strict=True)})
        rollouts = rollout_lockstep(policy, worlds, views, lab, image_size, max_steps, record=record)
        out[label] = [_select(rollouts, slice(t * episodes, (t + 1) * episodes)) for t in range(len(TASKS))]
    return out


def _select(rollouts: Rollouts, part: slice) -> Rollouts:
    frames = None if rollouts.frames is None else rollouts.frames[part]
    return Rollouts(rollouts.success[part], rollouts.steps_to_success[part], frames, rollouts.instructions[part])


def closed_loop_demo_draws(config: ConfigDict) -> int:
    """One-shot draws the closed loop fits: one per episode (eval.closed_loop_episodes per task). Draw d shows
    task d mod #tasks, so every task's episodes get draws of their own; the first eval.draws are the L1 table's."""
    return int(config.eval.closed_loop_episodes) * len(TASKS)


def episode_alphas(draws: np.ndarray, tasks: list, episodes: int) -> list[np.ndarray]:
    """The coefficients each closed-loop episode acts with: per task (TASKS order), (episodes, k) rows that cycle
    through the demonstration draws of that task. Takes draws (n, k) and their tasks (n,) (task names)."""
    per_task = []
    for task in range(len(TASKS)):
        mine = draws[[i for i, t in enumerate(tasks) if t == task_name(task)]]
        per_task.append(mine[np.arange(episodes) % len(mine)])
    return per_task


def closed_loop_for_lab(
    lab_name: str,
    held_out: bool,
    config: ConfigDict,
    mos: MoSVLAPolicy | None,
    baseline: MoSVLAPolicy | None,
    one_shot: tuple[np.ndarray, list],
    samples: tuple[str, np.ndarray] | None,
    record: bool,
) -> tuple[list[ClosedLoopRow], dict[str, list[Rollouts]]]:
    """Closed-loop success of every method on one lab.

    Args:
      config: the MoS-VLA (or baseline) run's config (data.generator, data.image_size, eval.closed_loop_*);
      one_shot: (alphas (draws, k), tasks (draws,)) of the lab's one-shot draws; samples: (calibration name,
        alpha (k,)) of the largest sample set, or None.
    Returns:
      ClosedLoopRows (one per method and task) and the rollouts by method label.
    """
    lab = config.data.datasets[lab_name]
    episodes, seed = int(config.eval.closed_loop_episodes), int(config.seed) + 2
    batch = episodes * len(TASKS)
    rng = np.random.default_rng([seed, 11])
    policies: dict[str, Policy] = {"expert": expert_policy(lab, rng)}
    alphas: dict[str, tuple[dict[int, np.ndarray], list[np.ndarray]]] = {}
    methods = {"expert": ("expert", "none")}

    def add(label: str, run: MoSVLAPolicy, per_task: list[np.ndarray], method: str, calibration: str) -> None:
        lookup: dict[int, np.ndarray] = {}  # run_lab fills it with each episode's coefficients
        policies[label] = model_policy(run, lookup, batch)
        alphas[label], methods[label] = (lookup, per_task), (method, calibration)

    if baseline is not None:
        ones = np.ones((episodes, baseline.coefficients.shape[1]), np.float32)
        add("baseline", baseline, [ones] * len(TASKS), baseline.method, "none")
    if mos is not None:
        add("mos_vla (one_shot)", mos, episode_alphas(*one_shot, episodes), mos.method, "one_shot")
        if samples is not None:
            name, alpha = samples
            add(f"mos_vla ({name})", mos, [np.tile(alpha, (episodes, 1))] * len(TASKS), mos.method, name)
    rollouts = run_lab(
        lab_name,
        lab,
        config.data.generator,
        config.data.image_size,
        policies,
        alphas,
        episodes,
        seed,
        int(config.eval.closed_loop_max_steps),
        record,
    )
    rows = [
        ClosedLoopRow(
            dataset=lab_name,
            held_out=held_out,
            task=task_name(task),
            method=methods[label][0],
            calibration=methods[label][1],
            episodes=episodes,
            success_rate=float(np.mean(per_task[task].success)),
        )
        for label, per_task in rollouts.items()
        for task in range(len(TASKS))
    ]
    return rows, rollouts
