"""Where a trained run's robosuite episodes fail: per episode, the grip site's offset from the object when the
policy first closes the gripper and at the end, and whether `_check_success()` held.

    python benchmarks/robosuite_failures.py --workdir runs/table1/mos_vla --setting heldout_rot45 --task lift

Each episode e adapts (one-shot, the run's fit) to the expert's episode in scene e + 1 and acts in scene e, the
scenes of eval.py's closed loop. Writes benchmarks/results/robosuite_failures.json.
"""

from __future__ import annotations

if not __package__:
    import common  # noqa: F401  (puts the repository root on sys.path)

import argparse
import sys
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from benchmarks.common import RESULTS_DIR, write_json

RESULTS = RESULTS_DIR / "robosuite_failures.json"


def diagnose(workdir: str, setting_name: str, task_name: str, episodes: int) -> list[dict[str, Any]]:
    """One record per episode: success, steps, the first close's step and (sideways, vertical) offset of the
    object from the grip site (metres), the final offset and the final canonical gripper command."""
    from mosvla_jax.evaluation.robosuite_closed_loop import _scene_rng
    from mosvla_jax.policy import MoSVLAPolicy
    from mosvla_jax.sim.robosuite.conventions import canonical_action
    from mosvla_jax.sim.robosuite.episodes import run_expert
    from mosvla_jax.sim.robosuite.scenes import TaskScene, sample_look, scene_camera

    policy = MoSVLAPolicy.load(workdir)
    config = policy.config
    setting, generator = config.data.datasets[setting_name], config.data.generator
    scene = TaskScene(task_name, int(config.data.image_size), scene_camera(generator, task_name))
    experts = []
    for e in range(episodes + 1):
        rng = _scene_rng(config, setting_name, task_name, e)
        experts.append(run_expert(scene, setting, rng, sample_look(rng, setting, generator), 0.0).episode)
    records = []
    for e in range(episodes):
        demo = experts[e + 1]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            alpha = policy.adapt(images=demo.images, instruction=demo.instruction, actions=demo.actions).coefficients
        rng = _scene_rng(config, setting_name, task_name, e)
        scene.reset(rng, sample_look(rng, setting, generator))
        first_close, success, offset, gripper = None, False, np.zeros(3), 1.0
        for step in range(int(config.eval.closed_loop_max_steps)):
            reported = policy.act_with_coefficients(scene.image()[None], [demo.instruction], alpha[None])[0]
            canonical = canonical_action(reported, setting)
            offset, gripper = scene.object_position - scene.gripper_position, float(canonical[6])
            if first_close is None and gripper < 0.5:
                first_close = {"step": step, "sideways_m": float(offset[1]), "vertical_m": float(offset[2])}
            scene.step(canonical)
            if scene.success():
                success = True
                break
        records.append(
            {
                "episode": e,
                "success": success,
                "steps": step + 1,
                "first_close": first_close,
                "final_sideways_m": float(offset[1]),
                "final_vertical_m": float(offset[2]),
                "final_gripper": gripper,
            }
        )
    scene.close()
    return records


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Parse flags, diagnose the episodes, print one line each, write the JSON and return it."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workdir", required=True, help="a trained MoS-VLA run of configs/robosuite.py")
    parser.add_argument("--setting", default="heldout_rot45")
    parser.add_argument("--task", default="lift")
    parser.add_argument("--episodes", type=int, default=12)
    parser.add_argument("--output", default=str(RESULTS), help="JSON file to write")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    records = diagnose(args.workdir, args.setting, args.task, args.episodes)
    print(
        f"\n{'ep':>3} {'result':7} {'steps':>5} {'first close: step dy dz':>28} {'final dy':>9} {'dz':>7} {'grip':>5}"
    )
    for r in records:
        close = r["first_close"]
        where = f"{close['step']:3d} {close['sideways_m']:+.3f} {close['vertical_m']:+.3f}" if close else "never"
        print(
            f"{r['episode']:3d} {'success' if r['success'] else 'failure':7} {r['steps']:5d} {where:>28} "
            f"{r['final_sideways_m']:+9.3f} {r['final_vertical_m']:+7.3f} {r['final_gripper']:5.2f}"
        )
    result = {"workdir": args.workdir, "setting": args.setting, "task": args.task, "episodes": records}
    write_json(args.output, result)
    return result


if __name__ == "__main__":
    main()
