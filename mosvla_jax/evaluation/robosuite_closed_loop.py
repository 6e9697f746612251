"""Closed loop in robosuite (the paper's Table 1): the expert, the baseline and one-shot MoS-VLA act in the
held-out settings, and robosuite's own `_check_success()` judges.

Per (setting, task), `eval.closed_loop_episodes` seeded scenes. The expert acts in each (its success is the
expert row), and its episode in scene e + 1 is the one demonstration MoS-VLA adapts to for scene e: every
episode has a demonstration of its own, in the same setting and task, from another scene. The baseline acts with
its single head. A policy sees only the front camera's frame and the instruction; the setting's robot executes
the inverse of its convention. Success is `_check_success()` at any step within `eval.closed_loop_max_steps`.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import multiprocessing
import warnings
import zlib

import numpy as np
from ml_collections import ConfigDict
from tqdm import tqdm

from mosvla_jax.evaluation.closed_loop import ClosedLoopRow, Rollouts
from mosvla_jax.policy import MoSVLAPolicy, PoorFitWarning
from mosvla_jax.sim.robosuite.conventions import canonical_action
from mosvla_jax.sim.robosuite.episodes import run_expert
from mosvla_jax.sim.robosuite.scenes import TaskScene, sample_look, scene_camera


@dataclasses.dataclass
class OneShotFits:
    """The one-shot fits of one (setting, task): per episode, the demonstration's relative residual
    sum|y - G alpha| / sum|y| and its unexplained share (adaptation.unexplained_share: the span diagnostic)."""

    relative_residual: np.ndarray
    unexplained: np.ndarray


def closed_loop_settings(config: ConfigDict) -> list[str]:
    """The settings the closed loop acts in: the held-out ones, or all (`eval.closed_loop_datasets`)."""
    which = str(config.eval.get("closed_loop_datasets", "held_out"))
    return sorted(n for n, s in config.data.datasets.items() if which == "all" or bool(s.held_out))


def _scene_rng(config: ConfigDict, name: str, task_name: str, episode: int) -> np.random.Generator:
    return np.random.default_rng(
        [int(config.seed) + 2, zlib.crc32(name.encode()), zlib.crc32(task_name.encode()), episode]
    )


def policy_episode(
    scene: TaskScene,
    setting: ConfigDict,
    policy: MoSVLAPolicy,
    coefficients: np.ndarray,
    rng: np.random.Generator,
    max_steps: int,
    record: bool,
) -> tuple[bool, int, list[np.ndarray]]:
    """One closed-loop episode of a trained run: reset `scene` from `rng`, then act with alpha . g(s) until
    `_check_success()` holds or `max_steps` actions. Returns (success, actions taken until success or
    max_steps, frames (each (S, S, 3) uint8) when `record`)."""
    scene.reset(rng, sample_look(rng, setting, policy.config.data.generator))
    frames = [scene.image()] if record else []
    if scene.success():
        return True, 0, frames
    instruction = scene.task.instruction
    for step in range(1, max_steps + 1):
        reported = policy.act_with_coefficients(scene.image()[None], [instruction], coefficients[None])[0]
        if not np.all(np.isfinite(reported)):
            return False, max_steps, frames  # a robot never executes a non-finite action
        scene.step(canonical_action(reported, setting))
        if record:
            frames.append(scene.image())
        if scene.success():
            return True, step, frames
    return False, max_steps, frames


def _rollouts(success: list[bool], steps: list[int], frames: list[np.ndarray], max_steps: int, instruction: str):
    padded = frames + [frames[-1]] * (max_steps + 1 - len(frames)) if frames else []
    return Rollouts(
        success=np.array(success),
        steps_to_success=np.where(success, steps, -1),
        frames=np.stack(padded)[None] if padded else None,
        instructions=[instruction] * len(success),
    )


def setting_task_closed_loop(
    name: str,
    task_name: str,
    config: ConfigDict,
    scene: TaskScene,
    mos: MoSVLAPolicy | None,
    baseline: MoSVLAPolicy | None,
    record: bool,
    bar: tqdm | None = None,
) -> tuple[dict[str, Rollouts], OneShotFits | None]:
    """Every method on `eval.closed_loop_episodes` seeded scenes of one (setting, task).

    Returns ({method label: Rollouts (frames of episode 0 only, when `record`)}, the one-shot fits or None).
    """
    setting = config.data.datasets[name]
    episodes, max_steps = int(config.eval.closed_loop_episodes), int(config.eval.closed_loop_max_steps)
    instruction = scene.task.instruction
    experts = []
    for e in range(episodes):
        rng = _scene_rng(config, name, task_name, e)
        experts.append(run_expert(scene, setting, rng, sample_look(rng, setting, config.data.generator), 0.0))
        if bar is not None:
            bar.update(1)
    out = {
        "expert": _rollouts(
            [r.success for r in experts],
            [len(r.episode.actions) for r in experts],
            list(experts[0].episode.images) if record else [],
            max_steps,
            instruction,
        )
    }
    fits = None
    runs: list[tuple[str, MoSVLAPolicy, list[np.ndarray]]] = []
    if baseline is not None:
        runs.append(("baseline", baseline, [np.ones(baseline.num_basis, np.float32)] * episodes))
    if mos is not None:
        demos = [r.episode for r in experts if r.success and len(r.episode.actions)]
        if not demos:
            raise RuntimeError(f"the {task_name} expert succeeded in none of the {episodes} scenes of {name}")
        alphas, residuals, unexplained = [], [], []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PoorFitWarning)  # the out-of-span setting fits poorly by design
            for e in range(episodes):
                # the demonstration of scene e: the next successful expert episode after it (another scene)
                demo = next(
                    experts[(e + k) % episodes].episode
                    for k in range(1, episodes + 1)
                    if experts[(e + k) % episodes].success and len(experts[(e + k) % episodes].episode.actions)
                )
                skill = mos.adapt(images=demo.images, instruction=instruction, actions=demo.actions)
                alphas.append(skill.coefficients)
                residuals.append(skill.relative_residual)
                unexplained.append(skill.unexplained)
        fits = OneShotFits(np.array(residuals), np.array(unexplained))
        runs.append(("mos_vla (one_shot)", mos, alphas))
    for label, policy, coefficients in runs:
        success, steps, frames = [], [], []
        for e in range(episodes):
            ok, taken, shown = policy_episode(
                scene,
                setting,
                policy,
                np.asarray(coefficients[e], np.float32),
                _scene_rng(config, name, task_name, e),
                max_steps,
                record and e == 0,
            )
            success.append(ok)
            steps.append(taken)
            frames = frames or shown
            if bar is not None:
                bar.update(1)
        out[label] = _rollouts(success, steps, frames, max_steps, instruction)
    return out, fits


METHODS = {
    "expert": ("expert", "none"),
    "baseline": ("baseline", "none"),
    "mos_vla (one_shot)": ("mos_vla", "one_shot"),
}


_POLICIES: dict[str, MoSVLAPolicy] = {}  # runs loaded by a worker process, by workdir
_SCENES: dict[tuple[str, int], TaskScene] = {}  # one scene per task and image size in each worker process


def _job(
    config: ConfigDict, mos_dir: str | None, baseline_dir: str | None, name: str, task_name: str
) -> tuple[str, str, dict[str, Rollouts], OneShotFits | None]:
    """One (setting, task) in a worker process: the runs loaded from their workdirs once per process."""
    for workdir in (mos_dir, baseline_dir):
        if workdir is not None and workdir not in _POLICIES:
            _POLICIES[workdir] = MoSVLAPolicy.load(workdir)
    key = (task_name, int(config.data.image_size))
    if key not in _SCENES:
        _SCENES[key] = TaskScene(task_name, key[1], scene_camera(config.data.generator, task_name))
    mos = _POLICIES[mos_dir] if mos_dir is not None else None
    baseline = _POLICIES[baseline_dir] if baseline_dir is not None else None
    held_out = bool(config.data.datasets[name].held_out)
    rollouts, fits = setting_task_closed_loop(name, task_name, config, _SCENES[key], mos, baseline, held_out)
    return name, task_name, rollouts, fits


def robosuite_closed_loop(
    config: ConfigDict,
    mos: MoSVLAPolicy | None,
    baseline: MoSVLAPolicy | None,
    names: list[str] | None = None,
    workdirs: tuple[str | None, str | None] | None = None,
) -> tuple[list[ClosedLoopRow], dict[str, dict[str, list[Rollouts]]], dict[tuple[str, str], OneShotFits]]:
    """The closed loop of every setting in `names` (default `closed_loop_settings(config)`) and task.

    With `workdirs` (the MoS-VLA and baseline runs' workdirs, None for a missing one) and
    `eval.closed_loop_workers` > 1, the (setting, task) pairs run in that many processes at once, each loading the
    runs itself; the results are those of one process (every episode is seeded by its setting, task and index).

    Returns (ClosedLoopRows, {setting: {method label: Rollouts per task}} of held-out settings, {(setting, task):
    the one-shot fits}).
    """
    names = names or closed_loop_settings(config)
    tasks = list(config.data.generator.tasks)
    jobs = [(name, task_name) for task_name in tasks for name in names]
    workers = min(int(config.eval.get("closed_loop_workers", 1)), len(jobs)) if workdirs is not None else 1
    results: dict[tuple[str, str], tuple[dict[str, Rollouts], OneShotFits | None]] = {}
    if workers > 1:
        assert workdirs is not None
        context = multiprocessing.get_context("spawn")  # fresh interpreters: no forked jax, renderer or TF state
        bar = tqdm(total=len(jobs), desc=f"robosuite closed loop ({workers} processes)", unit="setting x task")
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context) as pool:
            futures = [pool.submit(_job, config, *workdirs, name, task_name) for name, task_name in jobs]
            for future in concurrent.futures.as_completed(futures):
                name, task_name, rollouts, fits = future.result()
                results[(name, task_name)] = (rollouts, fits)
                bar.set_postfix_str(f"{name} / {task_name}")
                bar.update(1)
        bar.close()
    else:
        per_pair = int(config.eval.closed_loop_episodes) * (1 + (mos is not None) + (baseline is not None))
        with tqdm(total=per_pair * len(jobs), desc="robosuite closed loop", unit="episode") as bar:
            for task_name in tasks:
                camera = scene_camera(config.data.generator, task_name)
                scene = TaskScene(task_name, int(config.data.image_size), camera)
                for name in names:
                    bar.set_postfix_str(f"{name} / {task_name}")
                    held_out = bool(config.data.datasets[name].held_out)
                    results[(name, task_name)] = setting_task_closed_loop(
                        name, task_name, config, scene, mos, baseline, held_out, bar
                    )
                scene.close()
    rows, recorded, all_fits = [], {}, {}
    for task_name in tasks:
        for name in names:
            rollouts, fits = results[(name, task_name)]
            held_out = bool(config.data.datasets[name].held_out)
            if fits is not None:
                all_fits[(name, task_name)] = fits
            for label, result in rollouts.items():
                method, calibration = METHODS[label]
                rows.append(
                    ClosedLoopRow(
                        name,
                        held_out,
                        task_name,
                        method,
                        calibration,
                        len(result.success),
                        float(np.mean(result.success)),
                    )
                )
                if held_out:
                    recorded.setdefault(name, {}).setdefault(label, []).append(result)
    return rows, recorded, all_fits
