"""orbax checkpoints of a run: model + optimizer state, coefficient table, step and the run's metadata.

Every checkpoint a run writes is sealed once its save has finished: its arrays are checked finite before the save
and a digest of all its files (`mosvla_jax.file_digest`) is written into its folder after it. A restore checks the
digest before it reads anything and the values after, so a flipped byte or a NaN never restores silently; and
retention is done here, never deleting the newest sealed checkpoint before a newer one is sealed.
"""

from __future__ import annotations

import atexit
import dataclasses
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx
from ml_collections import ConfigDict

from mosvla_jax import file_digest
from mosvla_jax.errors import CheckpointError, CheckpointNotFoundError, InvalidInputError

DAMAGED_DIR = "damaged_checkpoints"  # where a training run moves the checkpoints that fail to restore


def checkpoint_dir(workdir: str | Path) -> Path:
    """Where a run's checkpoints live: `workdir/checkpoints` (absolute)."""
    return (Path(workdir) / "checkpoints").absolute()


def make_manager(
    workdir: str | Path, train_config: ConfigDict, *, create: bool = True, asynchronous: bool = True
) -> ocp.CheckpointManager:
    """The orbax CheckpointManager of `workdir`'s checkpoints, which deletes none (retention is
    `apply_retention`'s, after each seal); asynchronous saves unless `asynchronous=False`. `create=False` for
    readers.

    Raises:
      InvalidInputError if keep_checkpoints < 1 (retention would then delete every checkpoint, a resumed run's too).
    """
    if int(train_config.keep_checkpoints) < 1:
        raise InvalidInputError(
            f"config.train.keep_checkpoints={train_config.keep_checkpoints} would delete every "
            "checkpoint; keep at least 1"
        )
    options = ocp.CheckpointManagerOptions(max_to_keep=None, create=create, enable_async_checkpointing=asynchronous)
    return ocp.CheckpointManager(checkpoint_dir(workdir), options=options)


def all_finite(tree: Any) -> bool:
    """Whether every floating-point leaf of `tree` (numpy or jax arrays, sharded or not) is free of NaN and inf
    (host leaves checked with numpy, device leaves in one jitted reduction; integer leaves are finite)."""
    leaves = [x if hasattr(x, "dtype") else np.asarray(x) for x in jax.tree.leaves(tree)]
    leaves = [x for x in leaves if jnp.issubdtype(x.dtype, jnp.inexact)]
    host = [x for x in leaves if not isinstance(x, jax.Array)]
    device = [x for x in leaves if isinstance(x, jax.Array)]
    if not all(np.isfinite(x).all() for x in host):
        return False
    return not device or bool(_device_all_finite(device))


@jax.jit
def _device_all_finite(leaves: list[jax.Array]) -> jax.Array:
    return jnp.all(jnp.stack([jnp.isfinite(x).all() for x in leaves]))


def save(
    manager: ocp.CheckpointManager,
    step: int,
    state: nnx.State,
    coefficients: np.ndarray,
    meta: dict[str, Any],
    calibration_state: dict[str, np.ndarray] | None = None,
) -> None:
    """Save one checkpoint (asynchronously; call `finish_saves` before exiting).

    meta holds JSON-serialisable facts of the run: the config, dataset names, method, step, config history.
    calibration_state: arrays the calibrator keeps between fits (the "recent" scheme's pairs), saved beside the
    table. Raises CheckpointError (one line) if the save cannot start, or the previous asynchronous one failed.
    """
    arrays = {key: np.asarray(value) for key, value in (calibration_state or {}).items()}
    if "table" in arrays:
        raise ValueError("calibration_state may not use the key 'table' (the coefficient table's)")
    try:
        manager.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state),
                coefficients=ocp.args.StandardSave({"table": np.asarray(coefficients), **arrays}),
                meta=ocp.args.JsonSave(meta),
            ),
        )
    except Exception as error:
        raise _save_failed(manager.directory, error) from None


def checkpoint_steps(workdir: str | Path) -> list[int]:
    """The checkpoint steps under `workdir`, newest first ([] if none)."""
    folder = checkpoint_dir(workdir)
    if not folder.is_dir():
        return []
    return sorted((int(p.name) for p in folder.iterdir() if p.is_dir() and p.name.isdigit()), reverse=True)


def latest_step(workdir: str | Path) -> int | None:
    """The newest checkpoint step under `workdir`, or None if there is none."""
    steps = checkpoint_steps(workdir)
    return steps[0] if steps else None


def read_meta(workdir: str | Path, step: int | None = None) -> dict[str, Any]:
    """The metadata (config, dataset names, method, step) of checkpoint `step` (default: the newest).

    Raises:
      CheckpointNotFoundError if `workdir` holds no checkpoint.
    """
    step = _require_step(workdir, step)
    return json.loads((checkpoint_dir(workdir) / str(step) / "meta" / "metadata").read_text())


def restore(
    manager: ocp.CheckpointManager, step: int, abstract_state: nnx.State
) -> tuple[nnx.State, np.ndarray, dict[str, Any]]:
    """Restore (state, coefficients (D, k), meta) of checkpoint `step` into the structure of `abstract_state`.

    Leaves of `abstract_state` (jax.ShapeDtypeStruct) that carry a sharding are restored with it; the others
    land on the first local device, whatever mesh the checkpoint was written from.
    """
    return restore_with_calibration_state(manager, step, abstract_state)[:3]


def restore_with_calibration_state(
    manager: ocp.CheckpointManager, step: int, abstract_state: nnx.State, *, check_digest: bool = True
) -> tuple[nnx.State, np.ndarray, dict[str, Any], dict[str, np.ndarray]]:
    """`restore` (see there for the shardings), and the calibrator's arrays that `save` was given as
    calibration_state ({} if none).

    The checkpoint's files are checked against its digest before they are read, and the restored arrays after;
    a checkpoint without a digest (written before digests, or by a run stopped between its save and its seal) is
    restored with a warning that its bytes are unchecked. `check_digest=False`: the caller has just checked it.

    Raises:
      CheckpointError if a file differs from its digest or a restored array is not finite.
    """
    if check_digest:
        verify(Path(manager.directory) / str(step), step)
    local = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    abstract_state = jax.tree.map(
        lambda x: (
            x if getattr(x, "sharding", None) is not None else jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=local)
        ),
        abstract_state,
    )
    restored = manager.restore(
        step,
        args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract_state),
            coefficients=ocp.args.StandardRestore(),
            meta=ocp.args.JsonRestore(),
        ),
    )
    arrays = {key: np.asarray(value) for key, value in restored["coefficients"].items()}
    if not all_finite(arrays):
        raise CheckpointError(f"checkpoint step {step}: its coefficient table or calibration arrays hold NaN/inf")
    if not all_finite(restored["state"]):
        raise CheckpointError(f"checkpoint step {step}: its parameters or optimizer state hold NaN/inf")
    return restored["state"], arrays.pop("table"), restored["meta"], arrays


def verify(folder: str | Path, step: int) -> None:
    """Check checkpoint `step`'s folder against its digest (see `restore_with_calibration_state`).

    Raises:
      CheckpointError naming the file that differs.
    """
    try:
        facts = file_digest.verify_digest(folder)
    except FileNotFoundError:
        print(
            f"warning: checkpoint step {step} in {str(Path(folder).parent)!r} has no digest (written before "
            "digests, or its run stopped before sealing it); its files are not verified",
            file=sys.stderr,
        )
        return
    except (file_digest.DigestMismatchError, OSError) as error:
        raise CheckpointError(f"checkpoint step {step} is damaged: {error}") from None
    if facts.get("finite") is not True:
        raise CheckpointError(f"checkpoint step {step} was sealed without finite arrays")


def is_sealed(workdir: str | Path, step: int) -> bool:
    """Whether checkpoint `step` of `workdir` has its digest (see `CheckpointWriter`)."""
    return file_digest.has_digest(checkpoint_dir(workdir) / str(step))


def newest_sealed_step(workdir: str | Path) -> int | None:
    """The newest checkpoint step of `workdir` that has its digest, or None."""
    return next((step for step in checkpoint_steps(workdir) if is_sealed(workdir, step)), None)


def apply_retention(workdir: str | Path, keep_checkpoints: int, keep_every: int) -> list[int]:
    """Delete the checkpoints of `workdir` that retention does not keep: it keeps the `keep_checkpoints` newest
    steps, every step divisible by `keep_every` (0: none) and, whatever their count, the newest sealed step.
    Returns the deleted steps."""
    steps = checkpoint_steps(workdir)
    keep = set(steps[: max(1, int(keep_checkpoints))])
    if keep_every:
        keep |= {step for step in steps if step % int(keep_every) == 0}
    sealed = newest_sealed_step(workdir)
    if sealed is not None:
        keep.add(sealed)
    deleted = [step for step in steps if step not in keep]
    for step in deleted:
        shutil.rmtree(checkpoint_dir(workdir) / str(step), ignore_errors=True)
    return deleted


class CheckpointWriter:
    """The checkpoints a training run writes: saves (asynchronous unless told otherwise), each sealed with its
    digest once it has finished, then retention (`apply_retention` with the run's keep_checkpoints and
    keep_every). Only process 0 seals and deletes; every process saves its shards."""

    def __init__(self, workdir: str | Path, train_config: ConfigDict, *, asynchronous: bool = True):
        self.workdir, self.train_config = Path(workdir), train_config
        self.manager = make_manager(workdir, train_config, asynchronous=asynchronous)
        self.unsealed: list[int] = []

    def save(
        self,
        step: int,
        state: nnx.State,
        coefficients: np.ndarray,
        meta: dict[str, Any],
        calibration_state: dict[str, np.ndarray] | None = None,
    ) -> None:
        """Start saving checkpoint `step` (see `save`).

        Raises:
          CheckpointError if an array is not finite (nothing is written) or the save cannot start.
        """
        if not (all_finite(state) and all_finite(coefficients) and all_finite(calibration_state or {})):
            raise CheckpointError(
                f"the state at step {step} holds NaN/inf; not saved. The last sealed checkpoint is step "
                f"{newest_sealed_step(self.workdir)} in {str(checkpoint_dir(self.workdir))!r}"
            )
        save(self.manager, step, state, coefficients, meta, calibration_state)
        self.unsealed.append(step)

    def poll(self) -> bool:
        """Raise CheckpointError at once if an asynchronous save failed; once none is in flight, seal what
        finished. Returns True when nothing is left to seal (call it every step while it returns False)."""
        if not raise_if_save_failed(self.manager, self.workdir):
            return False
        self._seal()
        return True

    def finish(self) -> None:
        """Wait for the pending saves, then seal them; raise CheckpointError (one line) if one failed."""
        finish_saves(self.manager, self.workdir)
        self._seal()

    def newest_sealed(self) -> int | None:
        """The newest sealed checkpoint step of the run (None if none)."""
        return newest_sealed_step(self.workdir)

    def close(self) -> None:
        """Close the orbax manager (pending saves are waited for, not sealed: call `finish` first)."""
        self.manager.close()

    def _seal(self) -> None:
        if jax.process_index() == 0:
            for step in self.unsealed:
                folder = checkpoint_dir(self.workdir) / str(step)
                if folder.is_dir():
                    file_digest.write_digest(folder, {"finite": True, "step": step})
            if self.unsealed:
                apply_retention(
                    self.workdir, int(self.train_config.keep_checkpoints), int(self.train_config.keep_every or 0)
                )
        self.unsealed = []


@dataclasses.dataclass
class Restored:
    """A checkpoint that restored: its step, state, coefficient table (D, k), meta, the newer steps that did
    not restore, as {step: reason}, and the calibrator's saved arrays ({} if none)."""

    step: int
    state: nnx.State
    coefficients: np.ndarray
    meta: dict[str, Any]
    skipped: dict[int, str]
    calibration_state: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)


def _reason(error: BaseException) -> str:
    """One short line for an exception raised by orbax / TensorStore (their texts run to pages)."""
    text = str(error).strip().splitlines()[0] if str(error).strip() else ""
    text = text.split(" See full TensorStore details")[0]
    return f"{type(error).__name__}: {text[:200]}" if text else type(error).__name__


def warn_skipped(workdir: str | Path, step: int, reason: str) -> None:
    """Print that checkpoint `step` of `workdir` was skipped, and why, on stderr."""
    print(
        f"warning: checkpoint step {step} in {str(checkpoint_dir(workdir))!r} does not restore, using an older "
        f"one ({reason})",
        file=sys.stderr,
    )


def restore_newest_intact(
    workdir: str | Path,
    train_config: ConfigDict,
    abstract_state: nnx.State,
    *,
    check_meta: Callable[[dict[str, Any], int], None] | None = None,
    on_skip: Callable[[int, str], None] | None = None,
) -> Restored | None:
    """Restore the newest checkpoint of `workdir` that restores, newest first.

    Args:
      train_config: the run's `config.train` (only for the reader's options); abstract_state: as `restore`.
      check_meta(meta, step): called with the first readable metadata before its arrays are read; an error it
        raises (e.g. a config mismatch) propagates, since an older checkpoint of the same run would fail it too.
      on_skip(step, reason): told of each checkpoint that fails (default: `warn_skipped`).
    Returns:
      the Restored checkpoint, or None if `workdir` holds none.
    Raises:
      CheckpointError if none of the checkpoints restores (every step and its reason listed).
    """
    steps = checkpoint_steps(workdir)
    if not steps:
        return None
    on_skip = on_skip or (lambda step, reason: warn_skipped(workdir, step, reason))
    manager = make_manager(workdir, train_config, create=False, asynchronous=False)
    skipped: dict[int, str] = {}
    checked = False
    for step in steps:
        try:
            verify(checkpoint_dir(workdir) / str(step), step)
        except CheckpointError as error:
            skipped[step] = str(error)
            on_skip(step, skipped[step])
            continue
        try:
            meta = read_meta(workdir, step)
        except (OSError, ValueError) as error:
            skipped[step] = f"unreadable metadata, {_reason(error)}"
            on_skip(step, skipped[step])
            continue
        if check_meta is not None and not checked:
            check_meta(meta, step)
            checked = True
        try:
            with _native_stderr_held() as held:
                try:
                    state, coefficients, meta, calibration_state = restore_with_calibration_state(
                        manager, step, abstract_state, check_digest=False
                    )
                except Exception:
                    held.discard()
                    raise
        except Exception as error:
            skipped[step] = _reason(error)
            on_skip(step, skipped[step])
            continue
        manager.close()
        return Restored(step, state, coefficients, meta, skipped, calibration_state)
    manager.close()
    raise CheckpointError(
        f"no checkpoint in {str(checkpoint_dir(workdir))!r} restores: "
        + "; ".join(f"step {s}: {r}" for s, r in skipped.items())
        + ". Move the folder aside to train from scratch"
    )


class _native_stderr_held:  # noqa: N801 - used as a context manager, like contextlib's lower-case ones
    """Hold what is written to file descriptor 2 during a restore, and pass it on afterwards unless discarded.

    When one read of a damaged checkpoint fails, orbax closes its event loop while TensorStore's other reads are
    still in flight; their completion callbacks then fail, and TensorStore's native code prints one traceback per
    read to stderr (hundreds for a large state). The failure itself is reported in one line by the caller.
    """

    exit_hook_registered = False
    SETTLE_SECONDS = 0.5  # lets the in-flight reads of a failed restore finish while their noise is still held

    def __enter__(self) -> _native_stderr_held:
        sys.stderr.flush()
        self._saved = os.dup(2)
        self._held = tempfile.TemporaryFile()
        os.dup2(self._held.fileno(), 2)
        self._keep = True
        return self

    def discard(self) -> None:
        """Drop what was held (a failed restore's noise), and the rest of that noise, which the interpreter's
        final clean-up prints (after every atexit handler has run)."""
        time.sleep(self.SETTLE_SECONDS)
        self._keep = False
        if not _native_stderr_held.exit_hook_registered:
            atexit.register(_silence_native_stderr)
            _native_stderr_held.exit_hook_registered = True

    def __exit__(self, *exc: object) -> None:
        sys.stderr.flush()
        os.dup2(self._saved, 2)
        os.close(self._saved)
        if self._keep:
            self._held.seek(0)
            sys.stderr.write(self._held.read().decode(errors="replace"))
        self._held.close()


def _silence_native_stderr() -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)


def set_aside(workdir: str | Path, steps: list[int]) -> list[Path]:
    """Move the checkpoint folders of `steps` to `workdir/damaged_checkpoints/` (kept for inspection, out of
    the manager's way so that training can save those steps again). Returns the new paths."""
    target = Path(workdir) / DAMAGED_DIR
    target.mkdir(parents=True, exist_ok=True)
    moved = []
    for step in steps:
        destination, n = target / str(step), 1
        while destination.exists():
            destination, n = target / f"{step}-{n}", n + 1
        shutil.move(str(checkpoint_dir(workdir) / str(step)), destination)
        moved.append(destination)
    return moved


def raise_if_save_failed(manager: ocp.CheckpointManager, workdir: str | Path) -> bool:
    """Raise CheckpointError at once if an asynchronous save of `manager` has failed (call it every step while a
    save is pending). Returns True once no save is in flight any more (the pending ones succeeded)."""
    try:
        manager.check_for_errors()
        if manager.is_saving_in_progress():
            return False
        manager.wait_until_finished()  # returns at once; re-raises what a finished background commit hit
        return True
    except Exception as error:
        raise _save_failed(checkpoint_dir(workdir), error) from None


def finish_saves(manager: ocp.CheckpointManager, workdir: str | Path) -> None:
    """Wait for `manager`'s pending saves; raise CheckpointError (one line) if one failed."""
    try:
        manager.wait_until_finished()
        manager.check_for_errors()
    except Exception as error:
        raise _save_failed(checkpoint_dir(workdir), error) from None


def _save_failed(folder: str | os.PathLike[str], error: BaseException) -> CheckpointError:
    return CheckpointError(
        f"saving a checkpoint to {str(folder)!r} failed ({_reason(error)}); training stopped. "
        "Free disk space or fix the folder, then rerun to resume from the last checkpoint"
    )


def config_from_meta(meta: dict[str, Any]) -> ConfigDict:
    """The ConfigDict a checkpoint was trained with."""
    return ConfigDict(json.loads(meta["config"]))


def _require_step(workdir: str | Path, step: int | None) -> int:
    newest = latest_step(workdir)
    if newest is None:
        raise CheckpointNotFoundError(
            f"no checkpoint in {str(checkpoint_dir(workdir))!r}; train first "
            "(python train.py --config ... ) or pass the --workdir of a trained run"
        )
    return newest if step is None else step
