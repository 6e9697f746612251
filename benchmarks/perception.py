"""Does a trained basis see where to go? Per-dimension val L1 and the direction error of the xy action.

    python benchmarks/perception.py --workdir runs/tiny/mos_vla                      # every lab of the run
    python benchmarks/perception.py --workdir runs/tiny/baseline --labs lab_rot000_g10

For each lab: coefficients from `--samples` random training samples (LAD; the baseline has none), then on the
val split the mean |error| of every action dimension and, on the frames where the expert moves at full speed in
xy (|xy| > 0.45: it is still travelling to the target), the angle between the predicted and the expert's xy
move. A model that has not learned to locate the target scores ~90 degrees (median of a random direction), one
that predicts xy = 0 has an xy error near 0.64 on those frames. Prints one table, writes JSON
(benchmarks/results/perception.json by default). Figures in benchmarks/README.md, "Basis ablations".
"""

from __future__ import annotations

import argparse

if not __package__:
    import common  # noqa: F401  (run as a file: importing it puts the repository root on sys.path)

import numpy as np

from benchmarks.common import RESULTS_DIR, comma_separated, write_json

FULL_SPEED = 0.45  # |xy| of a reported action above which the expert is still travelling (gains are >= 0.6)


def direction_errors(predicted: np.ndarray, expert: np.ndarray) -> np.ndarray:
    """Angles in degrees (M,) between predicted and expert xy moves, both (M, 2)."""
    difference = np.arctan2(predicted[:, 1], predicted[:, 0]) - np.arctan2(expert[:, 1], expert[:, 0])
    return np.degrees(np.abs(np.angle(np.exp(1j * difference))))


def lab_perception(run, name: str, samples: int, seed: int) -> dict:
    """Per-dimension val L1 (7,), travel-frame xy L1 and direction error quantiles of one lab."""
    from mosvla_jax.data.loading import load_split
    from mosvla_jax.evaluation.l1_table import LabBasis
    from mosvla_jax.skills import combine, solve_coefficients

    train = load_split(run.config, [name], "train")[0]
    val = load_split(run.config, [name], "val")[0]
    lab = LabBasis.compute(run, train, val)
    if run.method == "mos_vla":
        rows = np.random.default_rng(seed).choice(len(train), min(samples, len(train)), replace=False)
        alpha = np.asarray(solve_coefficients(lab.train_basis[rows][None], train.actions[rows][None]).coefficients)[0]
    else:
        alpha = np.ones(lab.train_basis.shape[1], np.float32)
    predicted = np.asarray(combine(alpha, lab.val_basis))
    error = np.abs(predicted - lab.val_actions)
    travel = np.linalg.norm(lab.val_actions[:, :2], axis=1) > FULL_SPEED
    angles = direction_errors(predicted[travel, :2], lab.val_actions[travel, :2])
    return {
        "l1": float(error.mean()),
        "l1_per_dim": error.mean(0).round(4).tolist(),
        "travel_frames": int(travel.sum()),
        "travel_xy_l1": float(error[travel, :2].mean()),
        "direction_median_deg": float(np.median(angles)),
        "direction_p90_deg": float(np.percentile(angles, 90)),
    }


def main() -> None:
    """Score every chosen lab of one run; print the table and write the JSON."""
    from mosvla_jax.data.loading import dataset_names
    from mosvla_jax.policy import MoSVLAPolicy

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", required=True, help="a trained run (MoS-VLA or baseline)")
    parser.add_argument("--labs", default="", help="comma-separated labs (default: every lab of the run)")
    parser.add_argument("--samples", type=int, default=512, help="training samples for the coefficient fit")
    parser.add_argument("--output", default=str(RESULTS_DIR / "perception.json"))
    args = parser.parse_args()
    run = MoSVLAPolicy.load(args.workdir)
    names = comma_separated(args.labs) or dataset_names(run.config.data)
    results = {name: lab_perception(run, name, args.samples, run.config.seed) for name in names}
    print(f"{args.workdir} ({run.method}), coefficients from {args.samples} samples")
    print("| lab | val L1 | L1 x, y, z, gripper | travel xy L1 | direction error median / p90 (deg) |")
    print("|---|---:|---|---:|---:|")
    for name, r in results.items():
        dims = r["l1_per_dim"]
        print(
            f"| {name} | {r['l1']:.3f} | {dims[0]:.2f}, {dims[1]:.2f}, {dims[2]:.2f}, {dims[6]:.2f} | "
            f"{r['travel_xy_l1']:.2f} | {r['direction_median_deg']:.0f} / {r['direction_p90_deg']:.0f} |"
        )
    write_json(args.output, {"workdir": args.workdir, "labs": results}, indent=1)


if __name__ == "__main__":
    main()
