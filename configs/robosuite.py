"""MoS-VLA and the single-head baseline on the robosuite settings: the paper's Table 1 (`make table1`).

Usage:
  python -m mosvla_jax.sim.robosuite.generate --config configs/robosuite.py     # the datasets
  python train.py --config configs/robosuite.py:mos_vla
  python train.py --config configs/robosuite.py:baseline
  python eval.py --config_of_runs ... (see the Makefile's table1 target)

Everything not set here is configs/tiny.py's recipe, unchanged (model, optimiser, warm-ups, calibration, fits);
the fields below are the ones the robosuite benchmark changes, each documented where it is set.
"""

from ml_collections import ConfigDict

from configs.tiny import METHODS
from configs.tiny import get_config as tiny_config
from mosvla_jax.sim.robosuite.settings import default_settings


def get_config(method: str = "mos_vla") -> ConfigDict:
    """Return the robosuite configuration for `method` ("mos_vla" or "baseline")."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r} in configs/robosuite.py:<method>; choose one of {METHODS}")
    c = tiny_config(method)
    c.workdir = f"runs/table1/{method}"
    c.data.data_dir = "data/robosuite"  # TFDS data_dir with one RLDS dataset per setting
    c.data.image_size = 64  # the front camera's frames as stored (the model reads them at model.image_size)
    # The settings (the paper's lab settings): mosvla_jax/sim/robosuite/settings.py documents their fields.
    c.data.datasets = default_settings()
    c.data.generator = ConfigDict()
    c.data.generator.simulator = "robosuite"  # these datasets come from mosvla_jax.sim.robosuite.generate
    c.data.generator.seed = 4321  # the datasets are a pure function of this seed and the settings
    c.data.generator.tasks = ("lift", "door")  # mosvla_jax/sim/robosuite/scenes.py, TASKS
    # the camera of each task's frames (scenes.py, CAMERAS): "front" (the paper's) or "wrist" (in the hand). Lift
    # through the front camera needs the block within ~1.5 px of the model's 32 px sideways, and one-shot MoS-VLA
    # lifted in 36% / 22% of the in-span settings' episodes; through the wrist camera the block fills the view as
    # the hand descends (benchmarks/README.md, "Table 1 in robosuite"). Door's hook works from the front (96-98%).
    c.data.generator.cameras = ConfigDict(dict(lift="wrist", door="front"))
    c.data.generator.train_episodes = 40  # successful expert episodes per setting in the train split (tasks alternate)
    c.data.generator.val_episodes = 8  # ... and in the val split
    c.data.generator.workers = 2  # settings generated at once, one process each (the data does not depend on it)
    # every episode of every setting draws its look from the same distribution, so the look never tells the setting
    c.data.generator.tints = ((1.0, 1.0, 1.0), (1.0, 0.92, 0.85), (0.85, 0.92, 1.0))  # RGB multipliers to pick from
    c.data.generator.camera_jitter = 0.01  # the camera moves by up to this many metres per axis
    # std of Gaussian noise on the sideways and up/down command the expert's robot executes (action units; 0.15 of
    # the controller's 5 cm step); the labels correct from the states reached (DART), as in configs/tiny.py
    c.data.generator.execution_noise = 0.15
    c.data.max_prompt_tokens = 20
    # closed loop (eval.py --closed_loop on these runs): robosuite acts, its `_check_success()` judges
    c.eval.closed_loop_episodes = 50  # per (setting, task); each MoS-VLA episode adapts to a demonstration of its own
    c.eval.closed_loop_max_steps = 80  # actions per closed-loop episode (the experts need 30-50, 80 at most)
    # (setting, task) pairs acted in at once, one process each (loading the runs itself); results do not depend on it
    c.eval.closed_loop_workers = 2
    c.eval.closed_loop_datasets = "held_out"  # "held_out" or "all": the settings the closed loop acts in
    return c
