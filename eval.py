"""Evaluate trained runs: fit coefficients per lab, score the val split, write results.csv / .md / .png.

python eval.py --workdirs runs/tiny/mos_vla,runs/tiny/baseline               # sample sets (64, 512)
python eval.py --workdirs runs/tiny/mos_vla --one-shot                       # 1, 2, 4, 8 demonstrations
python eval.py --workdirs runs/tiny/mos_vla,runs/tiny/baseline --calibration both --closed_loop
"""

from pathlib import Path

from absl import app, flags

from mosvla_jax.cli import output_folder, parse_flags, run_main
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.evaluation.arguments import check_evaluation_arguments

flags.DEFINE_list("workdirs", ["runs/tiny/mos_vla", "runs/tiny/baseline"], "Run directories to evaluate.")
flags.DEFINE_enum(
    "calibration",
    "samples",
    ["samples", "one_shot", "both"],
    "How MoS-VLA fits coefficients per lab: eval.sample_counts random training samples, "
    "eval.demo_counts whole demonstrations of one task, or both.",
)
flags.DEFINE_bool("one_shot", False, "Shorthand for --calibration one_shot.")
flags.DEFINE_bool(
    "closed_loop",
    False,
    "Also act in the generated world (needs --calibration both or one_shot): "
    "expert, baseline, MoS-VLA one-shot and with the largest sample set, eval.closed_loop_episodes "
    "per lab and task; writes closed_loop.csv and closed_loop.png. Runs of configs/robosuite.py act in "
    "robosuite instead (expert, baseline, MoS-VLA adapted to one demonstration per episode, judged by "
    "_check_success()) and also write table1.md, table1.csv, table1.png and table1_filmstrip.png.",
)
flags.DEFINE_list("datasets", None, "Labs to evaluate (default: all labs of the config).")
flags.DEFINE_string("data_dir", None, "Override the data_dir the runs were trained with.")
flags.DEFINE_string(
    "openvla",
    None,
    "A converted OpenVLA checkpoint (python -m mosvla_jax.convert.openvla): adds its predict_action rows on "
    "the same val frames, in the runs' action space (README, 'The L1 table at OXE scale').",
)
flags.DEFINE_enum(
    "source",
    None,
    ["memory", "stream"],
    "How splits are read (default: each run's config.data.source): held in memory, every frame forwarded, or "
    "streamed, only the calibration draws' frames and eval.max_val_samples val frames decoded (bounded "
    "memory at Open X-Embodiment scale). Both score the same seeded frames.",
)
flags.DEFINE_string("output_dir", None, "Where results go (default: <parent of first workdir>/eval).")


def main(argv: list[str]) -> None:
    """Evaluate, write the report, print the table and where everything went."""
    del argv
    f = flags.FLAGS
    workdirs = [w for w in f.workdirs if w.strip()]
    if not workdirs:
        raise InvalidInputError(
            "--workdirs names no run; pass one or more run folders, e.g. --workdirs runs/tiny/mos_vla"
        )
    calibration = "one_shot" if f.one_shot else f.calibration
    calibrations = ("samples", "one_shot") if calibration == "both" else (calibration,)
    check_evaluation_arguments(calibrations, f.closed_loop, f.source)  # at once, before jax and TensorFlow load
    output_dir = output_folder(f.output_dir or Path(workdirs[0]).parent / "eval", "output_dir")  # before the work
    from mosvla_jax.evaluation.closed_loop import closed_loop_markdown
    from mosvla_jax.evaluation.evaluate import evaluate_runs
    from mosvla_jax.evaluation.report import main_rows, markdown_table, write_report

    result = evaluate_runs(workdirs, calibrations, f.datasets, f.data_dir, closed_loop=f.closed_loop, source=f.source)
    fit = result.fit
    paths = write_report(result.rows, output_dir, fit, result.closed_loop, result.rollouts, result.weights)
    print(f"\nMean L1 action error on the val split (lower is better; median over draws, fit {fit})\n")
    print(markdown_table(main_rows(result.rows, fit)))
    if result.closed_loop:
        print("\nClosed-loop success\n")
        print(closed_loop_markdown(result.closed_loop))
    print(f"\ncheckpoints: {', '.join(str(Path(w) / 'checkpoints') for w in workdirs)}")
    print(f"tables: {paths['csv']} and {paths['markdown']}\nplots: {paths['plot']}, {paths['calibration_plot']}")
    if "filmstrip" in paths:
        print(f"closed loop: {paths['closed_loop_csv']}, filmstrip {paths['filmstrip']}")
    if result.one_shot_fits:  # the closed loop acted in robosuite: the paper's Table 1
        from mosvla_jax.evaluation.table1 import span_table, write_table1

        table1 = write_table1(
            result.closed_loop, result.rollouts, result.one_shot_fits, main_rows(result.rows, fit), output_dir
        )
        print("\nThe span diagnostic of the one-shot fits\n")
        print(span_table(result.one_shot_fits))
        print(f"\nTable 1: {table1['table1.md']}, {table1['table1.csv']}, {table1['table1.png']}")


if __name__ == "__main__":
    app.run(run_main(main), flags_parser=parse_flags)
