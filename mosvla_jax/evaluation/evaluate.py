"""Evaluate trained runs on every lab (training and held out) and collect the result rows."""

from __future__ import annotations

from pathlib import Path

from tqdm import tqdm

from mosvla_jax.data.frames import FrameSet
from mosvla_jax.evaluation.l1_table import CALIBRATIONS, ResultRow, evaluate_dataset
from mosvla_jax.evaluation.trained_run import load_trained_run
from mosvla_jax.training.lab_data import check_dataset_names, lab_names, load_split


def evaluate_runs(workdirs: list[str | Path], calibrations: tuple[str, ...] = ("samples",),
                  datasets: list[str] | None = None, data_dir: str | None = None) -> list[ResultRow]:
    """Score each run on each dataset: MoS-VLA once per calibration, the baseline once.

    Args:
      workdirs: run directories holding checkpoints; calibrations: subset of ("samples", "one_shot").
      datasets: lab names to evaluate (default: every lab of the first run's config).
      data_dir: overrides the runs' data_dir.
    Returns:
      One ResultRow per (run, dataset, calibration).
    """
    for calibration in calibrations:
        if calibration not in CALIBRATIONS:
            raise ValueError(f"unknown calibration {calibration!r}; choose from {CALIBRATIONS}")
    runs = [load_trained_run(w, data_dir=data_dir) for w in workdirs]
    data_config = runs[0].config.data
    names = datasets or lab_names(data_config)
    check_dataset_names(data_config, names)
    cache: dict[tuple, FrameSet] = {}

    def frames(run, name: str, split: str) -> FrameSet:
        key = (run.config.data.data_dir, name, split, run.config.model.image_size, run.config.data.max_prompt_tokens)
        if key not in cache:
            cache[key] = load_split(run.config, [name], split)[0]
        return cache[key]

    jobs = [(run, name, cal) for run in runs for name in names
            for cal in (calibrations if run.method == "mos_vla" else calibrations[:1])]
    rows = []
    for run, name, calibration in tqdm(jobs, desc="evaluate", unit="dataset"):
        held_out = bool(run.config.data.labs[name].held_out)
        rows.append(evaluate_dataset(run, name, held_out, frames(run, name, "train"), frames(run, name, "val"),
                                     calibration))
    return rows
