"""Evaluate trained runs on every lab (training and held out): L1 per calibration set and fit, and closed loop."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from tqdm import tqdm

from mosvla_jax.data.frame_set import FrameSet
from mosvla_jax.data.loading import check_dataset_names, dataset_names, load_split
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.evaluation.adaptation import CalibrationSet, calibration_sets, draw_count
from mosvla_jax.evaluation.arguments import CALIBRATIONS, check_evaluation_arguments
from mosvla_jax.evaluation.closed_loop import ClosedLoopRow, Rollouts
from mosvla_jax.evaluation.closed_loop_eval import closed_loop_demo_draws, closed_loop_for_lab
from mosvla_jax.evaluation.l1_table import LabBasis, ResultRow, adapt, baseline_row, result_row
from mosvla_jax.evaluation.openvla_rows import openvla_row
from mosvla_jax.evaluation.robosuite_closed_loop import OneShotFits, robosuite_closed_loop
from mosvla_jax.policy import MoSVLAPolicy
from mosvla_jax.policy.openvla import PretrainedPolicy


@dataclasses.dataclass
class Evaluation:
    """rows: results.csv lines; closed_loop: closed_loop.csv lines (empty when not run); rollouts: {dataset:
    {method label: Rollouts per task}} of the labs whose frames were recorded (for the filmstrip)."""

    rows: list[ResultRow]
    closed_loop: list[ClosedLoopRow]
    rollouts: dict[str, dict[str, list[Rollouts]]]
    fit: str  # the main fit (config.eval.fit of the MoS-VLA run; "lad" without one)
    weights: dict[str, float] = dataclasses.field(default_factory=dict)  # mixture weight of each dataset
    # robosuite closed loop only: {(setting, task): the one-shot fits of its episodes (the span diagnostic)}
    one_shot_fits: dict[tuple[str, str], OneShotFits] = dataclasses.field(default_factory=dict)


def run_labels(methods: list[str], workdirs: list[str | Path]) -> list[str]:
    """One label per run for the tables: its method, or "method:workdir" for methods that several runs share.

    Raises:
      InvalidInputError if a workdir is given twice.
    """
    paths = [str(Path(w)) for w in workdirs]
    repeated = sorted({p for p in paths if paths.count(p) > 1})
    if repeated:
        raise InvalidInputError(f"--workdirs names {repeated} more than once; give each run once")
    return [m if methods.count(m) == 1 else f"{m}:{p}" for m, p in zip(methods, paths, strict=True)]


def evaluate_runs(
    workdirs: list[str | Path],
    calibrations: tuple[str, ...] = CALIBRATIONS,
    datasets: list[str] | None = None,
    data_dir: str | None = None,
    closed_loop: bool = False,
    source: str | None = None,
    openvla: str | Path | None = None,
) -> Evaluation:
    """Score each run on each dataset.

    MoS-VLA: every calibration set of `config.eval` (demonstration sets if "one_shot" is in `calibrations`,
    sample sets if "samples" is), `eval.draws` draws each, fitted with `eval.fit` and, as ablations, with each
    of `eval.ablation_fits`. The baseline: one row per dataset. With `closed_loop`, every method also acts in
    the generated world on every lab (`eval.closed_loop_episodes` per task); the held-out labs are recorded.

    Args:
      workdirs: run directories holding checkpoints. Runs that share a method are told apart by the "run"
        column (`run_labels`); closed loop acts with the first MoS-VLA and the first baseline run.
      datasets: lab names to evaluate (default: every lab of the first run's config); data_dir overrides the
        runs' data_dir.
      source: "memory" holds each split in memory and forwards every frame; "stream" reads only the frames the
        calibration draws pick and the scored val frames (`eval.max_val_samples`), so memory stays bounded at
        Open X-Embodiment scale; both score the same seeded frames. Default: each run's `config.data.source`.
      openvla: a converted OpenVLA checkpoint (mosvla_jax.convert.openvla): adds one "openvla" row per dataset,
        its predict_action on the same scored val frames, in the first run's action space (openvla_rows).
    """
    check_evaluation_arguments(calibrations, closed_loop, source)
    runs = [MoSVLAPolicy.load(w, data_dir=data_dir) for w in workdirs]
    labels = run_labels([r.method for r in runs], workdirs)
    data_config = runs[0].config.data
    names = datasets or dataset_names(data_config)
    check_dataset_names(data_config, names)
    cache: dict[tuple, FrameSet] = {}

    def frames(run: MoSVLAPolicy, name: str, split: str) -> FrameSet:
        # every data setting can change the frames read (units, tokens, skipped records), so all of them key it
        key = (run.config.data.to_json(sort_keys=True), name, split, run.config.model.image_size)
        if key not in cache:
            cache[key] = load_split(run.config, [name], split)[0]
        return cache[key]

    mos = next((r for r in runs if r.method == "mos_vla"), None)
    baseline = next((r for r in runs if r.method != "mos_vla"), None)
    loop_run = mos or baseline
    assert loop_run is not None  # runs is not empty (runs[0] was read above)
    loop_config = loop_run.config
    # a config of simulator settings (configs/robosuite.py) acts in that simulator, the others in the generated world
    in_robosuite = loop_config.data.generator.get("simulator", "") == "robosuite"
    rows, loop_rows, recorded = [], [], {}
    pretrained = PretrainedPolicy.load(openvla) if openvla is not None else None

    def lab_basis(run: MoSVLAPolicy, name: str, sets: list[CalibrationSet]) -> LabBasis:
        if (source or run.config.data.source) == "memory":
            return LabBasis.compute(run, frames(run, name, "train"), frames(run, name, "val"))
        ev = run.config.eval
        plan = [(calibration, draw_count(calibration, ev)) for calibration in sets]
        if closed_loop and run is mos and not in_robosuite:
            plan.append((CalibrationSet(demos=1), closed_loop_demo_draws(loop_config)))
        return LabBasis.stream(run, name, plan)

    for name in tqdm(names, desc="evaluate", unit="dataset"):
        held_out = bool(data_config.datasets[name].held_out)
        adapted, mos_lab = {}, None
        for run, label in zip(runs, labels, strict=True):
            ev = run.config.eval
            sets = (
                calibration_sets(
                    tuple(ev.demo_counts) if "one_shot" in calibrations else (),
                    tuple(ev.sample_counts) if "samples" in calibrations else (),
                )
                if run.method == "mos_vla"
                else []
            )
            lab = lab_basis(run, name, sets)
            if run is mos:
                mos_lab = lab
            if run.method != "mos_vla":
                rows.append(dataclasses.replace(baseline_row(run, name, held_out, lab), run=label))
                continue
            for fit in dict.fromkeys((ev.fit, *ev.ablation_fits)):
                for calibration in sets:
                    result = adapt(run, lab, calibration, fit, draw_count(calibration, ev))
                    rows.append(dataclasses.replace(result_row(name, held_out, run.method, result), run=label))
                    if fit == ev.fit and run is mos:
                        adapted[calibration.name] = result
        if pretrained is not None:
            rows.append(openvla_row(pretrained, loop_config, name, held_out, int(loop_config.eval.batch_size)))
        if closed_loop and "one_shot" in adapted and not in_robosuite:
            # adapted is filled only by the MoS-VLA run
            assert mos is not None
            assert mos_lab is not None
            largest = max(
                (a for a in adapted.values() if a.calibration.samples),
                default=None,
                key=lambda a: a.calibration.samples,
            )
            samples = None if largest is None else (largest.calibration.name, largest.alphas[0])
            demos = adapt(
                mos, mos_lab, CalibrationSet(demos=1), mos.config.eval.fit, closed_loop_demo_draws(loop_config)
            )  # one demonstration per episode
            lab_rows, rollouts = closed_loop_for_lab(
                name,
                held_out,
                loop_config,
                mos,
                baseline,
                (demos.alphas, demos.tasks),
                samples,
                record=held_out,
            )
            loop_rows += lab_rows
            if held_out:
                recorded[name] = rollouts
    fits = {}
    if closed_loop and in_robosuite:
        run_dirs = {id(r): str(w) for r, w in zip(runs, workdirs, strict=True)}
        loop_dirs = (run_dirs[id(mos)] if mos else None, run_dirs[id(baseline)] if baseline else None)
        loop_rows, recorded, fits = robosuite_closed_loop(loop_config, mos, baseline, workdirs=loop_dirs)
    weights = {n: float(entry.weight) for n, entry in data_config.datasets.items()}
    fit = mos.config.eval.fit if mos is not None else "lad"
    return Evaluation(rows, loop_rows, recorded, fit, weights, fits)
