"""Cheaper calibration schemes against the paper's: what each costs in training time and in L1 (issue 15).

    python benchmarks/calibration_schemes.py [--schemes paper,stagger4,...] [--seed 0]
        [--workdir runs/calibration_schemes] [--output benchmarks/results/calibration.json]

Every scheme trains the default run (configs/tiny.py, MoS-VLA) with the same seed and steps. The first
`calibration.one_hot_warmup_steps` steps are the same for all of them (the table is the identity and nothing is
fitted), so they are trained once, with the paper's buffers, and every scheme resumes that checkpoint
(`train.allow_config_change`) for the calibrated steps. A resumed run is exact, so each row is the run that
scheme would train from scratch; its first fit after the warm-up refits every dataset on the fixed buffers, as a
fresh run's does.

Per scheme: the calibration share of the calibrated steps' wall time (`calibration_seconds / loop_seconds` of
the resumed run) and of the whole run's, and the evaluation's L1 (eval.fit, the reported fit): the mean over the
training labs with 512 samples, and over the held-out labs with 512 samples and one-shot (median over the
draws per lab). Writes `calibration.json`, a table, and a plot of held-out L1 against calibration share.
A scheme whose workdir already holds its finished run and `scheme.json` is not trained again.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path
from typing import Any

if not __package__:
    import common  # noqa: F401  (run as a file: importing it puts the repository root on sys.path)

import numpy as np
from ml_collections import ConfigDict

from benchmarks.common import RESULTS_DIR, comma_separated, display_path, machine_info, write_json
from configs.tiny import get_config

REFERENCE = "paper"
PAPER = {
    "calibration.every": 16,
    "calibration.buffer_size": 512,
    "calibration.samples": "buffers",
    "calibration.stagger": 1,
    "calibration.solver": "highs",
}
# name -> config overrides on configs/tiny.py (mos_vla); each is described in SCHEME_NOTES
SCHEMES: dict[str, dict[str, Any]] = {
    "paper": PAPER,
    "every32_buffer256": {**PAPER, "calibration.every": 32, "calibration.buffer_size": 256},
    "every64": {**PAPER, "calibration.every": 64},
    "stagger4": {**PAPER, "calibration.stagger": 4},
    "stagger8": {**PAPER, "calibration.stagger": 8},
    "recent": {**PAPER, "calibration.samples": "recent", "calibration.max_age": 64},
    "recent_stagger2": {**PAPER, "calibration.samples": "recent", "calibration.max_age": 64, "calibration.stagger": 2},
    "recent_stagger4": {**PAPER, "calibration.samples": "recent", "calibration.max_age": 64, "calibration.stagger": 4},
    "irls": {**PAPER, "calibration.solver": "irls"},
    "recent_irls": {**PAPER, "calibration.samples": "recent", "calibration.max_age": 64, "calibration.solver": "irls"},
}
SCHEME_NOTES = {
    "paper": "every dataset's 512 fixed samples forwarded and refitted every 16 steps",
    "every32_buffer256": "256 fixed samples, every 32 steps (make run's schedule before issue 15)",
    "every64": "the paper's fit, every 64 steps",
    "stagger4": "every 16 steps, a quarter of the datasets in turn (each every 64)",
    "stagger8": "every 16 steps, an eighth of the datasets in turn (each every 128)",
    "recent": "every 16 steps, on the training forwards' pairs of the last 64 steps (no forward)",
    "recent_stagger2": "recent pairs, half of the datasets every 16 steps",
    "recent_stagger4": "recent pairs, a quarter of the datasets every 16 steps",
    "irls": "the paper's buffers and schedule, solved by the warm-started IRLS instead of HiGHS",
    "recent_irls": "recent pairs every 16 steps, solved by the warm-started IRLS (5 iterations from the table)",
}
SAMPLES = "samples512"


def scheme_config(overrides: dict[str, Any], workdir: Path, seed: int) -> ConfigDict:
    """configs/tiny.py (mos_vla) with `seed`, `workdir` and the scheme's overrides {"a.b": value}."""
    config = get_config("mos_vla")
    config.seed, config.workdir = seed, str(workdir)
    for key, value in overrides.items():
        section, field = key.split(".")
        config[section][field] = value
    return config


def warmup_run(workdir: Path, seed: int) -> tuple[Path, float]:
    """The one-hot warm-up every scheme shares, trained once into `workdir` (the paper's buffers); returns the
    workdir and its train-loop seconds (0 when it was there already)."""
    from mosvla_jax.training import checkpoints
    from mosvla_jax.training.loop import train

    config = scheme_config(PAPER, workdir, seed)
    steps = int(config.calibration.one_hot_warmup_steps)
    config.train.steps = steps
    if checkpoints.latest_step(workdir) == steps:
        record = workdir / "warmup.json"
        return workdir, json.loads(record.read_text())["loop_seconds"] if record.exists() else 0.0
    summary = train(config)
    (workdir / "warmup.json").write_text(json.dumps({"loop_seconds": summary["loop_seconds"]}))
    return workdir, float(summary["loop_seconds"])


def lab_means(rows: list[Any], fit: str) -> dict[str, float]:
    """Mean over labs of the median L1: training labs with 512 samples, held-out labs with 512 and one-shot."""

    def mean(held_out: bool, calibration: str) -> float:
        values = [r.l1 for r in rows if r.held_out == held_out and r.calibration == calibration and r.fit == fit]
        if not values:
            raise ValueError(f"no {calibration} rows with fit {fit!r} (held_out={held_out}) in the evaluation")
        return float(np.mean(values))

    return {
        "train_l1_512": mean(False, SAMPLES),
        "heldout_l1_512": mean(True, SAMPLES),
        "heldout_l1_one_shot": mean(True, "one_shot"),
    }


def run_scheme(name: str, warmup: Path, root: Path, seed: int, warmup_seconds: float) -> dict[str, Any]:
    """Train scheme `name` from the warm-up checkpoint to the default steps, evaluate it, and return its row of
    calibration.json (kept in <root>/<name>/scheme.json)."""
    from mosvla_jax.evaluation.evaluate import evaluate_runs
    from mosvla_jax.training import checkpoints
    from mosvla_jax.training.loop import train

    workdir = root / name
    record = workdir / "scheme.json"
    config = scheme_config(SCHEMES[name], workdir, seed)
    if record.exists() and checkpoints.latest_step(workdir) == config.train.steps:  # measured before
        return {**json.loads(record.read_text()), "overrides": SCHEMES[name], "note": SCHEME_NOTES[name]}
    if workdir.exists():
        shutil.rmtree(workdir)
    shutil.copytree(checkpoints.checkpoint_dir(warmup), checkpoints.checkpoint_dir(workdir))
    config.train.allow_config_change = True
    summary = train(config)
    if summary["resumed_from"] != config.calibration.one_hot_warmup_steps:
        raise RuntimeError(f"scheme {name} did not resume the warm-up checkpoint: {summary['resumed_from']}")
    evaluation = evaluate_runs([workdir], ("samples", "one_shot"))
    loop, calibration = float(summary["loop_seconds"]), float(summary["calibration_seconds"])
    row = {
        "calibration_share": calibration / loop,
        **lab_means(evaluation.rows, evaluation.fit),
        "wall_seconds": loop,
        "calibration_seconds": calibration,
        "run_calibration_share": calibration / (loop + warmup_seconds) if warmup_seconds else float("nan"),
        "fit": evaluation.fit,
        "overrides": SCHEMES[name],
        "note": SCHEME_NOTES[name],
    }
    record.write_text(json.dumps(row, indent=2))
    return row


def relative(value: float, reference: float) -> str:
    """`value` against `reference` in percent, signed."""
    return f"{100.0 * (value / reference - 1.0):+.1f}%"


def print_table(schemes: dict[str, dict[str, Any]]) -> None:
    """One line per scheme: shares, wall time and the three L1s with their change against the reference."""
    ref = schemes.get(REFERENCE)
    print(
        f"\n{'scheme':16s} {'share':>6s} {'run':>6s} {'wall s':>7s} {'train 512':>16s} {'held-out 512':>16s} "
        f"{'held-out 1-shot':>16s}"
    )
    for name, row in schemes.items():
        cells = []
        for key in ("train_l1_512", "heldout_l1_512", "heldout_l1_one_shot"):
            change = relative(row[key], ref[key]) if ref is not None else ""
            cells.append(f"{row[key]:.4f} {change:>7s}")
        print(
            f"{name:16s} {row['calibration_share']:6.1%} {row['run_calibration_share']:6.1%} "
            f"{row['wall_seconds']:7.1f} {cells[0]:>16s} {cells[1]:>16s} {cells[2]:>16s}"
        )


def plot(schemes: dict[str, dict[str, Any]], path: Path) -> None:
    """Held-out L1 (512 samples and one-shot) against the calibrated steps' calibration share, one point per
    scheme, with the 10% share target."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharex=True)
    for ax, key, title in (
        (axes[0], "heldout_l1_512", "held-out labs, 512 samples"),
        (axes[1], "heldout_l1_one_shot", "held-out labs, one demonstration"),
    ):
        for name, row in schemes.items():
            ax.scatter(100 * row["calibration_share"], row[key], color="C3" if name == REFERENCE else "C0")
            ax.annotate(
                name, (100 * row["calibration_share"], row[key]), fontsize=8, xytext=(4, 3), textcoords="offset points"
            )
        if REFERENCE in schemes:
            ax.axhline(schemes[REFERENCE][key] * 1.03, color="C3", lw=0.8, ls="--", label="paper's L1 + 3%")
        ax.axvline(10, color="grey", lw=0.8, ls=":", label="10% share")
        ax.set_title(title)
        ax.set_xlabel("calibration share of the calibrated steps (%)")
        ax.set_ylabel("mean L1 (lower is better)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the ablation; returns what it wrote to --output."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--schemes", default=",".join(SCHEMES), help=f"comma list of {list(SCHEMES)}")
    parser.add_argument("--seed", type=int, default=0, help="training seed of every scheme")
    parser.add_argument("--workdir", default="runs/calibration_schemes", help="warm-up and per-scheme runs")
    parser.add_argument("--output", default=str(RESULTS_DIR / "calibration.json"))
    args = parser.parse_args(argv)
    names = comma_separated(args.schemes)
    unknown = [n for n in names if n not in SCHEMES]
    if unknown:
        parser.error(f"unknown --schemes {unknown}; choose from {list(SCHEMES)}")
    root = Path(args.workdir)
    warmup, warmup_seconds = warmup_run(root / "warmup", args.seed)
    schemes = {name: run_scheme(name, warmup, root, args.seed, warmup_seconds) for name in names}
    print_table(schemes)
    result = {"reference": REFERENCE, "schemes": schemes, "seed": args.seed, "machine": machine_info()}
    output = Path(args.output)
    write_json(output, result)
    plot(schemes, output.with_suffix(".png"))
    print(f"plot: {display_path(output.with_suffix('.png'))}")
    return result


if __name__ == "__main__":
    main()
