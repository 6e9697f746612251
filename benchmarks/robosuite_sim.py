"""What a robosuite step costs on this machine: physics and control alone, and with the front camera's frame
rendered the way the datasets and the closed loop render it (collision geoms, no shadows) against robosuite's
own defaults (the visual meshes, a 4096 shadow map, 4x multisampling).

    python benchmarks/robosuite_sim.py [--tasks lift,door] [--steps 120] [--image_size 64]

Each mode runs the task's scripted expert for `--steps` steps (episodes restart from the same seeds) and reports
milliseconds per step, frames per second and the share of a step spent rendering (against physics alone).
Writes benchmarks/results/robosuite_sim.json.
"""

from __future__ import annotations

if not __package__:
    import common  # noqa: F401  (puts the repository root on sys.path)

import argparse
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from benchmarks.common import RESULTS_DIR, comma_separated, machine_info, write_json
from benchmarks.cpu_contention import contention

RESULTS = RESULTS_DIR / "robosuite_sim.json"
MODES = ("physics", "collision", "collision+shadows", "visual+shadows")


def _set_mode(scene: Any, mode: str) -> None:
    """Switch the scene's camera: off (physics), collision geoms (ours), with robosuite's shadows / meshes."""
    env = scene.env
    env.modify_observable(f"{scene._camera_name}_image", "enabled", mode != "physics")
    model = env.sim.model._model
    shadows = mode.endswith("+shadows")
    model.vis.quality.shadowsize, model.vis.quality.offsamples = (4096, 4) if shadows else (0, 0)
    context = env.sim._render_context_offscreen
    context.gl_ctx.make_current()
    context._set_mujoco_context_and_buffers()
    context.vopt.geomgroup[0] = 0 if mode.startswith("visual") else 1
    context.vopt.geomgroup[1] = 1 if mode.startswith("visual") else 0


def measure(task_name: str, mode: str, steps: int, image_size: int) -> dict[str, Any]:
    """{"ms_per_step", "steps_per_s", "steps"} of the expert acting in `task_name` with the camera in `mode`."""
    from mosvla_jax.sim.robosuite.experts import make_expert
    from mosvla_jax.sim.robosuite.scenes import Look, TaskScene

    scene = TaskScene(task_name, image_size)
    _set_mode(scene, mode)
    look, done, seconds, episode = Look(np.ones(3), np.zeros(3)), 0, 0.0, 0
    while done < steps:
        scene.reset(np.random.default_rng(episode), look)
        expert = make_expert(task_name)
        episode += 1
        for _ in range(scene.task.max_steps):
            action = expert.act(scene)
            start = time.perf_counter()
            scene.step(action)
            if mode != "physics":
                scene.image()
            seconds += time.perf_counter() - start
            done += 1
            if scene.success() or done >= steps:
                break
    scene.close()
    return {"ms_per_step": 1000 * seconds / done, "steps_per_s": done / seconds, "steps": done}


def print_table(rows: dict[str, dict[str, dict[str, Any]]]) -> None:
    """One line per task and mode: ms per step, steps per second, rendering's share of the step."""
    print(f"\n{'task':6} {'mode':18} {'ms/step':>8} {'steps/s':>8} {'render share':>13} {'vs ours':>8}")
    for task_name, modes in rows.items():
        physics, ours = modes["physics"]["ms_per_step"], modes["collision"]["ms_per_step"]
        for mode, row in modes.items():
            share = "" if mode == "physics" else f"{1 - physics / row['ms_per_step']:.0%}"
            print(
                f"{task_name:6} {mode:18} {row['ms_per_step']:8.1f} {row['steps_per_s']:8.1f} {share:>13} "
                f"{row['ms_per_step'] / ours:7.2f}x"
            )


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Parse flags, measure every task and mode, print the table, write the JSON and return it."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default="lift,door", help="comma-separated robosuite tasks (scenes.TASKS)")
    parser.add_argument("--steps", type=int, default=120, help="steps timed per task and mode")
    parser.add_argument("--image_size", type=int, default=64, help="side of the rendered frame (pixels)")
    parser.add_argument("--output", default=str(RESULTS), help="JSON file to write")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    from mosvla_jax.sim.robosuite.scenes import TASKS

    tasks = comma_separated(args.tasks)
    unknown = sorted(set(tasks) - set(TASKS))
    if unknown:
        parser.error(f"unknown --tasks {unknown}; choose from {sorted(TASKS)}")
    if args.steps < 1:
        parser.error("--steps must be at least 1")
    rows: dict[str, dict[str, dict[str, Any]]] = {}
    machine = {**machine_info(), "contention": {}}
    for task_name in tasks:
        rows[task_name] = {}
        for mode in MODES:
            record: dict[str, Any] = {}
            with contention(record):
                rows[task_name][mode] = measure(task_name, mode, args.steps, args.image_size)
            machine["contention"][f"{task_name}/{mode}"] = record
    print_table(rows)
    result = {"tasks": rows, "image_size": args.image_size, "machine": machine}
    write_json(args.output, result)
    return result


if __name__ == "__main__":
    main()
