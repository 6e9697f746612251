"""The training loop: data, state, periodic coefficient calibration, train steps, logs and checkpoints."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import jax
import numpy as np
from ml_collections import ConfigDict
from tqdm import tqdm

from mosvla_jax.data.tf_setup import tf
from mosvla_jax.errors import InvalidInputError, TrainingDivergedError
from mosvla_jax.training import checkpoints, distributed
from mosvla_jax.training.calibration import calibrate_table, calibrate_table_across_processes
from mosvla_jax.training.config_changes import check_resume_config
from mosvla_jax.training.config_checks import validate_against_devices, validate_config
from mosvla_jax.training.data_source import TrainingData, make_training_data
from mosvla_jax.training.sharding import batch_sharding, make_mesh, replicated, shard_batch, state_shardings
from mosvla_jax.training.state import TrainState, abstract_train_state, create_train_state, learning_rate_schedule
from mosvla_jax.training.step import make_basis_fn, make_device_calibration, make_train_step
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
       "total_seconds"}, and "already_complete": True when the workdir's checkpoint had reached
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
        raise InvalidInputError(
            f"config.workdir={str(workdir)!r} cannot be written ({error.strerror or error}); "
            "choose a writable directory"
        ) from None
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

    # ------------------------------------------------------------------ state (restored or fresh)
    mesh = make_mesh(config)
    abstract = abstract_train_state(config)
    shardings = state_shardings(abstract.state, mesh, config.mesh.min_shard_size)
    targets = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), abstract.state, shardings)
    config_history: list[dict[str, Any]] = []

    def check_stored_config(stored_meta: dict[str, Any], stored_step: int) -> None:
        nonlocal config_history
        if stored_step < config.train.steps:  # a finished run is only reported, whatever the config
            config_history = check_resume_config(stored_meta, config, stored_step)

    restored = checkpoints.restore_newest_intact(workdir, config.train, targets, check_meta=check_stored_config)
    if restored is not None and restored.step >= config.train.steps:
        if lead:
            tqdm.write(
                f"the run in {str(workdir)!r} is already complete: its checkpoint is at step {restored.step} "
                f"and config.train.steps={config.train.steps}; nothing to train"
            )
        return {
            "workdir": str(workdir),
            "step": restored.step,
            "final_metrics": {},
            "already_complete": True,
            "resumed_from": restored.step,
            "checkpoint_dir": str(checkpoints.checkpoint_dir(workdir)),
            "calibration_seconds": 0.0,
            "total_seconds": time.time() - start_time,
        }
    if restored is not None and restored.skipped:
        if lead:
            moved = checkpoints.set_aside(workdir, sorted(restored.skipped))
            tqdm.write(f"moved the checkpoints that do not restore to {str(moved[0].parent)!r}")
        if process_count > 1:
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices("damaged checkpoints set aside")
    manager = checkpoints.make_manager(workdir, config.train)
    restored_step = restored.step if restored is not None else None

    # ------------------------------------------------------------------ data
    data = data or make_training_data(config, process_index, process_count, start_step=restored_step or 0)
    names, frame_sets, buffers = data.names, data.frame_sets, data.buffers

    step = 0
    coefficients = np.ones((len(names), config.model.head.num_basis), np.float32)
    if restored is not None:  # no initialisation: the checkpoint filled the arrays
        train_state, step, coefficients = (
            TrainState(abstract.graphdef, restored.state),
            restored.step,
            restored.coefficients,
        )
        if lead:
            tqdm.write(f"resumed from {checkpoints.checkpoint_dir(workdir)} at step {step}")
    else:  # one jitted init whose outputs land in their shardings (each process fills its own devices)
        train_state = create_train_state(config, shardings)
    calibrated = restored_step is not None  # the table holds a real fit (usable as a warm start)
    meta = {
        "config": config.to_json(),
        "datasets": names,
        "method": config.method,
        "dataset_statistics": data.statistics,
        "config_history": config_history,
    }

    train_step = make_train_step(
        train_state.graphdef,
        config.train.gram_weight,
        learning_rate_schedule(config.train),
        l2_warmup_steps=int(config.train.get("l2_warmup_steps", 0)),
        l2_blend_steps=int(config.train.get("l2_blend_steps", 0)),
        state_shardings=shardings,
        batch_sharding=batch_sharding(mesh),
        replicated=replicated(mesh),
    )
    # one process: calibration batches (calibration.forward_batch) need not divide the device count, so they are
    # replicated; several: each process forwards its own datasets' rows, split over the mesh
    calibration_sharding = replicated(mesh) if process_count == 1 else batch_sharding(mesh)
    basis_fn = make_basis_fn(train_state.graphdef, state_shardings=shardings, batch_sharding=calibration_sharding)
    writer = tf.summary.create_file_writer(str(workdir / "tensorboard")) if lead else tf.summary.create_noop_writer()

    one_hot_steps = int(config.calibration.get("one_hot_warmup_steps", 0))
    weighted_steps = int(config.calibration.get("warmup_dim_weights_steps", 0))
    warmup_weights = np.asarray(config.calibration.get("warmup_dim_weights", ()), np.float32)
    on_device = bool(config.calibration.get("on_device", False))
    if on_device:
        device_calibration, device_buffers = _device_calibration(
            config, train_state.graphdef, shardings, mesh, frame_sets, buffers
        )

    def recalibrate() -> dict[str, np.ndarray]:
        nonlocal coefficients, calibrated
        if on_device:  # forward + solve as one computation on the mesh, all datasets at once
            result = device_calibration(
                train_state.state, *device_buffers, np.asarray(coefficients) if calibrated else None
            )
            coefficients = distributed.local_rows(result.coefficients).astype(np.float32)
            calibrated = True
            return {
                "objective": distributed.local_rows(result.objective),
                "relative_residual": distributed.local_rows(result.relative_residual),
            }
        weights = warmup_weights if step < weighted_steps else None
        if process_count == 1:
            coefficients, diagnostics = calibrate_table(
                lambda batch: basis_fn(train_state.state, batch),
                frame_sets,
                buffers,
                solver=config.calibration.solver,
                batch_size=config.calibration.forward_batch,
                warm_start=coefficients if calibrated else None,
                dim_weights=weights,
            )
        else:
            coefficients, diagnostics = calibrate_table_across_processes(
                lambda batch: basis_fn(train_state.state, batch),
                frame_sets,
                buffers,
                calibration_sharding,
                solver=config.calibration.solver,
                batch_size=config.calibration.forward_batch // process_count,
                warm_start=coefficients if calibrated else None,
                dim_weights=weights,
            )
        calibrated = True
        return diagnostics

    # ------------------------------------------------------------------ loop
    calibration_seconds, history, logged = 0.0, [], {}
    interval_start, interval_calibration = time.time(), 0.0
    # at step 0, and after a restore only if asked: the saved table is the one in use, so resuming is exact
    needs_calibration = uses_coefficients(config) and (step == 0 or config.calibration.on_restore)
    bad_in_a_row, skipped_total, save_pending = 0, 0, False
    bar = tqdm(
        total=config.train.steps,
        initial=step,
        desc=f"train {config.method}",
        unit="step",
        disable=not lead,
        dynamic_ncols=True,
    )
    try:  # the bar ends its line before any error is printed
        while step < config.train.steps:
            one_hot = step < one_hot_steps
            if uses_coefficients(config) and one_hot:
                coefficients = np.eye(len(names), config.model.head.num_basis, dtype=np.float32)
                needs_calibration = True
            elif uses_coefficients(config) and (
                needs_calibration or step % config.calibration.every == 0 or step == weighted_steps
            ):
                t0 = time.time()
                diagnostics = recalibrate()
                calibration_seconds += time.time() - t0
                interval_calibration += time.time() - t0
                needs_calibration = False
                with writer.as_default(step=step):
                    for name, residual in zip(names, diagnostics["relative_residual"], strict=True):
                        tf.summary.scalar(f"calibration_residual/{name}", float(residual))
            batch = shard_batch(data.batch(step), mesh, process_local=getattr(data, "process_local", False))
            train_state.state, metrics = train_step(train_state.state, batch, np.asarray(coefficients))
            history.append(metrics)
            if config.train.max_bad_steps_in_a_row > 0:  # reading the flag syncs with the device, so only if guarded
                skipped = bool(metrics["skipped"])
                bad_in_a_row = bad_in_a_row + 1 if skipped else 0
                skipped_total += int(skipped)
                if bad_in_a_row > config.train.max_bad_steps_in_a_row:
                    checkpoints.finish_saves(manager, workdir)
                    raise TrainingDivergedError(
                        f"{bad_in_a_row} steps in a row had a NaN/inf loss or gradient (at step {step}); stopped. "
                        f"The last good checkpoint is intact in {checkpoints.checkpoint_dir(workdir)} (step "
                        f"{manager.latest_step()}); lower train.learning_rate or check the data, then rerun to resume"
                    )
            step += 1
            bar.update(1)
            if step % config.train.log_every == 0 or step == config.train.steps:
                logged = {k: float(np.mean([float(m[k]) for m in history])) for k in history[0]}
                logged["step_seconds"] = (time.time() - interval_start - interval_calibration) / len(history)
                logged["samples_per_second"] = config.train.batch_size / max(logged["step_seconds"], 1e-9)
                logged["calibration_share"] = calibration_seconds / max(time.time() - start_time, 1e-9)
                logged["skipped_steps_total"] = float(skipped_total)
                history, interval_start, interval_calibration = [], time.time(), 0.0
                with writer.as_default(step=step):
                    for key, value in logged.items():
                        tf.summary.scalar(key, value)
                bar.set_postfix(loss=f"{logged['loss']:.4f}")
                if log_callback is not None:
                    log_callback(step, logged)
                if lead:
                    tqdm.write(f"step {step:6d} | " + " | ".join(f"{k} {v:.4g}" for k, v in logged.items()))
            if step == config.train.steps and uses_coefficients(config):
                recalibrate()  # the saved table then matches the saved parameters
            if step % config.train.checkpoint_every == 0 or step == config.train.steps:
                checkpoints.save(manager, step, train_state.state, coefficients, {**meta, "step": step})
                save_pending = True
            if save_pending:  # only while a save is in flight: the step loop stays free of checkpoint work
                save_pending = not checkpoints.raise_if_save_failed(manager, workdir)
    finally:
        bar.close()
    checkpoints.finish_saves(manager, workdir)
    writer.flush()
    return {
        "workdir": str(workdir),
        "step": step,
        "final_metrics": logged,
        "already_complete": False,
        "resumed_from": restored_step,
        "checkpoint_dir": str(checkpoints.checkpoint_dir(workdir)),
        "calibration_seconds": calibration_seconds,
        "total_seconds": time.time() - start_time,
    }


def _device_calibration(
    config: ConfigDict, graphdef: Any, shardings: Any, mesh: Any, frame_sets: list, buffers: list
) -> tuple[Any, tuple]:
    """The jitted on-device recalibration and its device-resident inputs (buffers, targets, mask)."""
    size = len(buffers[0][0])
    chunk = math.gcd(size, int(config.calibration.forward_batch))
    fn = make_device_calibration(graphdef, chunk, state_shardings=shardings, replicated=replicated(mesh))
    parts = [f.batch(indices) for f, (indices, _) in zip(frame_sets, buffers, strict=True)]
    stacked = {k: np.stack([p[k] for p in parts]) for k in ("images", "tokens", "token_mask")}
    targets = np.stack([f.actions[indices] for f, (indices, _) in zip(frame_sets, buffers, strict=True)])
    mask = np.stack([m for _, m in buffers])
    put = partial(distributed.global_array, sharding=replicated(mesh))
    return fn, ({k: put(v) for k, v in stacked.items()}, put(targets), put(mask))
