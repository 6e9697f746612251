"""What the mixed-batch tests draw rows from: prompts that differ in their tokens, and action statistics that
differ in every field, so that a batch whose rows share the first row's of either is told from a correct one."""

from __future__ import annotations

import numpy as np

from mosvla_jax.data.world.scene import COLORS, TASKS

# prompts of the generated world (its tokenizer's), of different tasks and colours, and so of different tokens
INSTRUCTIONS = tuple(task.format(color=color) for task, color in zip(TASKS, list(COLORS)[::-1], strict=True))


def random_statistics(rng: np.random.Generator, action_dim: int) -> dict[str, list]:
    """Action statistics of one made-up dataset: q01 / q99 / min / max (action_dim,) with min < q01 < q99 < max,
    and a random normalisation mask."""
    low = rng.uniform(-2.0, 0.0, action_dim)
    high = low + rng.uniform(0.1, 3.0, action_dim)
    mask = [bool(m) for m in rng.integers(0, 2, action_dim)]
    return {
        "q01": low.tolist(),
        "q99": high.tolist(),
        "min": (low - 1).tolist(),
        "max": (high + 1).tolist(),
        "mask": mask,
    }
