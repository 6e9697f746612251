"""Measuring a grown skill space in the generated world: closed-loop success of a policy with given coefficients,
one-shot coefficients from expert demonstrations, and the L1 of a skill on held-out expert episodes."""

from __future__ import annotations

import warnings

import numpy as np
from ml_collections import ConfigDict

from mosvla_jax.data.world.scene import TASKS, task_name
from mosvla_jax.evaluation.closed_loop_eval import episode_alphas, model_policy, run_lab
from mosvla_jax.growing.demonstrations import Demonstration
from mosvla_jax.policy import MoSVLAPolicy, PoorFitWarning
from mosvla_jax.skills.fits import fit_alpha, unexplained_share


def demonstration_task(demo: Demonstration) -> str:
    """The task name ("pick up", "touch", "move above") of a demonstration of the generated world."""
    for task in range(len(TASKS)):
        if demo.instruction.startswith(task_name(task)):
            return task_name(task)
    raise ValueError(f"{demo.instruction!r} is no task of the generated world")


def closed_loop_success(
    policy: MoSVLAPolicy,
    lab_name: str,
    lab: ConfigDict,
    config: ConfigDict,
    per_task_alphas: list[np.ndarray],
    episodes: int,
    seed: int,
    max_steps: int,
) -> dict[str, float]:
    """Success rate per task of `policy` acting in `lab` with per_task_alphas[t] (episodes, K) for the episodes
    of task t, on `episodes` fresh scenes per task (`run_lab`'s scenes for `lab_name` and `seed`, the same for
    every policy). Returns {task name: rate in [0, 1]}."""
    lookup: dict[int, np.ndarray] = {}
    policies = {"policy": model_policy(policy, lookup, episodes * len(TASKS))}
    rollouts = run_lab(
        lab_name,
        lab,
        config.data.generator,
        int(config.data.image_size),
        policies,
        {"policy": (lookup, per_task_alphas)},
        episodes,
        seed,
        max_steps,
        record=False,
    )
    return {task_name(t): float(np.mean(r.success)) for t, r in enumerate(rollouts["policy"])}


def fixed_alphas(alpha: np.ndarray, episodes: int) -> list[np.ndarray]:
    """The same coefficients (K,) for every episode of every task: per task (episodes, K)."""
    return [np.tile(np.asarray(alpha, np.float32), (episodes, 1))] * len(TASKS)


def one_shot_alphas(policy: MoSVLAPolicy, demos: list[Demonstration], episodes: int) -> list[np.ndarray]:
    """Per task (episodes, K): each demonstration adapted alone (`policy.adapt`, one L1 fit), the episodes of a
    task cycling through that task's demonstrations. Poor-fit warnings are expected outside the span."""
    alphas, tasks = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PoorFitWarning)
        for demo in demos:
            skill = policy.adapt(images=demo.images, instruction=demo.instruction, actions=demo.actions)
            alphas.append(skill.coefficients)
            tasks.append(demonstration_task(demo))
    return episode_alphas(np.stack(alphas), tasks, episodes)


def joint_fit(policy: MoSVLAPolicy, demos: list[Demonstration]) -> tuple[np.ndarray, float]:
    """The policy's eval fit (config.eval.fit) to every frame of `demos` together: (coefficients (K,), the span
    diagnostic `unexplained_share` of that fit)."""
    config = policy.config
    actions = np.concatenate([d.actions for d in demos])
    basis = np.concatenate([policy.basis_outputs(d.images, [d.instruction] * len(d.images)) for d in demos])
    mask = np.ones(len(actions), bool)
    alpha, _ = fit_alpha(
        basis, actions, mask, str(config.eval.fit), policy.coefficients, float(config.eval.prior_weight),
        str(config.calibration.solver),
    )  # fmt: skip
    return alpha, unexplained_share(basis, actions, mask, alpha)


def skill_l1(policy: MoSVLAPolicy, demos: list[Demonstration], alpha: np.ndarray) -> float:
    """Mean |alpha . g(s) - a| over every frame and action dimension of `demos` (held-out expert episodes)."""
    errors = []
    for demo in demos:
        count = len(demo.images)
        actions = policy.act_with_coefficients(
            demo.images, [demo.instruction] * count, np.tile(np.asarray(alpha, np.float32), (count, 1))
        )
        errors.append(np.abs(actions - demo.actions))
    return float(np.mean(np.concatenate(errors)))
