"""Import robosuite with headless rendering, or say how to install it."""

from __future__ import annotations

import contextlib
import io
import logging
import os
import sys
from types import ModuleType

from mosvla_jax.errors import SimulatorNotInstalledError

INSTALL_HINT = (
    "install the simulator extra: `make venv-sim`, or `pip install -e '.[sim]'` and then "
    "`pip install --no-deps robosuite==1.5.2` (robosuite pins mink 0.0.5, which needs numpy < 2 and which "
    "only its humanoid whole-body IK uses; jax needs numpy >= 2)"
)


def import_robosuite() -> ModuleType:
    """Return the robosuite module, rendering offscreen through EGL unless MUJOCO_GL is already set.

    Raises:
      SimulatorNotInstalledError naming the install command when robosuite or mujoco is missing.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    logger = logging.getLogger("robosuite_logs")
    logger.propagate = False  # its banner would reach the root logger's handler, where absl or jax configured one
    try:
        # its import logs a banner of missing optional parts (macros file, robosuite_models, mink) through a
        # handler made on the spot; make it on a buffer, then keep only errors on stderr
        with contextlib.redirect_stderr(io.StringIO()) as banner:
            import robosuite
    except ImportError as error:  # robosuite itself, or one of its dependencies (mujoco, numba, cv2)
        raise SimulatorNotInstalledError(f"robosuite cannot be imported ({error}); {INSTALL_HINT}") from error
    logger.setLevel(logging.ERROR)
    for handler in logger.handlers:  # only the handler robosuite made on the buffer (a test runner has its own)
        if isinstance(handler, logging.StreamHandler) and handler.stream is banner:
            handler.setStream(sys.stderr)
    return robosuite
