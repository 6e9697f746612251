"""Evaluate trained runs: fit coefficients per lab, score the val split, write results.csv / .md / .png.

    python eval.py --workdirs runs/tiny/mos_vla,runs/tiny/baseline               # 512 training samples
    python eval.py --workdirs runs/tiny/mos_vla --one-shot                       # one demonstration
    python eval.py --workdirs runs/tiny/mos_vla,runs/tiny/baseline --calibration both
"""

from pathlib import Path

from absl import app, flags

from mosvla_jax.cli import parse_flags, run_main

flags.DEFINE_list("workdirs", ["runs/tiny/mos_vla", "runs/tiny/baseline"], "Run directories to evaluate.")
flags.DEFINE_enum("calibration", "samples", ["samples", "one_shot", "both"],
                  "How MoS-VLA fits coefficients per lab: eval.num_calib random training samples, one "
                  "training trajectory, or both.")
flags.DEFINE_bool("one_shot", False, "Shorthand for --calibration one_shot.")
flags.DEFINE_list("datasets", None, "Labs to evaluate (default: all labs of the config).")
flags.DEFINE_string("data_dir", None, "Override the data_dir the runs were trained with.")
flags.DEFINE_string("output_dir", None, "Where results go (default: <parent of first workdir>/eval).")


def main(argv: list[str]) -> None:
    """Evaluate, write the report, print the table and where everything went."""
    del argv
    from mosvla_jax.evaluation.evaluate import evaluate_runs
    from mosvla_jax.evaluation.report import markdown_table, write_report

    f = flags.FLAGS
    calibration = "one_shot" if f.one_shot else f.calibration
    calibrations = ("samples", "one_shot") if calibration == "both" else (calibration,)
    rows = evaluate_runs(f.workdirs, calibrations, f.datasets, f.data_dir)
    output_dir = Path(f.output_dir or Path(f.workdirs[0]).parent / "eval")
    paths = write_report(rows, output_dir)
    print("\nMean L1 action error on the val split (lower is better)\n")
    print(markdown_table(rows))
    print(f"\ncheckpoints: {', '.join(str(Path(w) / 'checkpoints') for w in f.workdirs)}")
    print(f"table: {paths['csv']} and {paths['markdown']}\nplot: {paths['plot']}")


if __name__ == "__main__":
    app.run(run_main(main), flags_parser=parse_flags)
