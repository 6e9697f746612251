"""benchmarks/closed_loop_fits.py: variant parsing and the failure modes of hand-built episodes."""

import numpy as np
import pytest

from benchmarks.closed_loop_fits import failure_mode, parse_variant
from mosvla_jax.data.world.scene import LIFT_SUCCESS_HEIGHT, TOUCH_Z, TRAVEL_Z

PICK_UP, TOUCH, MOVE_ABOVE = 0, 1, 2
TARGET = np.array([0.3, -0.2, 0.0])


def _state(x, y, z, held=-1, block_z=0.0, open_=1.0):
    """One recorded state: gripper (x, y, z, open), held block, target block position."""
    return np.array([x, y, z, open_]), held, np.array([TARGET[0], TARGET[1], block_z])


def test_variants_parse_into_fits_and_calibration_sets():
    assert parse_variant("lad_span:one_shot")[1].demos == 1
    assert parse_variant("lad:demos4")[1].demos == 4
    assert parse_variant("lstsq:samples512")[1].samples == 512
    with pytest.raises(SystemExit, match="unknown fit"):
        parse_variant("ridge:one_shot")
    with pytest.raises(SystemExit, match="unknown calibration"):
        parse_variant("lad:demos")


def test_each_stage_that_was_never_reached_names_the_failure():
    far = _state(-0.5, 0.5, TRAVEL_Z)
    above = _state(0.3, -0.2, TRAVEL_Z)
    above_low = _state(0.31, -0.2, TRAVEL_Z - 0.3)
    down = _state(0.3, -0.21, TOUCH_Z)
    assert failure_mode(PICK_UP, [far, far], 0) == "aim"
    assert failure_mode(TOUCH, [far, above, above_low], 0) == "descend"
    assert failure_mode(PICK_UP, [far, above, down, down], 0) == "grasp"  # at the block, never closed on it
    assert failure_mode(PICK_UP, [far, above, down, _state(0.3, -0.2, TOUCH_Z, held=1, open_=0.0)], 0) == "wrong block"
    holding = _state(0.3, -0.2, TOUCH_Z + LIFT_SUCCESS_HEIGHT / 2, held=0, block_z=LIFT_SUCCESS_HEIGHT / 2, open_=0.0)
    assert failure_mode(PICK_UP, [far, above, down, holding], 0) == "lift"
    assert failure_mode(MOVE_ABOVE, [far, above_low], 0) == "height"
    assert failure_mode(MOVE_ABOVE, [far, _state(0.1, 0.1, TRAVEL_Z)], 0) == "aim"
