"""Episodes that differ in everything an episode can differ in, rolled out in lockstep, each equal to itself alone.

`rollout_lockstep` steps every episode of a lab with one batched policy call over the episodes still running;
the closed loop's MoS-VLA policy (`model_policy`) looks up each running episode's coefficients and forwards the
batch padded to a fixed size. A batch whose episodes share a scene, a task or a skill cannot tell "each episode
its own" from "every episode the first's"; here every episode draws its own scene (seed), the look of its own
lab (tint, camera shift), its own task (and so instruction) and its own coefficients, in a lab drawn per batch.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mosvla_jax import MoSVLAPolicy
from mosvla_jax.data.world.scene import ACTION_DIM, TASKS, TOUCH_Z, View, WorldState, task_success
from mosvla_jax.evaluation.closed_loop import Policy, Rollouts, rollout_lockstep, sample_scenes
from mosvla_jax.evaluation.closed_loop_eval import model_policy

# slow: ~8 s for its 8 batches (each rolled out together, then episode by episode), but it acts through the shared
# short trained runs (tests/conftest.py), ~2 min to train, which make test-fast leaves out
pytestmark = [
    pytest.mark.slow,
    pytest.mark.filterwarnings("ignore::mosvla_jax.policy.policy.PoorFitWarning"),
]

PAD_TO = 8  # the closed loop's forward batch: every call, batched or alone, runs the one compiled shape
MAX_STEPS = 30  # the tiny config's eval.closed_loop_max_steps
# Actions: one episode's row of a forward whose other rows differ, float32 (as tests/policy/test_mixed_batches.py).
# Frames and success are compared exactly: with actions equal to float32 rounding, a block lands on another pixel
# only if it lies within ~1e-6 px of a rounding boundary.
RTOL = ATOL = 1e-5


@pytest.fixture(scope="module")
def run(trained_runs: dict[str, dict]) -> MoSVLAPolicy:
    return MoSVLAPolicy.load(trained_runs["mos_vla"]["workdir"])


def _episodes(
    run: MoSVLAPolicy, seed: int, count: int, solved: bool
) -> tuple[list[WorldState], list[View], list[np.ndarray]]:
    """`count` episodes, each its own scene seed, the look of a lab of its own (tint, camera shift), a task of
    its own (every task once as far as `count` allows) and coefficients of its own (a training dataset's plus
    noise); if `solved`, one touch or move-above episode starts with its gripper where its task is done (it
    ends before any action, so from the first step the batch's rows are not the episodes). Returns the worlds,
    views and coefficients (k,)."""
    rng = np.random.default_rng(seed)
    labs = list(run.config.data.datasets)
    tasks = list(rng.permutation(len(TASKS)))[:count] + list(rng.integers(0, len(TASKS), max(0, count - len(TASKS))))
    worlds, views, alphas = [], [], []
    for task in tasks:
        look = labs[int(rng.integers(len(labs)))]
        # sample_scenes seeds by (seed, lab, task): a seed per episode makes scenes of one (lab, task) differ
        seed_e = int(rng.integers(2**31))
        w, v = sample_scenes(run.config.data.datasets[look], run.config.data.generator, int(task), 1, seed_e, look)
        worlds += w
        views += v
        base = run.coefficients[int(rng.integers(len(run.datasets)))]
        alphas.append((base + rng.normal(0, 0.3, run.num_basis)).astype(np.float32))
    if solved:  # the first two tasks differ, so one of them is touch or move above
        world = worlds[int(rng.choice([e for e, t in enumerate(tasks) if TASKS[t].startswith(("touch", "move"))]))]
        world.gripper[:2] = world.blocks[world.target, :2]
        if TASKS[world.task].startswith("touch"):
            world.gripper[2] = TOUCH_Z
        assert task_success(world)
    return worlds, views, alphas


def _recording(run: MoSVLAPolicy, worlds: list[WorldState], alphas: list[np.ndarray]) -> tuple[Policy, dict]:
    """The closed loop's policy for these episodes, recording the actions it returns: (policy, {id(world):
    [action (7,) per step]})."""
    inner = model_policy(run, {id(w): a for w, a in zip(worlds, alphas, strict=True)}, PAD_TO)
    actions: dict[int, list[np.ndarray]] = {id(w): [] for w in worlds}

    def policy(images: np.ndarray, instructions: list[str], running: list[WorldState]) -> np.ndarray:
        out = inner(images, instructions, running)
        for world, action in zip(running, out, strict=True):
            actions[id(world)].append(action.copy())
        return out

    return policy, actions


def _rollout(
    run: MoSVLAPolicy, worlds: list[WorldState], views: list[View], alphas: list[np.ndarray], lab_name: str
) -> tuple[Rollouts, list[np.ndarray]]:
    """Roll out copies of `worlds` in lockstep in lab `lab_name`: (Rollouts with frames, per episode its
    actions (steps, 7))."""
    worlds = copy.deepcopy(worlds)
    policy, actions = _recording(run, worlds, alphas)
    lab = run.config.data.datasets[lab_name]
    rollouts = rollout_lockstep(policy, worlds, views, lab, int(run.config.data.image_size), MAX_STEPS, record=True)
    return rollouts, [np.reshape(actions[id(w)], (-1, ACTION_DIM)) for w in worlds]


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**16), count=st.integers(2, 6), lab_index=st.integers(0, 2**8), solved=st.booleans())
def test_each_episode_of_a_mixed_lockstep_rollout_is_that_episode_alone(
    run: MoSVLAPolicy, seed: int, count: int, lab_index: int, solved: bool
) -> None:
    """Each of 2-6 episodes (own scene, lab look, task, coefficients; maybe one done from the start) rolled out
    in lockstep with the closed loop's batched MoS-VLA policy, in a lab drawn per batch, equals that episode
    rolled out alone: the same success, steps to success, frames and actions at every step. False if the
    lockstep rollout or the closed-loop policy mixed episodes: gave one episode another's coefficients,
    instruction or image, executed an action on the wrong world, rendered or recorded a frame in the wrong
    episode's slot, kept stepping an episode after its success or dropped the wrong one from the running set."""
    worlds, views, alphas = _episodes(run, seed, count, solved)
    lab_name = sorted(run.config.data.datasets)[lab_index % len(run.config.data.datasets)]
    assert len({w.instruction for w in worlds}) >= 2  # instructions (tasks) differ within the batch
    together, together_actions = _rollout(run, worlds, views, alphas, lab_name)
    assert together.frames is not None
    assert together.frames.shape[:2] == (count, MAX_STEPS + 1)
    for e in range(count):
        alone, alone_actions = _rollout(run, worlds[e : e + 1], views[e : e + 1], alphas[e : e + 1], lab_name)
        assert alone.frames is not None
        assert together.success[e] == alone.success[0], f"episode {e}"
        assert together.steps_to_success[e] == alone.steps_to_success[0], f"episode {e}"
        assert together.instructions[e] == alone.instructions[0] == worlds[e].instruction
        assert together_actions[e].shape == alone_actions[0].shape, f"episode {e}: steps acted"
        np.testing.assert_allclose(together_actions[e], alone_actions[0], rtol=RTOL, atol=ATOL, err_msg=f"episode {e}")
        np.testing.assert_array_equal(together.frames[e], alone.frames[0], err_msg=f"episode {e}")
