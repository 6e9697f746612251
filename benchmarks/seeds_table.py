"""The issue-11 target table for several training seeds, from the eval folders `make seeds` writes.

    make seeds SEEDS="0 1 2"                 # trains and evaluates each seed (about 10 min each on 2 cores)
    python benchmarks/seeds_table.py runs/seeds/0/eval runs/seeds/1/eval runs/seeds/2/eval
    python benchmarks/seeds_table.py --fit lad runs/tiny/eval   # the numbers of another fit than eval.fit

Prints one line per eval folder and writes benchmarks/results/seeds.json: the mean median-L1 of the training
labs and of each in-span held-out lab (one-shot, 512 samples, baseline), the ratios the issue targets, the
one-shot residuals and unexplained shares (the span diagnostic), and the closed-loop success of each method on
the in-span held-out labs.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

if not __package__:
    import common  # noqa: F401  (run as a file: importing it puts the repository root on sys.path)

import numpy as np

from benchmarks.common import IN_SPAN, RESULTS_DIR, write_json
from configs import tiny


def summarise(eval_dir: Path, fit: str) -> dict[str, float]:
    """The target numbers of one evaluation folder (results.csv and closed_loop.csv) for the rows of `fit`
    (closed loop acts with the runs' own eval.fit whatever `fit` is)."""
    rows = list(csv.DictReader((eval_dir / "results.csv").open()))
    fits = {r["fit"] for r in rows} - {"none"}
    if fit not in fits:
        raise SystemExit(
            f"error: {eval_dir}/results.csv has no rows of fit {fit!r} (it has {sorted(fits)}); "
            "pass one of those with --fit"
        )
    l1 = {(r["dataset"], r["calibration"]): float(r["l1"]) for r in rows if r["fit"] in (fit, "none")}
    one_shot = [r for r in rows if r["fit"] == fit and r["calibration"] == "one_shot"]
    residual = {r["dataset"]: float(r["relative_residual"]) for r in one_shot}
    # the span diagnostic (folders written before it existed have no unexplained column), of one demonstration
    # and of 512 samples: one straight demonstration cannot show a reflection, many samples can
    unexplained = {
        (r["dataset"], r["calibration"]): float(r.get("unexplained") or "nan")
        for r in rows
        if r["fit"] == fit and r["calibration"] in ("one_shot", "samples512")
    }
    train = sorted({r["dataset"] for r in rows if r["held_out"] == "false"})
    out = {
        "train_one_shot": np.mean([l1[(n, "one_shot")] for n in train]),
        "train_samples512": np.mean([l1[(n, "samples512")] for n in train]),
        "train_baseline": np.mean([l1[(n, "none")] for n in train]),
    }
    out["train_one_shot_over_512"] = out["train_one_shot"] / out["train_samples512"]
    for name in IN_SPAN:
        out[f"{name}_one_shot_over_baseline"] = l1[(name, "one_shot")] / l1[(name, "none")]
        out[f"{name}_512_over_baseline"] = l1[(name, "samples512")] / l1[(name, "none")]
        out[f"{name}_residual"] = residual[name]
    out["heldout_mirror_residual"] = residual["heldout_mirror"]
    for calibration in ("one_shot", "samples512"):
        for name in (*IN_SPAN, "heldout_mirror"):
            out[f"{name}_unexplained_{calibration}"] = unexplained[(name, calibration)]
        out[f"train_unexplained_{calibration}_max"] = max(unexplained[(n, calibration)] for n in train)
    loop_path = eval_dir / "closed_loop.csv"
    if loop_path.exists():
        loop = [r for r in csv.DictReader(loop_path.open()) if r["dataset"] in IN_SPAN]
        for method, calibration in sorted({(r["method"], r["calibration"]) for r in loop}):
            rates = [float(r["success_rate"]) for r in loop if (r["method"], r["calibration"]) == (method, calibration)]
            out[f"closed_loop_{method}_{calibration}"] = float(np.mean(rates))
    return {k: float(v) for k, v in out.items()}


def main() -> None:
    """Summarise each folder given on the command line; print a markdown table and write the JSON."""
    args = sys.argv[1:]
    fit = str(tiny.get_config("mos_vla").eval.fit)  # the fit make run reports
    if args[:1] == ["--fit"] and len(args) > 1:
        fit, args = args[1], args[2:]
    folders = [Path(p) for p in args]
    if not folders or not all((f / "results.csv").exists() for f in folders):
        raise SystemExit("error: pass eval folders holding results.csv (written by `make seeds` or `make run`)")
    table = {str(f): summarise(f, fit) for f in folders}
    keys = list(next(iter(table.values())))
    print("| metric | " + " | ".join(table) + " |")
    print("|---|" + "---|" * len(table))
    for key in keys:
        print(f"| {key} | " + " | ".join(f"{t.get(key, float('nan')):.3f}" for t in table.values()) + " |")
    write_json(RESULTS_DIR / "seeds.json", table, indent=1)


if __name__ == "__main__":
    main()
