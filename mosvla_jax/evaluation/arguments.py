"""The checks of an evaluation's arguments that need nothing loaded: eval.py runs them before it imports jax and
TensorFlow (so a bad combination is refused at once), and `evaluate_runs` runs them for library callers."""

from __future__ import annotations

from collections.abc import Sequence

from mosvla_jax.errors import InvalidInputError

CALIBRATIONS = ("samples", "one_shot")  # sample sets, demonstration sets
SOURCES = ("memory", "stream")  # config.data.source


def check_evaluation_arguments(calibrations: Sequence[str], closed_loop: bool, source: str | None) -> None:
    """Refuse an unknown calibration or source, and a closed loop without the one-shot calibration it acts with.

    Args:
      calibrations: names from CALIBRATIONS; closed_loop: whether the closed loop runs; source: one of SOURCES, or
        None for each run's own config.data.source.
    Raises:
      InvalidInputError naming the argument and what it accepts.
    """
    for calibration in calibrations:
        if calibration not in CALIBRATIONS:
            raise InvalidInputError(f"unknown calibration {calibration!r}; choose from {CALIBRATIONS}")
    if closed_loop and "one_shot" not in calibrations:
        raise InvalidInputError(
            "closed loop acts with one-shot coefficients: evaluate with the demonstration sets too "
            "(--calibration both or one_shot)"
        )
    if source is not None and source not in SOURCES:
        raise InvalidInputError(f"unknown source {source!r}; choose from {SOURCES}")
