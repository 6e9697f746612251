"""A skill: the coefficients one demonstration (or one training dataset) gives a MoS-VLA, with how they were
fitted, saved as a small JSON file (no pickle) that names the model it belongs to."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from mosvla_jax.errors import InvalidInputError

SKILL_FORMAT = "mosvla_jax.skill"
SKILL_VERSION = 1
STATISTICS_KEYS = ("q01", "q99", "min", "max", "mask")  # what un-normalising a skill's actions reads
# The largest |coefficient| a skill may hold. The fits of the shipped runs stay below 1 (largest table entry
# measured: 0.83, configs/robosuite.py and configs/tiny.py), and a coefficient scales with the ratio of a robot's
# action units to the training data's, so 1e4 leaves a robot in units 1000x smaller room; far above it a value is
# not a fit of this model, and it brings alpha . g(s) towards float32's overflow.
MAX_COEFFICIENT = 1e4
# The largest |value| of the statistics a skill un-normalises with (robot units: metres, radians, gripper 0-1).
MAX_STATISTIC = 1e6
FIELD_TYPES: dict[str, tuple[type, ...]] = {  # what each field of a skill file must be (JSON types)
    "model_id": (str,),
    "instruction": (str,),
    "source": (str,),
    "fit": (str,),
    "solver": (str,),
    "samples": (int,),
    "relative_residual": (int, float, type(None)),
    "unexplained": (int, float, type(None)),
    "forward_s": (int, float),
    "solve_s": (int, float),
    "action_statistics": (dict, type(None)),
}


@dataclasses.dataclass(frozen=True, eq=False)  # compare skills by to_json(): a field is an array
class Skill:
    """One context's policy inside a model's learned span: pi(s) = coefficients . g(s).

    model_id: the fingerprint of the model it was fitted for (MoSVLAPolicy.model_id); coefficients: (k,) float32;
    instruction: the demonstrated instruction ("" for a dataset's row); source: "demonstration" or
    "dataset:<name>"; fit / solver: how it was fitted (skills.fits.FITS, skills.solvers.SOLVERS); samples: the
    number of demonstration steps it was fitted to; relative_residual: sum|y - G alpha| / sum|y| on them;
    unexplained: skills.fits.unexplained_share on them; forward_s / solve_s: seconds spent forwarding the demo
    and solving; action_statistics: {"q01", "q99", "min", "max", "mask"} lists of d_a entries that its actions
    are un-normalised with, or None when the model acts in the robot's own units.
    """

    model_id: str
    coefficients: np.ndarray
    instruction: str = ""
    source: str = "demonstration"
    fit: str = ""
    solver: str = ""
    samples: int = 0
    relative_residual: float = float("nan")
    unexplained: float = float("nan")
    forward_s: float = 0.0
    solve_s: float = 0.0
    action_statistics: dict[str, list] | None = None

    def to_json(self) -> dict[str, Any]:
        """The skill as a JSON-serialisable dict (floats written exactly: float32 -> float64 is lossless)."""
        record = dataclasses.asdict(self)
        record["coefficients"] = [float(c) for c in np.asarray(self.coefficients, np.float32)]
        for key in ("relative_residual", "unexplained"):
            record[key] = None if math.isnan(record[key]) else float(record[key])
        return {"format": SKILL_FORMAT, "version": SKILL_VERSION, **record}

    def save(self, path: str | Path) -> Path:
        """Write the skill to `path` (JSON) atomically: a crash mid-write leaves the old file or none. Returns it."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(handle, "w") as out:
                json.dump(self.to_json(), out, indent=1)
            os.replace(temporary, path)
        except BaseException:
            Path(temporary).unlink(missing_ok=True)
            raise
        return path

    @classmethod
    def from_json(cls, record: Any, where: str = "the skill") -> Skill:
        """The Skill of a `to_json` dict. Raises InvalidInputError naming the field that is missing or bad."""
        if not isinstance(record, dict) or record.get("format") != SKILL_FORMAT:
            raise InvalidInputError(f"{where} is not a MoS-VLA skill (no 'format': {SKILL_FORMAT!r} field)")
        if record.get("version") != SKILL_VERSION:
            raise InvalidInputError(
                f"{where} has skill format version {record.get('version')!r}; this mosvla_jax reads version "
                f"{SKILL_VERSION}: adapt again from the demonstration"
            )
        names = {f.name for f in dataclasses.fields(cls)}
        missing = sorted({"model_id", "coefficients"} - set(record))
        if missing:
            raise InvalidInputError(f"{where} lacks the field(s) {missing}")
        values = {k: v for k, v in record.items() if k in names}
        values["coefficients"] = check_coefficients(record["coefficients"], where)
        for key, kinds in FIELD_TYPES.items():
            if key in values and not (isinstance(values[key], kinds) and not isinstance(values[key], bool)):
                expected = " or ".join("null" if k is type(None) else k.__name__ for k in kinds)
                raise InvalidInputError(f"{where}: field {key!r} must be {expected}, got {type(values[key]).__name__}")
        for key in ("relative_residual", "unexplained"):
            values[key] = float("nan") if values.get(key) is None else float(values[key])
        statistics = values.get("action_statistics")
        if statistics is not None:
            q01 = statistics.get("q01") if isinstance(statistics, dict) else None
            check_action_statistics(statistics, len(q01) if isinstance(q01, list) else -1, where)
        return cls(**values)

    @classmethod
    def load(cls, path: str | Path) -> Skill:
        """Read a skill written by `save`. Raises InvalidInputError when the file is missing, not JSON, or not a
        skill (MoSVLAPolicy.load_skill also checks that it belongs to the policy's model)."""
        path = Path(path)
        if not path.is_file():
            raise InvalidInputError(f"no skill file at {str(path)!r}; save one with skill.save(path)")
        try:
            record = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise InvalidInputError(f"{str(path)!r} is not a skill file (not JSON: {error})") from None
        except RecursionError:
            raise InvalidInputError(f"{str(path)!r} is not a skill file (JSON nested too deeply)") from None
        return cls.from_json(record, repr(str(path)))


def check_coefficients(values: Any, where: str = "the skill") -> np.ndarray:
    """`values` as the (k,) float32 coefficients of a skill. Raises InvalidInputError unless they are a non-empty
    list of numbers, finite in float32 and within +-MAX_COEFFICIENT."""
    try:
        coefficients = np.asarray(values, np.float64)
    except (TypeError, ValueError, OverflowError, RecursionError):
        raise InvalidInputError(f"{where}: 'coefficients' must be a non-empty list of numbers") from None
    if coefficients.ndim != 1 or not len(coefficients) or not np.isfinite(coefficients).all():
        raise InvalidInputError(f"{where}: 'coefficients' must be a non-empty list of finite numbers")
    with np.errstate(over="ignore"):
        if not np.isfinite(coefficients.astype(np.float32)).all():
            raise InvalidInputError(f"{where}: 'coefficients' must be finite numbers in float32 (|c| < 3.4e38)")
    if np.abs(coefficients).max() > MAX_COEFFICIENT:
        raise InvalidInputError(
            f"{where}: a coefficient of {np.abs(coefficients).max():.3g} is beyond +-{MAX_COEFFICIENT:g}, which "
            "no fit of a model gives; adapt again from the demonstration"
        )
    return coefficients.astype(np.float32)


def check_action_statistics(statistics: Any, action_dim: int, where: str = "action_statistics") -> None:
    """Raise InvalidInputError unless `statistics` has every STATISTICS_KEYS entry, each of `action_dim` values,
    finite numbers within +-MAX_STATISTIC (the mask: booleans)."""
    if not isinstance(statistics, dict):
        raise InvalidInputError(f"{where}: action_statistics must be a dict of {STATISTICS_KEYS}")
    for key in STATISTICS_KEYS:
        try:
            values = np.asarray(statistics.get(key), bool if key == "mask" else np.float64)
        except (TypeError, ValueError, OverflowError, RecursionError):
            values = np.zeros(0)
        if key not in statistics or values.shape != (action_dim,):
            raise InvalidInputError(f"{where}: action_statistics[{key!r}] must hold {action_dim} values")
        if key == "mask":
            if not all(isinstance(v, bool | np.bool_) for v in statistics[key]):
                raise InvalidInputError(f"{where}: action_statistics['mask'] must hold booleans")
        elif not (np.isfinite(values).all() and np.abs(values).max() <= MAX_STATISTIC):
            raise InvalidInputError(
                f"{where}: action_statistics[{key!r}] must be finite numbers within +-{MAX_STATISTIC:g}"
            )


def statistics_record(statistics: dict[str, Any]) -> dict[str, list]:
    """The STATISTICS_KEYS of OpenVLA-format action statistics as JSON lists (mask: bools; the others floats;
    a missing mask means all dimensions but the last, the gripper, as the data pipeline normalises)."""
    missing = [key for key in STATISTICS_KEYS[:4] if key not in statistics]
    if missing:
        raise InvalidInputError(f"action statistics lack {missing}; pass q01, q99, min, max (and mask) per dimension")
    q01 = np.asarray(statistics["q01"], np.float32)
    mask = statistics.get("mask", [True] * (len(q01) - 1) + [False])
    record: dict[str, list] = {
        k: [float(v) for v in np.asarray(statistics[k], np.float32)] for k in STATISTICS_KEYS[:4]
    }
    record["mask"] = [bool(m) for m in mask]
    return record
