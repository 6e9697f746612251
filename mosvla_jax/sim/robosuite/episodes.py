"""Expert episodes in a robosuite scene: what the datasets store and what a closed-loop demonstration is."""

from __future__ import annotations

import dataclasses

import numpy as np
from ml_collections import ConfigDict

from mosvla_jax.data.world.scene import Episode
from mosvla_jax.sim.robosuite.conventions import canonical_action, report_action
from mosvla_jax.sim.robosuite.experts import make_expert
from mosvla_jax.sim.robosuite.scenes import Look, TaskScene


@dataclasses.dataclass
class ExpertRun:
    """One expert episode: the Episode (frames, states, actions in the setting's convention, instruction) and
    whether robosuite's success check held within the task's horizon."""

    episode: Episode
    success: bool


def run_expert(
    scene: TaskScene,
    setting: ConfigDict,
    rng: np.random.Generator,
    look: Look,
    execution_noise: float,
    record: bool = True,
) -> ExpertRun:
    """Reset `scene` from `rng` and `look`, then let the task's expert act until success or the horizon.

    The expert's canonical actions are reported in `setting`'s convention (with its action noise from `rng`),
    and the setting's robot executes the reported action (`canonical_action`), so the stored actions are exactly
    what drove the robot. With `execution_noise` > 0 the robot adds Gaussian noise of that std to its sideways
    and up/down command, and the next label corrects from the state reached (DART). Frames are the camera image
    before each action (T of them for T actions); with `record` False only success is kept (empty arrays).
    """
    scene.reset(rng, look)
    expert = make_expert(scene.task.name)
    images, states, actions = [], [], []
    success = scene.success()
    for _ in range(scene.task.max_steps):
        if success:
            break
        reported = report_action(expert.act(scene), setting, rng)
        if record:
            images.append(scene.image())
            states.append(scene.state())
            actions.append(reported)
        executed = canonical_action(reported, setting)
        if execution_noise > 0:
            executed[1:3] = np.clip(executed[1:3] + rng.normal(0.0, execution_noise, size=2), -1.0, 1.0)
        scene.step(executed)
        success = scene.success()
    size = scene.image_size
    episode = Episode(
        images=np.stack(images) if images else np.zeros((0, size, size, 3), np.uint8),
        states=np.stack(states) if states else np.zeros((0, 7), np.float32),
        actions=np.stack(actions) if actions else np.zeros((0, 7), np.float32),
        instruction=scene.task.instruction,
    )
    return ExpertRun(episode, success)
