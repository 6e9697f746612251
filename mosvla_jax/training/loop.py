"""The training loop: data, state, periodic coefficient calibration, train steps, logs and checkpoints."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
from ml_collections import ConfigDict
from tqdm import tqdm

from mosvla_jax.data.tf_setup import tf
from mosvla_jax.errors import TrainingDivergedError
from mosvla_jax.training import checkpoints, distributed
from mosvla_jax.training.calibrators import CoefficientTable, make_calibrator
from mosvla_jax.training.config_changes import check_resume_config
from mosvla_jax.training.config_checks import unwritable_workdir_error, validate_against_devices, validate_config
from mosvla_jax.training.data_source import TrainingData, make_training_data
from mosvla_jax.training.monitoring import DivergenceGuard, IntervalMetrics
from mosvla_jax.training.sharding import batch_sharding, make_mesh, replicated, shard_batch, state_shardings
from mosvla_jax.training.state import TrainState, abstract_train_state, create_train_state, learning_rate_schedule
from mosvla_jax.training.step import make_train_step
from mosvla_jax.training.workdir_lock import WorkdirLock


def uses_coefficients(config: ConfigDict) -> bool:
    """True for MoS-VLA (basis head + calibrated coefficients), False for the single-head baseline."""
    return config.method == "mos_vla"


def train(
    config: ConfigDict,
    data: TrainingData | None = None,
    log_callback: Callable[[int, dict[str, float]], None] | None = None,
) -> dict[str, Any]:
    """Train `config.method` on the config's training labs; resume from `config.workdir` if it has a checkpoint.

    `log_callback(step, metrics)`, when given, receives every logged metrics line (benchmarks record curves).

    `data` replaces the source `config.data.source` names (any `TrainingData`; its `process_local` attribute,
    default False, says whether batch(step) is this process's rows rather than the global batch).

    Returns:
      {"workdir", "step", "final_metrics" (last logged metrics), "checkpoint_dir", "calibration_seconds",
       "total_seconds", "loop_seconds" (the train loop's, without set-up)},
      and "already_complete": True when the workdir's checkpoint had reached
      config.train.steps (nothing trained); "resumed_from": the restored step (None for a fresh run).
    Raises:
      InvalidInputError for a bad config value or an unwritable workdir; WorkdirLockedError while another run
      trains in the workdir; ConfigMismatchError when resuming with another config; CheckpointError when no
      checkpoint restores or a save fails; TrainingDivergedError.
    """
    start_time = time.time()
    validate_config(config)
    process_index, process_count = distributed.initialize(config)
    validate_against_devices(config, jax.device_count(), process_count)
    workdir = Path(config.workdir)
    try:
        workdir.mkdir(parents=True, exist_ok=True)
        lock = WorkdirLock(workdir, process_index).acquire()
    except OSError as error:
        raise unwritable_workdir_error(workdir, error) from None
    try:
        if lock.previous_holder and process_index == 0:
            tqdm.write(
                f"took over the workdir lock of a run that stopped without releasing it "
                f"(pid {lock.previous_holder.get('pid')}, started {lock.previous_holder.get('started')})"
            )
        return _train_in_workdir(config, workdir, process_index, process_count, start_time, data, log_callback)
    finally:
        lock.release()


def _train_in_workdir(
    config: ConfigDict,
    workdir: Path,
    process_index: int,
    process_count: int,
    start_time: float,
    data: TrainingData | None,
    log_callback: Callable[[int, dict[str, float]], None] | None,
) -> dict[str, Any]:
    """train() once the config is checked and the workdir locked."""
    lead = process_index == 0  # the process that prints, logs and shows the progress bar
    say = tqdm.write if lead else (lambda _: None)

    # ------------------------------------------------------------------ state: restored, or fresh
    mesh = make_mesh(config)
    abstract = abstract_train_state(config)
    shardings = state_shardings(abstract.state, mesh, config.mesh.min_shard_size)
    restored, config_history = _restore(config, workdir, abstract.state, shardings, lead, process_count)
    if restored is not None and restored.step >= config.train.steps:
        say(
            f"the run in {str(workdir)!r} is already complete: its checkpoint is at step {restored.step} "
            f"and config.train.steps={config.train.steps}; nothing to train"
        )
        return _summary(workdir, restored.step, {}, restored.step, 0.0, start_time, already_complete=True)
    saver = checkpoints.CheckpointWriter(workdir, config.train)
    restored_step = restored.step if restored is not None else None
    if restored is not None:  # no initialisation: the checkpoint filled the arrays
        train_state, step = TrainState(abstract.graphdef, restored.state), restored.step
        say(f"resumed from {checkpoints.checkpoint_dir(workdir)} at step {step}")
    else:  # one jitted init whose outputs land in their shardings (each process fills its own devices)
        train_state, step = create_train_state(config, shardings), 0

    # ------------------------------------------------------------------ data, step function, calibration
    source: TrainingData = (
        data if data is not None else make_training_data(config, process_index, process_count, restored_step or 0)
    )
    meta = {
        "config": config.to_json(),
        "datasets": source.names,
        "method": config.method,
        "dataset_statistics": source.statistics,
        "config_history": config_history,
    }
    recent = uses_coefficients(config) and config.calibration.samples == "recent"
    train_step = make_train_step(
        train_state.graphdef,
        config.train.gram_weight,
        learning_rate_schedule(config.train),
        l2_warmup_steps=int(config.train.l2_warmup_steps),
        l2_blend_steps=int(config.train.l2_blend_steps),
        state_shardings=shardings,
        batch_sharding=batch_sharding(mesh),
        replicated=replicated(mesh),
        return_recent=recent,
    )
    table = None
    if uses_coefficients(config):
        calibrator = make_calibrator(
            config, train_state.graphdef, shardings, mesh, source.frame_sets, source.buffers, process_count
        )
        table = CoefficientTable(
            config, calibrator, len(source.names), restored.coefficients if restored is not None else None
        )
        if restored is not None and recent and not table.load(restored.calibration_state):
            say("the checkpoint holds no recent calibration pairs: the next fit forwards the fixed buffers")
    coefficients = (
        table.values if table is not None else np.ones((len(source.names), config.model.head.num_basis), np.float32)
    )
    writer = tf.summary.create_file_writer(str(workdir / "tensorboard")) if lead else tf.summary.create_noop_writer()

    def last_good_checkpoint(step: int) -> str:  # the guard calls it before it stops the run
        saver.finish()
        where = checkpoints.checkpoint_dir(workdir)
        sealed = saver.newest_sealed()
        if sealed is None:
            return f"No checkpoint in {where} is sealed (verified)"
        return f"The last good (sealed) checkpoint is intact in {where} (step {sealed})"

    guard = DivergenceGuard(config.train.max_bad_steps_in_a_row, last_good_checkpoint)
    interval = IntervalMetrics(config.train.batch_size, start_time)

    # ------------------------------------------------------------------ the loop
    logged, save_pending = {}, False
    bar = tqdm(
        total=config.train.steps,
        initial=step,
        desc=f"train {config.method}",
        unit="step",
        disable=not lead,
        dynamic_ncols=True,
    )
    loop_start = time.time()
    try:  # the bar ends its line before any error is printed
        while step < config.train.steps:
            if table is not None:
                t0 = time.time()
                diagnostics = table.before_step(train_state.state, step)
                if diagnostics is not None:
                    interval.add_calibration(time.time() - t0)
                    _write_residuals(writer, step, source.names, diagnostics)
                coefficients = table.values
            batch = shard_batch(source.batch(step), mesh, process_local=getattr(source, "process_local", False))
            if table is not None and recent:
                train_state.state, metrics, pairs = train_step(train_state.state, batch, np.asarray(coefficients))
                table.add_pairs(step, *pairs)
            else:
                train_state.state, metrics = train_step(train_state.state, batch, np.asarray(coefficients))
            interval.add_step(metrics)
            guard.observe(metrics, step)
            step += 1
            bar.update(1)
            if step % config.train.log_every == 0 or step == config.train.steps:
                logged = interval.summarise(guard.total)
                _write_scalars(writer, step, logged)
                bar.set_postfix(loss=f"{logged['loss']:.4f}")
                if log_callback is not None:
                    log_callback(step, logged)
                say(f"step {step:6d} | " + " | ".join(f"{k} {v:.4g}" for k, v in logged.items()))
            if step == config.train.steps and table is not None:
                table.final_refit(train_state.state, step)  # the saved table then fits the saved parameters
                coefficients = table.values
            if step % config.train.checkpoint_every == 0 or step == config.train.steps:
                if guard.every_step_bad:
                    raise TrainingDivergedError(
                        f"every one of the {guard.observed} steps run since step {step - guard.observed} had a "
                        f"NaN/inf loss or gradient; nothing saved. {last_good_checkpoint(step)}; check the data "
                        "and the checkpoint the run resumed from"
                    )
                calibration_state = table.state() if table is not None else {}
                saver.save(step, train_state.state, coefficients, {**meta, "step": step}, calibration_state)
                save_pending = True
            if save_pending:  # only while a save is in flight: the step loop stays free of checkpoint work
                save_pending = not saver.poll()
    finally:
        bar.close()
    saver.finish()
    writer.flush()
    return _summary(
        workdir, step, logged, restored_step, interval.calibration_total, start_time, time.time() - loop_start
    )


def _restore(
    config: ConfigDict, workdir: Path, abstract_state: Any, shardings: Any, lead: bool, process_count: int
) -> tuple[Any, list[dict[str, Any]]]:
    """The newest intact checkpoint of `workdir` (None for a fresh run), after checking that its config allows
    resuming with this one, and the run's config history. Checkpoints that do not restore are set aside."""
    targets = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), abstract_state, shardings)
    config_history: list[dict[str, Any]] = []

    def check_stored_config(stored_meta: dict[str, Any], stored_step: int) -> None:
        nonlocal config_history
        # a finished run is only reported, whatever its schedule; but it is restored into this config's
        # architecture, so a change of what was learned is named here rather than failing every restore
        finished = stored_step >= config.train.steps
        config_history = check_resume_config(stored_meta, config, stored_step, finished=finished)

    restored = checkpoints.restore_newest_intact(workdir, config.train, targets, check_meta=check_stored_config)
    if restored is not None and restored.step < config.train.steps and restored.skipped:
        if lead:
            moved = checkpoints.set_aside(workdir, sorted(restored.skipped))
            tqdm.write(f"moved the checkpoints that do not restore to {str(moved[0].parent)!r}")
        if process_count > 1:
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices("damaged checkpoints set aside")
    return restored, config_history


def _write_residuals(writer: Any, step: int, names: list[str], diagnostics: dict[str, np.ndarray]) -> None:
    """TensorBoard: the relative calibration residual at `step` of each dataset the fit refitted."""
    with writer.as_default(step=step):
        for name, residual in zip(names, diagnostics["relative_residual"], strict=True):
            if np.isfinite(residual):  # NaN: not refitted at this step (staggered fits)
                tf.summary.scalar(f"calibration_residual/{name}", float(residual))


def _write_scalars(writer: Any, step: int, logged: dict[str, float]) -> None:
    """TensorBoard: one scalar per logged metric at `step`."""
    with writer.as_default(step=step):
        for key, value in logged.items():
            tf.summary.scalar(key, value)


def _summary(
    workdir: Path,
    step: int,
    logged: dict[str, float],
    restored_step: int | None,
    calibration_seconds: float,
    start_time: float,
    loop_seconds: float = 0.0,
    already_complete: bool = False,
) -> dict[str, Any]:
    """What train() returns (see its docstring)."""
    return {
        "workdir": str(workdir),
        "step": step,
        "final_metrics": logged,
        "already_complete": already_complete,
        "resumed_from": restored_step,
        "checkpoint_dir": str(checkpoints.checkpoint_dir(workdir)),
        "calibration_seconds": calibration_seconds,
        "total_seconds": time.time() - start_time,
        "loop_seconds": loop_seconds,
    }
