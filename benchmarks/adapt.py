"""What one-shot adaptation costs: MoSVLAPolicy.adapt on demonstrations of 50, 150 and 500 steps, split into the
basis forward and the L1 solve, against one batched forward over the same steps and against acting on them one by
one (what a robot pays to run the demonstration's frames through the policy step by step).

    python benchmarks/adapt.py                                  # the make-run model (runs/tiny/mos_vla)
    python benchmarks/adapt.py --workdir runs/seeds/0/mos_vla --steps 50,150,500 --repeats 5
    python benchmarks/adapt.py --model small                    # configs' "small" model, untrained weights

A demonstration is consecutive training steps of a held-out lab of the generated world (episodes one after the
other, the first episode's instruction), its frames at the model's resolution. Every shape is compiled before
timing; each figure is the median over `--repeats`. adapt_s is the wall time of the whole adapt call (input checks,
forward, solve, diagnostics); batched_forward_s is one forward of exactly the demonstration's rows (one call, the
same preprocessing). Target: adapt_s <= 1.1 x batched_forward_s. Writes benchmarks/results/adapt.json:
{"demos": {"<steps>": {"forward_s", "solve_s", "adapt_s", "batched_forward_s", "one_by_one_s"}}, ...}.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

if not __package__:
    import common  # noqa: F401  (run as a file: importing it puts the repository root on sys.path)

import numpy as np
from tqdm import tqdm

from benchmarks.common import RESULTS_DIR, comma_separated, machine_info, write_json

TARGET = 1.1  # adapt_s / batched_forward_s
LAB = "heldout_rot45"


def median_seconds(work: Callable[[], object], repeats: int) -> float:
    """The median wall time of `repeats` calls of `work` (already compiled)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        work()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def lab_frames(policy):
    """LAB's training split held in memory at the policy's resolution (a FrameSet), read once per run."""
    from mosvla_jax.data.loading import load_split

    return load_split(policy.config, [LAB], "train")[0]


def demonstration(frames, steps: int) -> tuple[np.ndarray, str, np.ndarray]:
    """`steps` consecutive frames of `frames` (lab_frames): images (steps, S, S, 3) uint8, instruction, actions
    (steps, 7)."""
    rows = np.arange(steps) % len(frames)
    return frames.images[rows], frames.instructions[frames.prompt_ids[0]], frames.actions[rows]


def time_demo(policy, frames, steps: int, repeats: int, solvers: list[str]) -> dict:
    """The five figures of one demonstration length (seconds, medians over `repeats`) with the run's solver, and
    under "solvers" the solve and adapt times with each of `solvers`.

    The measurements are interleaved (one batched forward, one adapt per solver, in turn, `repeats` times), so a
    drift of the machine's speed during the run reaches every figure alike.
    """
    images, instruction, actions = demonstration(frames, steps)
    instructions = [instruction] * steps
    chosen = [None, *solvers]  # None: the run's solver
    for solver in chosen:  # compiles the demonstration's forward shape and each jitted solver
        skill = policy.adapt(images=images, instruction=instruction, actions=actions, solver=solver)
    policy.basis_outputs(images, instructions, pad_to=steps)  # compiles the batch of exactly `steps`
    policy.act(images[:1], [instruction], skill)  # compiles the batch of one
    batched, walls = [], {solver: [] for solver in chosen}
    skills: dict = {solver: [] for solver in chosen}
    for _ in range(repeats):
        start = time.perf_counter()
        policy.basis_outputs(images, instructions, pad_to=steps)
        batched.append(time.perf_counter() - start)
        for solver in chosen:
            start = time.perf_counter()
            skills[solver].append(policy.adapt(images=images, instruction=instruction, actions=actions, solver=solver))
            walls[solver].append(time.perf_counter() - start)
    forward = float(np.median(batched))
    one_by_one = median_seconds(
        lambda: [policy.act(images[t : t + 1], [instruction], skill) for t in range(steps)], max(1, repeats // 2)
    )

    def figures(solver: str | None) -> dict[str, float]:
        wall = float(np.median(walls[solver]))
        return {
            "forward_s": float(np.median([s.forward_s for s in skills[solver]])),
            "solve_s": float(np.median([s.solve_s for s in skills[solver]])),
            "adapt_s": wall,
            "adapt_over_batched_forward": wall / forward,
            "relative_residual": float(skills[solver][0].relative_residual),
        }

    return {
        **figures(None),
        "batched_forward_s": forward,
        "one_by_one_s": one_by_one,
        "solvers": {solver: figures(solver) for solver in solvers},
    }


def load_policy(args: argparse.Namespace):
    """The policy to time: the trained run in --workdir, or an untrained model of --model's config."""
    from mosvla_jax import MoSVLAPolicy
    from mosvla_jax.data.loading import dataset_names, prompt_encoder
    from mosvla_jax.data.world.generate import generate_default_dataset
    from mosvla_jax.policy.trained_run import untrained_run

    if args.model == "trained":
        if not (Path(args.workdir) / "checkpoints").is_dir():
            raise SystemExit(f"error: no trained run at {args.workdir}; run `make run` first, or pass --model tiny")
        return MoSVLAPolicy.load(args.workdir), f"trained run {args.workdir}"
    from benchmarks.model_configs import small_config, tiny_config

    world = tiny_config()
    world.data.data_dir = args.data_dir
    generate_default_dataset(world.data)  # make run's labs (a no-op when they are there)
    config = small_config() if args.model == "small" else tiny_config()
    config.data.data_dir = args.data_dir  # frames are resized to the model's resolution as they are read
    run = untrained_run(config, dataset_names(config.data, held_out=False))
    return MoSVLAPolicy(run, prompt_encoder(config), int(config.eval.batch_size)), f"untrained {args.model} model"


def main() -> None:
    """Time every demonstration length; print the table and write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", default="runs/tiny/mos_vla", help="the trained MoS-VLA run (with --model trained)")
    parser.add_argument("--model", choices=("trained", "tiny", "small"), default="trained")
    parser.add_argument("--data_dir", default="data/generated", help="the generated labs (for --model tiny/small)")
    parser.add_argument("--steps", default="50,150,500", help="comma-separated demonstration lengths")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--solvers", default="irls", help="other LAD solvers to time adapt with (comma-separated)")
    parser.add_argument("--output", default=None, help="default: benchmarks/results/adapt.json (adapt_<model>.json)")
    args = parser.parse_args()
    policy, described = load_policy(args)
    frames, demos = lab_frames(policy), {}
    for steps in tqdm(comma_separated(args.steps, int), desc="adapt", unit="demo"):
        demos[str(steps)] = time_demo(policy, frames, steps, args.repeats, comma_separated(args.solvers))
    print(
        f"\n{described}: k={policy.num_basis}, fit {policy.config.eval.fit}, solver {policy.config.calibration.solver}"
    )
    print(
        "| steps | forward (s) | solve (s) | adapt (s) | one batched forward (s) | adapt / forward | one by one (s) |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for steps, r in demos.items():
        print(
            f"| {steps} | {r['forward_s']:.4f} | {r['solve_s']:.4f} | {r['adapt_s']:.4f} | "
            f"{r['batched_forward_s']:.4f} | {r['adapt_over_batched_forward']:.2f}x | {r['one_by_one_s']:.3f} |"
        )
    for solver in comma_separated(args.solvers):
        print(f"\nwith solver {solver}:")
        print("| steps | solve (s) | adapt (s) | adapt / forward | relative residual (run's solver) |")
        print("|---:|---:|---:|---:|---:|")
        for steps, r in demos.items():
            o = r["solvers"][solver]
            print(
                f"| {steps} | {o['solve_s']:.4f} | {o['adapt_s']:.4f} | {o['adapt_over_batched_forward']:.2f}x | "
                f"{o['relative_residual']:.4f} ({r['relative_residual']:.4f}) |"
            )
    met = all(r["adapt_over_batched_forward"] <= TARGET for r in demos.values())
    print(f"\ntarget adapt <= {TARGET} x one batched forward: {'met' if met else 'NOT met'}")
    result = {
        "model": described,
        "num_basis": policy.num_basis,
        "fit": str(policy.config.eval.fit),
        "solver": str(policy.config.calibration.solver),
        "forward_batch": policy.forward_batch,
        "repeats": args.repeats,
        "target_adapt_over_batched_forward": TARGET,
        "target_met": met,
        "machine": machine_info(),
        "demos": demos,
    }
    suffix = "" if args.model == "trained" else f"_{args.model}"
    write_json(args.output or RESULTS_DIR / f"adapt{suffix}.json", result)


if __name__ == "__main__":
    main()
