"""What makes a held-out robosuite setting hard: one trained run, the setting's parts removed one at a time.

    python benchmarks/robosuite_ablation.py --workdir runs/table1/mos_vla --setting heldout_rot135_inverted \
        --task lift --episodes 50

A held-out setting differs from the training settings in its convention (turn, gain, gripper sign) and may have a
camera of its own (`tint`, `camera_shift`). Each variant below changes one of these and keeps the setting's name,
so it acts in the same seeded scenes as eval.py's closed loop (the "as_is" variant is eval.py's row, episode for
episode). "camera_of_<other setting>" gives the setting the other's tint and camera shift;
"shift_<dx>_<dy>_<dz>" gives it that camera shift (metres); "demos_<k>" keeps the setting and fits each
episode's skill to k demonstrations (the expert's episodes in the k scenes after it) instead of one. Per
variant: the expert's success, one-shot MoS-VLA's success and the median relative residual of its fits.
Writes benchmarks/results/robosuite_ablation_<setting>_<task>.json.
"""

from __future__ import annotations

if not __package__:
    import common  # noqa: F401  (puts the repository root on sys.path)

import argparse
import concurrent.futures
import multiprocessing
import sys
import time
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from benchmarks.common import RESULTS_DIR, write_json

NEUTRAL_TINT = (1.0, 1.0, 1.0)
NO_SHIFT = (0.0, 0.0, 0.0)
# variant name -> the setting's fields it overrides ("demos_<k>" variants override none and fit to k demos)
VARIANTS: dict[str, dict[str, Any]] = {
    "as_is": {},
    "no_camera_shift": {"camera_shift": NO_SHIFT},
    "no_tint": {"tint": NEUTRAL_TINT},
    "no_new_camera": {"camera_shift": NO_SHIFT, "tint": NEUTRAL_TINT},
    "gripper_flipped": {"gripper_inverted": None},  # None: the opposite of the setting's own
    "demos_2": {},
    "demos_4": {},
}


def variant_setting(setting: Any, overrides: dict[str, Any]) -> Any:
    """A copy of `setting` (a robosuite setting ConfigDict) with `overrides` applied (None flips a bool)."""
    changed = setting.copy_and_resolve_references()
    for key, value in overrides.items():
        changed[key] = (not bool(changed[key])) if value is None else value
    return changed


def overrides_of(variant: str, datasets: Any) -> dict[str, Any]:
    """The fields variant `variant` overrides; "camera_of_<name>" takes `datasets[name]`'s tint and shift."""
    if variant.startswith("shift_"):  # shift_<dx>_<dy>_<dz>, metres
        return {"camera_shift": tuple(float(v) for v in variant.removeprefix("shift_").split("_"))}
    if variant.startswith("camera_of_"):
        other = datasets[variant.removeprefix("camera_of_")]
        return {"tint": tuple(other.tint), "camera_shift": tuple(other.camera_shift)}
    return VARIANTS[variant]


def demos_of(name: str) -> int:
    """How many demonstrations variant `name` fits each skill to (1 unless it is "demos_<k>")."""
    return int(name.split("_", 1)[1]) if name.startswith("demos_") else 1


_POLICIES: dict[str, Any] = {}


def run_variant(workdir: str, setting_name: str, task_name: str, variant: str, episodes: int) -> dict[str, Any]:
    """Expert and one-shot MoS-VLA in `episodes` seeded scenes of one variant (in its own process).

    Returns {"variant", "overrides", "demos", "expert", "mos_vla" (success rates), "median_residual", "seconds"}.
    """
    from mosvla_jax.evaluation.robosuite_closed_loop import _scene_rng, policy_episode
    from mosvla_jax.policy import MoSVLAPolicy
    from mosvla_jax.sim.robosuite.episodes import run_expert
    from mosvla_jax.sim.robosuite.scenes import TaskScene, sample_look, scene_camera

    start = time.perf_counter()
    if workdir not in _POLICIES:
        _POLICIES[workdir] = MoSVLAPolicy.load(workdir)
    policy = _POLICIES[workdir]
    config = policy.config.copy_and_resolve_references()
    with config.unlocked():
        overrides = overrides_of(variant, config.data.datasets)
        config.data.datasets[setting_name] = variant_setting(config.data.datasets[setting_name], overrides)
    setting, generator = config.data.datasets[setting_name], config.data.generator
    k = demos_of(variant)
    scene = TaskScene(task_name, int(config.data.image_size), scene_camera(generator, task_name))
    experts = []
    for e in range(episodes + k):
        rng = _scene_rng(config, setting_name, task_name, e % episodes)
        experts.append(run_expert(scene, setting, rng, sample_look(rng, setting, generator), 0.0))
    successes, residuals = [], []
    for e in range(episodes):
        demos = [r.episode for r in experts[e + 1 :] if r.success and len(r.episode.actions)][:k]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            skill = policy.adapt(
                images=np.concatenate([d.images for d in demos]),
                instruction=scene.task.instruction,
                actions=np.concatenate([d.actions for d in demos]),
            )
        residuals.append(skill.relative_residual)
        ok, _, _ = policy_episode(
            scene,
            setting,
            policy,
            np.asarray(skill.coefficients, np.float32),
            _scene_rng(config, setting_name, task_name, e),
            int(config.eval.closed_loop_max_steps),
            False,
        )
        successes.append(ok)
    scene.close()
    return {
        "variant": variant,
        "overrides": {key: list(v) if isinstance(v, tuple) else v for key, v in overrides.items() if v is not None}
        | {key: bool(setting[key]) for key, v in overrides.items() if v is None},
        "demos": k,
        "expert": float(np.mean([r.success for r in experts[:episodes]])),
        "mos_vla": float(np.mean(successes)),
        "median_residual": float(np.median(residuals)),
        "seconds": time.perf_counter() - start,
    }


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Parse flags, run every variant (in `--workers` processes), print the table, write the JSON, return it."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workdir", required=True, help="a trained MoS-VLA run of configs/robosuite.py")
    parser.add_argument("--setting", default="heldout_rot135_inverted")
    parser.add_argument("--task", default="lift")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument(
        "--variants",
        default=",".join(VARIANTS),
        help=f"comma-separated, of {list(VARIANTS)}, camera_of_<setting>, shift_<dx>_<dy>_<dz>",
    )
    parser.add_argument("--workers", type=int, default=2, help="variants acted at once, one process each")
    parser.add_argument("--output", default=None, help="JSON file (default: results/robosuite_ablation_...)")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    variants = [v for v in args.variants.split(",") if v]
    unknown = [v for v in variants if v not in VARIANTS and not v.startswith(("camera_of_", "shift_"))]
    if unknown:
        parser.error(f"unknown variants {unknown}; choose from {list(VARIANTS)}")
    from tqdm import tqdm

    context = multiprocessing.get_context("spawn")  # fresh interpreters: no forked jax or renderer state
    rows: dict[str, dict[str, Any]] = {}
    with concurrent.futures.ProcessPoolExecutor(args.workers, mp_context=context) as pool:
        futures = [pool.submit(run_variant, args.workdir, args.setting, args.task, v, args.episodes) for v in variants]
        for future in tqdm(concurrent.futures.as_completed(futures), total=len(futures), unit="variant"):
            row = future.result()
            rows[row["variant"]] = row
    print(f"\n{args.setting} / {args.task}, {args.episodes} scenes per variant")
    print(f"{'variant':18} {'demos':>5} {'expert':>7} {'mos_vla':>8} {'median residual':>16}")
    for v in variants:
        r = rows[v]
        print(f"{v:18} {r['demos']:5d} {r['expert']:7.0%} {r['mos_vla']:8.0%} {r['median_residual']:16.3f}")
    result = {
        "workdir": args.workdir,
        "setting": args.setting,
        "task": args.task,
        "episodes": args.episodes,
        "variants": [rows[v] for v in variants],
    }
    output = args.output or RESULTS_DIR / f"robosuite_ablation_{args.setting}_{args.task}.json"
    write_json(output, result)
    return result


if __name__ == "__main__":
    main()
