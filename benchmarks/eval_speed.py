"""What evaluating a dataset costs: seconds per 1,000 evaluated frames of eval.py's L1 table, streamed (the
Open X-Embodiment path) and held in memory, split into reading + decoding, the basis forward and the fits.

    python benchmarks/eval_speed.py                          # configs/tiny.py's model and eval settings
    python benchmarks/eval_speed.py --model small_224        # the "small" model at 224 px, patch 14
    python benchmarks/eval_speed.py --model small_224 --sample_counts 64 --demo_counts 1 --max_val_samples 256

Untrained weights (the cost does not depend on them), one generated lab (`--lab`) of make run's data. A frame is
evaluated when the basis is forwarded on it: streamed, the training frames the calibration draws pick plus the
scored val frames; in memory, every training frame plus the scored val frames. The fits are every calibration
set's draws with the config's fit. Every shape is compiled before timing. Writes
benchmarks/results/eval_speed_<model>.json: {"stream": {...}, "memory": {...}} with frames, read_s, forward_s,
fits_s, total_s and the same per 1,000 frames, and rows_forwarded (frames plus the padding of each split's last
batch to eval.batch_size, which keeps one compiled shape) with forward_per_1000_rows_s.
"""

from __future__ import annotations

import argparse
import time

if not __package__:
    import common  # noqa: F401  (run as a file: importing it puts the repository root on sys.path)


from benchmarks.common import RESULTS_DIR, comma_separated, machine_info, write_json

PATCH_224 = 14  # OpenVLA's ViTs: 224 px in 16 x 16 patches of 14


def model_config(model: str):
    """The config of `model`: "tiny" (configs/tiny.py), "small" (64 px) or "small_224" (224 px, patch 14)."""
    from benchmarks.model_configs import small_config, tiny_config

    if model == "tiny":
        return tiny_config()
    config = small_config()
    if model == "small_224":
        config.model.image_size = config.data.image_size = 224
        for vit in (config.model.vision.dino, config.model.vision.siglip):
            vit.patch_size = PATCH_224
    return config


def make_policy(model: str, data_dir: str, args: argparse.Namespace):
    """An untrained MoSVLAPolicy of `model` over the generated labs in `data_dir` (generated if missing), its
    eval settings overridden by the flags that are given."""
    from benchmarks.model_configs import tiny_config
    from mosvla_jax import MoSVLAPolicy
    from mosvla_jax.data.loading import dataset_names, prompt_encoder
    from mosvla_jax.data.world.generate import generate_default_dataset
    from mosvla_jax.policy.trained_run import untrained_run

    world = tiny_config()
    world.data.data_dir = data_dir
    generate_default_dataset(world.data)  # make run's labs (a no-op when they are there)
    config = model_config(model)
    config.data.data_dir = data_dir
    if args.sample_counts is not None:
        config.eval.sample_counts = tuple(comma_separated(args.sample_counts, int))
    if args.demo_counts is not None:
        config.eval.demo_counts = tuple(comma_separated(args.demo_counts, int))
    if args.max_val_samples is not None:
        config.eval.max_val_samples = args.max_val_samples
    run = untrained_run(config, dataset_names(config.data, held_out=False))
    return MoSVLAPolicy(run, prompt_encoder(config), int(config.eval.batch_size))


def plan_of(config) -> list:
    """(calibration set, draws) of every set eval.py fits with `config.eval` (--calibration both)."""
    from mosvla_jax.evaluation.adaptation import calibration_sets, draw_count

    ev = config.eval
    return [(s, draw_count(s, ev)) for s in calibration_sets(tuple(ev.demo_counts), tuple(ev.sample_counts))]


def time_source(policy, lab: str, source: str) -> dict:
    """One lab's evaluation from `source` ("stream" or "memory"), timed after a compiling pass: frames, read_s
    (everything but the forward), forward_s, fits_s, total_s and each per 1,000 frames."""
    from mosvla_jax.data.loading import load_split
    from mosvla_jax.evaluation.l1_table import LabBasis, adapt

    plan = plan_of(policy.config)
    forward_time, rows = [0.0], [0]
    frame_basis, batch = policy.frame_basis, policy.forward_batch

    def timed_basis(frames, indices):
        start = time.perf_counter()
        out = frame_basis(frames, indices)
        forward_time[0] += time.perf_counter() - start
        rows[0] += -(-len(indices) // batch) * batch  # every call's last batch is padded to forward_batch
        return out

    def evaluate_lab():
        if source == "stream":
            return LabBasis.stream(policy, lab, plan)
        train, val = (load_split(policy.config, [lab], split)[0] for split in ("train", "val"))
        return LabBasis.compute(policy, train, val)

    evaluate_lab()  # compiles the forward's batch shape
    policy.frame_basis = timed_basis  # an instance attribute, so LabBasis's calls are timed
    try:
        start = time.perf_counter()
        basis = evaluate_lab()
        lab_s = time.perf_counter() - start
    finally:
        policy.frame_basis = frame_basis
    start = time.perf_counter()
    for calibration, draws in plan:
        adapt(policy, basis, calibration, str(policy.config.eval.fit), draws)
    fits_s = time.perf_counter() - start
    frames = len(basis.train_basis) + len(basis.val_basis)
    figures = {"read_s": lab_s - forward_time[0], "forward_s": forward_time[0], "fits_s": fits_s}
    figures["total_s"] = sum(figures.values())
    return {
        "frames": frames,
        "train_frames": len(basis.train_basis),
        "val_frames": len(basis.val_basis),
        "rows_forwarded": rows[0],
        "forward_per_1000_rows_s": forward_time[0] * 1000 / rows[0],
        **figures,
        "per_1000_frames_s": {key: value * 1000 / frames for key, value in figures.items()},
    }


def main() -> None:
    """Time both sources on one lab; print the table and write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", choices=("tiny", "small", "small_224"), default="tiny")
    parser.add_argument("--data_dir", default="data/generated", help="the generated labs (make run's)")
    parser.add_argument("--lab", default="heldout_rot45")
    parser.add_argument("--sources", default="stream,memory")
    parser.add_argument("--sample_counts", default=None, help="override config.eval.sample_counts (comma-separated)")
    parser.add_argument("--demo_counts", default=None, help="override config.eval.demo_counts (comma-separated)")
    parser.add_argument("--max_val_samples", type=int, default=None, help="override config.eval.max_val_samples")
    parser.add_argument("--output", default=None, help="default: benchmarks/results/eval_speed_<model>.json")
    args = parser.parse_args()
    policy = make_policy(args.model, args.data_dir, args)
    results = {source: time_source(policy, args.lab, source) for source in comma_separated(args.sources)}
    ev = policy.config.eval
    print(
        f"\n{args.model} model ({policy.config.model.image_size} px), lab {args.lab}: sample sets "
        f"{tuple(ev.sample_counts)} x {ev.sample_draws}, demonstration sets {tuple(ev.demo_counts)} x {ev.draws}, "
        f"max_val_samples {ev.max_val_samples}, fit {ev.fit}"
    )
    print(f"forward batch {policy.forward_batch} (each split's last batch padded to it, one compiled shape)")
    print(
        "| source | frames (train + val) | rows forwarded | read + decode | forward | fits | total | "
        "total per 1,000 frames | forward per 1,000 rows |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for source, r in results.items():
        print(
            f"| {source} | {r['frames']} ({r['train_frames']} + {r['val_frames']}) | {r['rows_forwarded']} | "
            f"{r['read_s']:.2f} s | {r['forward_s']:.2f} s | {r['fits_s']:.2f} s | {r['total_s']:.2f} s | "
            f"{r['per_1000_frames_s']['total_s']:.2f} s | {r['forward_per_1000_rows_s']:.2f} s |"
        )
    write_json(
        args.output or RESULTS_DIR / f"eval_speed_{args.model}.json",
        {
            "model": args.model,
            "image_size": int(policy.config.model.image_size),
            "lab": args.lab,
            "eval": {
                "sample_counts": list(ev.sample_counts),
                "demo_counts": list(ev.demo_counts),
                "draws": int(ev.draws),
                "sample_draws": int(ev.sample_draws),
                "max_val_samples": int(ev.max_val_samples),
                "fit": str(ev.fit),
            },
            "machine": machine_info(),
            **results,
        },
    )


if __name__ == "__main__":
    main()
