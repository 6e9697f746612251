"""Closed-loop success of one trained MoS-VLA run for each (fit, calibration set): which one-shot fit acts.

    python benchmarks/closed_loop_fits.py --workdir runs/tiny/mos_vla
    python benchmarks/closed_loop_fits.py --workdir runs/tiny/mos_vla --labs heldout_rot45 \\
        --variants lad_span:one_shot,lad:one_shot,lad_prior:samples512

For every lab and variant, coefficients are fitted as eval.py fits them (the same seeded draws: one demonstration
draw per closed-loop episode, or 3 sample draws; `eval.prior_weight` for lad_prior and lad_span_prior) and the
policy acts in the generated world (`eval.closed_loop_episodes` fresh scenes per task, the same scenes for every
variant). Every episode acts with a demonstration of its own task, as in eval.py's closed loop; a sample set's
first draw acts in all.
Prints one row per variant (success per task and mean, and the median val L1 of the draws) and, with
`--failures`, why the failed episodes failed (`failure_mode`: the first stage of the task the episode never
reached). Writes benchmarks/results/closed_loop_fits.json: {"<lab>": {"<fit>/<calibration>": {"success": {task:
float}, "mean_success": float, "val_l1": float, "failures": {task: {mode: count}}}}} ("failures" with
`--failures` only).
"""

from __future__ import annotations

import argparse
from pathlib import Path

if not __package__:
    import common  # noqa: F401  (run as a file: importing it puts the repository root on sys.path)

import numpy as np

from benchmarks.common import IN_SPAN, RESULTS_DIR, comma_separated, write_json
from mosvla_jax.data.loading import load_split
from mosvla_jax.data.world.scene import (
    GRASP_HEIGHT_TOLERANCE,
    GRASP_RADIUS,
    LIFT_SUCCESS_HEIGHT,
    SUCCESS_TRAVEL_Z_TOLERANCE,
    SUCCESS_XY_TOLERANCE,
    TASKS,
    TOUCH_Z,
    TRAVEL_Z,
    WorldState,
    task_name,
)
from mosvla_jax.evaluation.adaptation import CalibrationSet
from mosvla_jax.evaluation.closed_loop_eval import (
    closed_loop_demo_draws,
    closed_loop_for_lab,
    episode_alphas,
    model_policy,
    run_lab,
)
from mosvla_jax.evaluation.l1_table import LabBasis, adapt
from mosvla_jax.policy import MoSVLAPolicy
from mosvla_jax.skills.fits import FITS

DEFAULT_VARIANTS = (
    "lad:one_shot",
    "lad_prior:one_shot",
    "lad_span:one_shot",
    "lstsq:one_shot",
    "lad_span:demos4",
    "lad_span:samples512",
)


def parse_variant(text: str) -> tuple[str, CalibrationSet]:
    """ "<fit>:<calibration>" (calibration one_shot, demos<N> or samples<N>) -> (fit, CalibrationSet)."""
    fit, _, calibration = text.partition(":")
    if fit not in FITS:
        raise SystemExit(f"error: unknown fit {fit!r} in {text!r}; choose from {FITS}")
    if calibration == "one_shot":
        return fit, CalibrationSet(demos=1)
    for prefix in ("demos", "samples"):
        if calibration.startswith(prefix) and calibration[len(prefix) :].isdigit():
            return fit, CalibrationSet(**{prefix: int(calibration[len(prefix) :])})
    raise SystemExit(f"error: unknown calibration {calibration!r} in {text!r}; use one_shot, demos<N> or samples<N>")


FAILURE_MODES = ("aim", "descend", "grasp", "wrong block", "lift", "height")


def failure_mode(task: int, states: list[tuple[np.ndarray, int, np.ndarray]], target: int) -> str:
    """Why one failed episode failed: the first stage of its task that no state of the episode reached.

    Args:
      task: index into TASKS; states: (gripper (4,) x y z open, held block or -1, target block xyz (3,)) before
        every action and after the last; target: the instructed block.
    Returns:
      "aim" (never within the success radius of the target in xy), "descend" (touch, pick up: never at grasp
      height there), "grasp" (pick up: got there but never held the target), "wrong block" (held another block
      and never the target), "lift" (held the target but did not raise it to LIFT_SUCCESS_HEIGHT in time) or
      "height" (move above: above the target, but below travel height).
    """
    near = [float(np.linalg.norm(g[:2] - b[:2])) <= SUCCESS_XY_TOLERANCE for g, _, b in states]
    if not any(near):
        return "aim"
    name = task_name(task)
    if name == "move above":
        return (
            "height"
            if not any(
                n and g[2] >= TRAVEL_Z - SUCCESS_TRAVEL_Z_TOLERANCE for n, (g, _, _) in zip(near, states, strict=True)
            )
            else "aim"
        )
    low = [
        float(np.linalg.norm(g[:2] - b[:2])) < GRASP_RADIUS and g[2] <= TOUCH_Z + GRASP_HEIGHT_TOLERANCE
        for g, _, b in states
    ]
    if not any(low):
        return "descend"
    if name == "touch":
        return "aim"  # got there: only the final check's tolerance can be missing, never the case in practice
    held = {h for _, h, _ in states if h >= 0}
    if target not in held:
        return "wrong block" if held else "grasp"
    return "lift" if max(b[2] for _, h, b in states if h == target) < LIFT_SUCCESS_HEIGHT else "aim"


def _rollout_with_failures(
    run: MoSVLAPolicy, name: str, one_shot: tuple[np.ndarray, list]
) -> tuple[dict[str, float], dict[str, dict[str, int]]]:
    """Roll out the run with the draws in `one_shot` as eval.py does; returns each task's success rate and the
    counts of its failure modes."""
    config = run.config
    episodes, seed = int(config.eval.closed_loop_episodes), int(config.seed) + 2  # eval.py's scenes
    per_task = episode_alphas(*one_shot, episodes)
    lookup: dict[int, np.ndarray] = {}
    acting = model_policy(run, lookup, episodes * len(TASKS))
    history: dict[int, list] = {}
    worlds_seen: dict[int, WorldState] = {}

    def recording(images: np.ndarray, instructions: list[str], worlds: list[WorldState]) -> np.ndarray:
        for w in worlds:
            history.setdefault(id(w), []).append((w.gripper.copy(), w.held, w.blocks[w.target].copy()))
            worlds_seen[id(w)] = w
        return acting(images, instructions, worlds)

    rollouts = run_lab(
        name,
        config.data.datasets[name],
        config.data.generator,
        config.data.image_size,
        {"model": recording},
        {"model": (lookup, per_task)},
        episodes,
        seed,
        int(config.eval.closed_loop_max_steps),
        record=False,
    )["model"]
    order = list(lookup)  # run_lab fills the lookup with the worlds' ids in scene order
    counts: dict[str, dict[str, int]] = {}
    success = {task_name(task): float(np.mean(part.success)) for task, part in enumerate(rollouts)}
    for task, part in enumerate(rollouts):
        modes = counts.setdefault(task_name(task), {})
        for e, ok in enumerate(part.success):
            if ok:
                continue
            world = worlds_seen[order[task * episodes + e]]
            states = history[id(world)] + [(world.gripper.copy(), world.held, world.blocks[world.target].copy())]
            mode = failure_mode(task, states, world.target)
            modes[mode] = modes.get(mode, 0) + 1
    return success, counts


def closed_loop_by_fit(
    workdir: str | Path,
    labs: list[str],
    variants: list[tuple[str, CalibrationSet]],
    failures: bool = False,
    prior_weight: float | None = None,
) -> dict[str, dict[str, dict]]:
    """Closed-loop success per lab and variant of the MoS-VLA run in `workdir` (see the module docstring);
    `prior_weight` replaces the run's eval.prior_weight (the pull of lad_prior and lad_span_prior).

    Returns {lab: {"<fit>/<calibration name>": {"success": {task: rate}, "mean_success": float,
    "val_l1": median val L1 of the variant's draws, and with `failures` "failures": {task: {mode: count}}}}}.
    """
    run = MoSVLAPolicy.load(workdir)
    if run.method != "mos_vla":
        raise SystemExit(f"error: {workdir} is a {run.method} run; closed_loop_fits fits MoS-VLA coefficients")
    if prior_weight is not None:
        run.config.eval.prior_weight = float(prior_weight)
    results: dict[str, dict[str, dict]] = {}
    for name in labs:
        train, val = (load_split(run.config, [name], split)[0] for split in ("train", "val"))
        lab = LabBasis.compute(run, train, val)
        held_out = bool(run.config.data.datasets[name].held_out)
        for fit, calibration in variants:
            draws = closed_loop_demo_draws(run.config) if calibration.demos else run.config.eval.sample_draws
            adapted = adapt(run, lab, calibration, fit, draws)
            if calibration.demos:
                one_shot = (adapted.alphas, adapted.tasks)
            else:  # the first draw's alpha acts in every task's episodes
                tasks = [task_name(t) for t in range(len(TASKS))]
                one_shot = (np.repeat(adapted.alphas[:1], len(tasks), axis=0), tasks)
            modes = None
            if failures:  # one rollout that records the states gives both
                success, modes = _rollout_with_failures(run, name, one_shot)
            else:
                rows, _ = closed_loop_for_lab(name, held_out, run.config, run, None, one_shot, None, record=False)
                success = {r.task: r.success_rate for r in rows if r.method == "mos_vla"}
            result = {
                "success": success,
                "mean_success": float(np.mean(list(success.values()))),
                "val_l1": float(np.median(adapted.l1s)),
            }
            if modes is not None:
                result["failures"] = modes
            results.setdefault(name, {})[f"{fit}/{calibration.name}"] = result
    return results


def main() -> None:
    """Parse the flags, run every variant, print the table and write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workdir", default="runs/tiny/mos_vla", help="a trained MoS-VLA run")
    parser.add_argument("--labs", default=",".join(IN_SPAN), help="comma-separated lab names")
    parser.add_argument("--variants", default=",".join(DEFAULT_VARIANTS), help="comma-separated <fit>:<calibration>")
    parser.add_argument(
        "--prior_weight", type=float, default=None, help="the pull of lad_prior and lad_span_prior (default: the run's)"
    )
    parser.add_argument("--failures", action="store_true", help="also count why the failed episodes failed")
    parser.add_argument("--output", default=str(RESULTS_DIR / "closed_loop_fits.json"))
    args = parser.parse_args()
    variants = [parse_variant(v) for v in comma_separated(args.variants)]
    results = closed_loop_by_fit(
        args.workdir, comma_separated(args.labs), variants, failures=args.failures, prior_weight=args.prior_weight
    )
    tasks = [task_name(t) for t in range(len(TASKS))]
    print("| lab | fit | calibration | " + " | ".join(tasks) + " | mean | val L1 |")
    print("|---|---|---|" + "---:|" * (len(tasks) + 2))
    for name, by_variant in results.items():
        for key, r in by_variant.items():
            fit, calibration = key.split("/")
            cells = " | ".join(f"{100 * r['success'][t]:.0f}%" for t in tasks)
            print(f"| {name} | {fit} | {calibration} | {cells} | {100 * r['mean_success']:.0f}% | {r['val_l1']:.4f} |")
    if args.failures:
        print("\nfailed episodes by the first stage they never reached (" + ", ".join(FAILURE_MODES) + "):")
        for name, by_variant in results.items():
            for key, r in by_variant.items():
                parts = "; ".join(
                    f"{t}: " + ", ".join(f"{m} {n}" for m, n in sorted(r["failures"][t].items()))
                    for t in tasks
                    if r["failures"].get(t)
                )
                print(f"  {name} {key}: {parts or 'none'}")
    write_json(args.output, results, indent=1)


if __name__ == "__main__":
    main()
