"""A grown run on disk: the new head (an orbax checkpoint) and `grown.json` (the parent it grew from, the
demonstrations' fingerprint, the settings, the new settings' coefficient rows), sealed by a digest of every file.

    <folder>/grown.json          what was grown, from what, how
    <folder>/new_head/           orbax checkpoint of the new head's parameters
    <folder>/mosvla_digest.json  size and sha256 of every file (checked before anything is read)

The parent's weights are not copied: `grown.json` names the parent run and its model id, and loading checks
that the parent found there is still that model.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from mosvla_jax.errors import CheckpointError, InvalidInputError
from mosvla_jax.file_digest import DigestMismatchError, verify_digest, write_digest
from mosvla_jax.growing.forward import bind_grown_basis_fn
from mosvla_jax.growing.new_head import GrowSettings, make_new_head
from mosvla_jax.policy.trained_run import TrainedRun, load_trained_run

GROWN_FORMAT = "mosvla_jax.grown_run"
GROWN_VERSION = 1
GROWN_FILE = "grown.json"
HEAD_FOLDER = "new_head"


@dataclasses.dataclass
class Growth:
    """What a grown run records.

    parent: the parent run's folder (absolute); parent_model_id / parent_step / parent_num_basis: the model it
    grew from (k functions); new_basis: m; settings: the new settings, in the order of their rows;
    coefficients: (S, k + m) their rows of the grown table; statistics: {setting: OpenVLA-format statistics}
    of the new settings (empty when the model does not normalise actions); demonstrations: {"fingerprint",
    "count", "frames", "per_setting"}; grow: the GrowSettings; seconds: the growth's wall time; history: its
    loss curve.
    """

    parent: str
    parent_model_id: str
    parent_step: int
    parent_num_basis: int
    new_basis: int
    settings: list[str]
    coefficients: np.ndarray
    statistics: dict[str, Any]
    demonstrations: dict[str, Any]
    grow: dict[str, Any]
    seconds: float
    history: list[dict[str, float]]

    def to_json(self) -> dict[str, Any]:
        """The record as a JSON dict (coefficients as lists of floats)."""
        record = dataclasses.asdict(self)
        record["coefficients"] = np.asarray(self.coefficients, np.float32).tolist()
        return {"format": GROWN_FORMAT, "version": GROWN_VERSION, **record}


def is_grown_run(folder: str | Path) -> bool:
    """Whether `folder` holds a grown run (its grown.json)."""
    return (Path(folder) / GROWN_FILE).is_file()


def save_grown_run(folder: str | Path, growth: Growth, head: nnx.Module) -> Path:
    """Write a grown run to `folder` (which must not exist yet): into a staging folder beside it, sealed, then
    renamed, so a crash leaves no half-written run. Returns the folder."""
    folder = Path(folder).absolute()
    if folder.exists():
        raise InvalidInputError(f"{str(folder)!r} exists already; grow into a new folder (or delete that one first)")
    folder.parent.mkdir(parents=True, exist_ok=True)
    staging = folder.parent / f".{folder.name}.incomplete"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    try:
        checkpointer = ocp.StandardCheckpointer()
        checkpointer.save(staging / HEAD_FOLDER, nnx.state(head, nnx.Param))
        checkpointer.wait_until_finished()
        checkpointer.close()
        (staging / GROWN_FILE).write_text(json.dumps(growth.to_json(), indent=1) + "\n")
        write_digest(staging, facts={"finite": True})
        staging.rename(folder)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return folder


def read_growth(folder: str | Path) -> Growth:
    """The Growth of a grown run, its digest checked first. Raises CheckpointError naming what differs."""
    folder = Path(folder)
    try:
        verify_digest(folder)
    except FileNotFoundError:
        raise CheckpointError(
            f"the grown run in {str(folder)!r} has no digest: it was not completely written"
        ) from None
    except DigestMismatchError as error:
        raise CheckpointError(f"the grown run in {str(folder)!r} does not restore: {error}") from None
    record = json.loads((folder / GROWN_FILE).read_text())
    if record.get("format") != GROWN_FORMAT or record.get("version") != GROWN_VERSION:
        raise CheckpointError(
            f"{str(folder / GROWN_FILE)!r} is not a grown run of version {GROWN_VERSION} of this mosvla_jax"
        )
    fields = {f.name for f in dataclasses.fields(Growth)}
    values = {key: value for key, value in record.items() if key in fields}
    values["coefficients"] = np.asarray(values["coefficients"], np.float32)
    return Growth(**values)


def grown_model_id(parent_model_id: str, folder: Path) -> str:
    """16 hex digits of sha256 over the parent's model id and the grown run's digest file (which names every
    file's sha256): a different growth, or the same growth of another parent, is another model."""
    digest = hashlib.sha256(parent_model_id.encode())
    digest.update((folder / "mosvla_digest.json").read_bytes())
    return digest.hexdigest()[:16]


def grown_trained_run(
    parent: TrainedRun, growth: Growth, head: nnx.Module, model_id: str, folder: str | Path
) -> TrainedRun:
    """The TrainedRun of parent + new head (saved in `folder`): datasets = the parent's then the new settings;
    the table (D + S, k + m) with the parent's rows zero-padded; the basis (B, k + m, d_a); lineage = the
    parent's model id."""
    if parent.model_parts is None:
        raise InvalidInputError("this run holds no model parameters (was it built by hand?); load it from its folder")
    graphdef, state = parent.model_parts
    head_graphdef, head_state = nnx.split(head)
    padded = np.pad(parent.coefficients, ((0, 0), (0, growth.new_basis)))
    table = np.concatenate([padded, growth.coefficients]).astype(np.float32)
    statistics = dict(parent.statistics)
    statistics.update({name: {"action": stats} for name, stats in growth.statistics.items()})
    return dataclasses.replace(
        parent,
        datasets=[*parent.datasets, *growth.settings],
        coefficients=table,
        basis=bind_grown_basis_fn(graphdef, state, head_graphdef, head_state),
        statistics=statistics,
        model_id=model_id,
        parent_num_basis=parent.num_basis,
        lineage=(*parent.lineage, parent.model_id),
        workdir=str(folder),
    )


def load_grown_run(folder: str | Path, parent: str | Path | None = None, data_dir: str | None = None) -> TrainedRun:
    """Restore a grown run: its digest checked, its parent restored (from `parent`, default the folder it
    records) and checked to be the model it grew from, the new head restored.

    Raises:
      CheckpointError when the grown run's files changed or the parent is not the model it grew from.
    """
    folder = Path(folder)
    growth = read_growth(folder)
    parent_run = load_trained_run(parent or growth.parent, step=growth.parent_step, data_dir=data_dir)
    if parent_run.model_id != growth.parent_model_id:
        raise CheckpointError(
            f"the grown run in {str(folder)!r} grew from model {growth.parent_model_id}, but "
            f"{str(parent or growth.parent)!r} holds model {parent_run.model_id} at step {growth.parent_step}; "
            "pass the run it grew from as parent=..."
        )
    assert parent_run.model_parts is not None  # load_trained_run keeps them
    model, _ = nnx.merge(*parent_run.model_parts)
    try:
        settings = GrowSettings(**growth.grow)
    except TypeError as error:
        raise CheckpointError(f"{str(folder / GROWN_FILE)!r} records unknown grow settings ({error})") from None
    head = make_new_head(model.head, parent_run.config.model.head, settings, str(parent_run.config.model.dtype))
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), nnx.state(head, nnx.Param))
    checkpointer = ocp.StandardCheckpointer()
    try:
        restored = checkpointer.restore((folder / HEAD_FOLDER).absolute(), abstract)
    except (ValueError, OSError) as error:
        raise CheckpointError(f"the new head of {str(folder)!r} does not restore: {error}") from None
    finally:
        checkpointer.close()
    if not all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(restored)):
        raise CheckpointError(f"the new head of {str(folder)!r} holds NaN/inf parameters")
    nnx.update(head, restored)
    return grown_trained_run(parent_run, growth, head, grown_model_id(parent_run.model_id, folder), folder)
