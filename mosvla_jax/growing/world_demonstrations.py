"""Expert demonstrations of a lab of the generated world, as growing takes them: the scripted expert acting in
fresh scenes, recorded exactly as the dataset generator records an episode (with its DART noise injection)."""

from __future__ import annotations

import zlib

import numpy as np
from ml_collections import ConfigDict

from mosvla_jax.data.world.scene import TASKS, rollout
from mosvla_jax.growing.demonstrations import Demonstration


def expert_demonstrations(
    lab: ConfigDict, generator: ConfigDict, image_size: int, count: int, seed: int, setting: str
) -> list[Demonstration]:
    """`count` expert episodes of `lab` (a `labs.lab(...)` ConfigDict) whose tasks cycle through TASKS (episode i
    shows task i mod 3), at `image_size` px, from scenes seeded by (seed, crc32 of `setting`): a pure function of
    its arguments. Returns them as Demonstrations of `setting`."""
    rng = np.random.default_rng([int(seed), zlib.crc32(setting.encode()), 29])
    demos = []
    for index in range(int(count)):
        episode = rollout(rng, lab, generator, image_size, task=index % len(TASKS))
        demos.append(Demonstration(episode.images, episode.instruction, episode.actions, setting))
    return demos
