"""The tabletop world of the generated default dataset: state, scripted expert, renderer, lab conventions.

World: a table spanning [-1, 1]^2 in xy, heights z in [0, 1]. Three coloured blocks lie on it; a gripper
moves above it. The image is a top-down view: blocks are coloured squares, the gripper a square whose size
grows with its height (hollow when open, filled when closed) with a shadow marking its xy on the table. So
the canonical expert action is a function of the image and the instruction alone, and a lab's convention
(how it *reports* that action) is not visible in the image.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from ml_collections import ConfigDict

from mosvla_jax.errors import InvalidInputError

COLORS: dict[str, tuple[int, int, int]] = {"red": (220, 40, 40), "green": (40, 190, 60), "blue": (40, 80, 230)}
TASKS = ("pick up the {color} block", "touch the {color} block", "move above the {color} block")
ACTION_DIM = 7
MAX_STEP = 0.1  # largest xyz move per step (world units); actions are reported in units of MAX_STEP
TRAVEL_Z, TOUCH_Z, LIFT_Z = 0.8, 0.1, 0.6
GRASP_RADIUS = 0.05  # a closing gripper grasps a block whose centre is this close in xy
GRASP_HEIGHT_TOLERANCE = 0.05  # ... and whose gripper is at most this far above TOUCH_Z
LIFT_SUCCESS_HEIGHT = 0.3  # pick-up succeeds once the held target block is this high above the table
SUCCESS_XY_TOLERANCE = GRASP_RADIUS  # touch / move above: gripper this close in xy to the target block
SUCCESS_Z_TOLERANCE = 0.05  # touch: gripper at most this far above TOUCH_Z
SUCCESS_TRAVEL_Z_TOLERANCE = 0.1  # move above: gripper at most this far below TRAVEL_Z
_TABLE = np.array([150, 130, 110], np.float32)


def task_name(task: int) -> str:
    """The task's template text without the object, e.g. "pick up" for TASKS[0]."""
    return TASKS[task].split(" the ")[0]


def task_family(instruction: str) -> str:
    """The task an instruction asks for without its object ("pick up the red block" -> "pick up"); an
    instruction of no TASKS template (a real dataset's) is its own task."""
    for task in range(len(TASKS)):
        if instruction.startswith(task_name(task) + " "):
            return task_name(task)
    return instruction


@dataclasses.dataclass
class WorldState:
    """Everything the expert and renderer need.

    gripper: (4,) x, y, z, open (1 open, 0 closed); blocks: (3, 3) xyz per colour in COLORS order;
    held: index of the block held or -1; target: index of the instructed block; task: index into TASKS.
    """

    gripper: np.ndarray
    blocks: np.ndarray
    held: int
    target: int
    task: int

    @property
    def instruction(self) -> str:
        """The natural-language instruction of this episode."""
        return TASKS[self.task].format(color=list(COLORS)[self.target])


def sample_world(rng: np.random.Generator, task: int | None = None, target: int | None = None) -> WorldState:
    """Draw a random scene and task: blocks at least 0.35 apart, gripper at travel height, open.

    `task` (index into TASKS) and `target` (block index) fix those instead of the random draw; the rng is
    consumed the same either way, so the scene drawn with or without them is the same.
    """
    while True:
        blocks_xy = rng.uniform(-0.75, 0.75, size=(3, 2))
        gaps = np.linalg.norm(blocks_xy[:, None] - blocks_xy[None], axis=-1) + 10 * np.eye(3)
        if gaps.min() >= 0.35:
            break
    blocks = np.concatenate([blocks_xy, np.zeros((3, 1))], axis=1)
    gripper = np.array([*rng.uniform(-0.9, 0.9, size=2), TRAVEL_Z, 1.0])
    drawn_target, drawn_task = int(rng.integers(3)), int(rng.integers(len(TASKS)))
    return WorldState(
        gripper=gripper,
        blocks=blocks,
        held=-1,
        target=drawn_target if target is None else int(target),
        task=drawn_task if task is None else int(task),
    )


def expert_action(world: WorldState) -> tuple[np.ndarray, bool]:
    """The canonical expert: approach the target in xy, then descend / grasp / lift depending on the task.

    Returns the action (7,) = (dx, dy, dz, droll, dpitch, dyaw, gripper with 1 = open), translations in units
    of MAX_STEP so they lie in [-1, 1], and whether the task is already complete (then the action is "stay").
    """
    x, y, z, open_ = world.gripper
    target = world.blocks[world.target]
    to_target = target[:2] - np.array([x, y])
    dist = float(np.linalg.norm(to_target))
    action = np.zeros(ACTION_DIM)
    action[6] = open_
    if world.held == world.target:  # grasped: lift
        done = z >= LIFT_Z - 1e-6
        action[2] = 0.0 if done else min(MAX_STEP, LIFT_Z - z) / MAX_STEP
        action[6] = 0.0
        return action, done
    if dist > 1e-6:  # approach in xy at constant height
        step = min(MAX_STEP, dist)
        action[:2] = to_target / dist * step / MAX_STEP
        return action, False
    task = TASKS[world.task]
    if task.startswith("move above"):
        return action, True
    if z > TOUCH_Z + 1e-6:  # descend
        action[2] = -min(MAX_STEP, z - TOUCH_Z) / MAX_STEP
        return action, False
    if task.startswith("touch"):
        return action, True
    action[6] = 0.0  # close on the block
    return action, False


# The scripted expert stops approaching only at an exact waypoint, which noisy execution never hits: the
# corrective expert treats a waypoint this close as reached and corrects the residual offset in the same step.
EXPERT_WAYPOINT_TOLERANCE = 0.025


def corrective_expert_action(world: WorldState) -> tuple[np.ndarray, bool]:
    """The scripted expert made robust to noisy execution: the expert of the data and of the closed loop.

    Within EXPERT_WAYPOINT_TOLERANCE of the target's xy (and of touch height) it plans from the waypoint and adds
    the correction towards it, so a gripper pushed off the target during the descent is steered back while it
    descends, and a last approach step that short also starts the descent; a gripper closed on nothing (a
    missed grasp) is opened first, so the grasp is retried. Everywhere else it equals `expert_action`.

    Returns the canonical action (7,) and whether the task is complete (as `expert_action`).
    """
    if world.gripper[3] < 0.5 and world.held != world.target:
        action = np.zeros(ACTION_DIM)
        action[6] = 1.0
        return action, False
    planned = dataclasses.replace(world, gripper=world.gripper.copy())
    target_xy = world.blocks[world.target, :2]
    if world.held != world.target and np.linalg.norm(target_xy - world.gripper[:2]) <= EXPERT_WAYPOINT_TOLERANCE:
        planned.gripper[:2] = target_xy
        if abs(world.gripper[2] - TOUCH_Z) <= EXPERT_WAYPOINT_TOLERANCE:
            planned.gripper[2] = TOUCH_Z
    action, done = expert_action(planned)
    action[:3] += (planned.gripper[:3] - world.gripper[:3]) / MAX_STEP
    return action, done


def apply_action(world: WorldState, action: np.ndarray) -> None:
    """Execute a canonical action (7,) in place: move the gripper, grasp or release, carry a held block."""
    world.gripper[:3] = np.clip(world.gripper[:3] + MAX_STEP * action[:3], [-1, -1, 0], [1, 1, 1])
    closing = action[6] < 0.5 <= world.gripper[3]
    world.gripper[3] = float(action[6] >= 0.5)
    if closing:
        near = np.linalg.norm(world.blocks[:, :2] - world.gripper[:2], axis=-1)
        candidate = int(np.argmin(near))
        # a gripper up to GRASP_HEIGHT_TOLERANCE above touch height still closes on the block (the expert of the
        # data always closes exactly at TOUCH_Z, so this only matters in closed loop)
        if near[candidate] < GRASP_RADIUS and world.gripper[2] <= TOUCH_Z + GRASP_HEIGHT_TOLERANCE:
            world.held = candidate
    if world.gripper[3] >= 0.5:
        world.held = -1
    if world.held >= 0:
        world.blocks[world.held] = [world.gripper[0], world.gripper[1], max(0.0, world.gripper[2] - TOUCH_Z)]


def task_success(world: WorldState) -> bool:
    """Whether the instructed task is accomplished in this state (the closed-loop success criterion).

    pick up: the target block is held and at least LIFT_SUCCESS_HEIGHT above the table; touch: the gripper is
    within SUCCESS_XY_TOLERANCE of the target in xy and at most SUCCESS_Z_TOLERANCE above TOUCH_Z; move above:
    within SUCCESS_XY_TOLERANCE in xy and at most SUCCESS_TRAVEL_Z_TOLERANCE below TRAVEL_Z.
    """
    target = world.blocks[world.target]
    xy_close = float(np.linalg.norm(world.gripper[:2] - target[:2])) <= SUCCESS_XY_TOLERANCE
    z = world.gripper[2]
    task = TASKS[world.task]
    if task.startswith("pick up"):
        return world.held == world.target and target[2] >= LIFT_SUCCESS_HEIGHT
    if task.startswith("touch"):
        return xy_close and z <= TOUCH_Z + SUCCESS_Z_TOLERANCE
    return xy_close and z >= TRAVEL_Z - SUCCESS_TRAVEL_Z_TOLERANCE


CAMERAS = ("top_down", "gripper")
GRIPPER_CAMERA_SCALE = 1.0  # world distance at which the gripper camera's lens has compressed an offset by tanh(1)


@dataclasses.dataclass
class View:
    """How one episode looks: RGB multiplier tint (3,), camera shift (dx, dy) in pixels of a 64 px image, and the
    camera (one of CAMERAS).

    "top_down": a fixed camera over the table, the table's [-1, 1]^2 filling the image.
    "gripper": a camera carried above the gripper, looking down, axis-aligned with the table (it does not turn
      with a lab's convention), through a wide-angle lens: a point at offset v from the gripper in xy appears at
      u / |u| * tanh(|u| / GRIPPER_CAMERA_SCALE) in the same image coordinates, u = m v, so at travel height the
      scale near the gripper is the top-down camera's and the whole table stays in view. With camera_height
      c > 0 the camera is c above the gripper and sees in perspective: an object at height h is magnified by
      m = (TRAVEL_Z + c) / (z + c - h) (its offset and its size), so the table grows as the gripper descends,
      as through a wrist camera; c = 0 is an orthographic camera (m = 1 at every height).
    """

    tint: np.ndarray
    camera_shift: np.ndarray
    camera: str = "top_down"
    distractors: int = 2  # how many blocks besides the target are drawn (the others are on the table, unseen)
    block_size: float = 3.0  # half the side of a block on the table, in pixels of a 64 px image
    camera_height: float = 0.0  # the gripper camera's height above the gripper (world units); 0 = orthographic


def sample_view(rng: np.random.Generator, lab: ConfigDict, generator: ConfigDict) -> View:
    """Per-episode look: a tint from `generator.tints` and a shift within +-`generator.max_camera_shift`, drawn
    the same way for every lab (so the look never identifies the lab), times / plus the lab's own fixed offset."""
    camera = str(generator.camera)
    if camera not in CAMERAS:
        raise InvalidInputError(f"config.data.generator.camera={camera!r} is not a camera; choose one of {CAMERAS}")
    tint = np.asarray(generator.tints[int(rng.integers(len(generator.tints)))], np.float32)
    shift = rng.integers(-generator.max_camera_shift, generator.max_camera_shift + 1, size=2)
    distractors = int(generator.distractors)
    if not 0 <= distractors <= 2:
        raise InvalidInputError(
            f"config.data.generator.distractors={distractors} must be 0, 1 or 2 (blocks "
            "besides the target that the camera shows)"
        )
    camera_height = float(generator.camera_height)
    if not (np.isfinite(camera_height) and camera_height >= 0):
        raise InvalidInputError(
            f"config.data.generator.camera_height={camera_height} must be a finite number >= 0 "
            "(the gripper camera's height above the gripper; 0 = orthographic)"
        )
    return View(
        tint=tint * np.asarray(lab.tint, np.float32),
        camera_shift=shift + np.asarray(lab.camera_shift),
        camera=camera,
        distractors=distractors,
        block_size=float(generator.block_size),
        camera_height=camera_height,
    )


def render(world: WorldState, size: int, view: View) -> np.ndarray:
    """Render the top-down view as uint8 RGB (size, size, 3) with the episode's camera shift and tint."""
    image = np.broadcast_to(_TABLE, (size, size, 3)).copy()
    scale = size / 64.0

    perspective = view.camera == "gripper" and view.camera_height > 0

    def magnification(height: float) -> float:
        if not perspective:
            return 1.0
        return (TRAVEL_Z + view.camera_height) / max(world.gripper[2] + view.camera_height - height, 1e-3)

    def to_pixel(xy: np.ndarray, height: float = 0.0) -> tuple[float, float]:
        if view.camera == "gripper":
            xy = _gripper_lens(magnification(height) * (np.asarray(xy, np.float64) - world.gripper[:2]))
        col = (xy[0] + 1) / 2 * (size - 1) + view.camera_shift[0] * scale
        row = (1 - (xy[1] + 1) / 2) * (size - 1) + view.camera_shift[1] * scale
        return row, col

    def square(center: tuple[float, float], half: float, color, hollow: bool = False) -> None:
        r0, r1 = int(round(center[0] - half)), int(round(center[0] + half)) + 1  # noqa: RUF046 (numpy floats)
        c0, c1 = int(round(center[1] - half)), int(round(center[1] + half)) + 1  # noqa: RUF046 (numpy floats)
        rs, cs = slice(max(r0, 0), max(min(r1, size), 0)), slice(max(c0, 0), max(min(c1, size), 0))
        patch = image[rs, cs]
        if hollow and patch.shape[0] > 2 and patch.shape[1] > 2:
            inner = patch[1:-1, 1:-1].copy()
            patch[...] = color
            patch[1:-1, 1:-1] = inner
        else:
            patch[...] = color

    shown = [*[i for i in range(3) if i != world.target][: view.distractors], world.target]
    # lifted blocks drawn last; at equal height the instructed block is drawn last, so it is never hidden
    order = sorted(shown, key=lambda i: world.blocks[i, 2])
    for i in order:
        height = world.blocks[i, 2]
        # the orthographic cameras draw a lifted block larger; the perspective camera's magnification does that
        grow = magnification(height) if perspective else 1 + 0.5 * height
        square(to_pixel(world.blocks[i, :2], height), view.block_size * scale * grow, COLORS[list(COLORS)[i]])
    x, y, z, open_ = world.gripper
    square(to_pixel(np.array([x, y])), 1.0 * scale, (60, 50, 45))  # shadow
    square(to_pixel(np.array([x, y])), (2.0 + 5.0 * z) * scale, (245, 245, 245), hollow=open_ >= 0.5)
    image *= view.tint
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


def _gripper_lens(offset: np.ndarray) -> np.ndarray:
    """Where an xy offset (2,) from the gripper appears through the gripper camera's lens (see View)."""
    distance = float(np.linalg.norm(offset))
    if distance < 1e-12:
        return np.zeros(2)
    return offset / distance * np.tanh(distance / GRIPPER_CAMERA_SCALE)


def report_action(canonical: np.ndarray, lab: ConfigDict, rng: np.random.Generator) -> np.ndarray:
    """Map a canonical action (7,) to the lab's reporting convention (rotation, mirror, gain, gripper)."""
    theta = np.deg2rad(lab.rotation_deg)
    rotation = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    action = canonical.astype(np.float64).copy()
    action[:2] = rotation @ action[:2]
    if lab.mirror_x:
        action[0] = -action[0]
    action[:3] = lab.gain * action[:3] + rng.normal(0.0, lab.action_noise, size=3)
    if lab.gripper_inverted:
        action[6] = 1.0 - action[6]
    return action.astype(np.float32)


def execute_reported_action(world: WorldState, reported: np.ndarray, lab: ConfigDict) -> None:
    """The lab's robot executes an action (7,) given in the lab's convention, in place.

    Inverts the deterministic part of `report_action` (gripper flip, gain, mirror, rotation) and applies the
    canonical action; translations are clipped to [-1, 1] (at most MAX_STEP per axis and step). Reporting with
    action_noise = 0 and then executing equals `apply_action` of the canonical action (up to float32 rounding).
    """
    action = np.asarray(reported, np.float64).copy()
    if lab.gripper_inverted:
        action[6] = 1.0 - action[6]
    action[:3] = action[:3] / lab.gain
    if lab.mirror_x:
        action[0] = -action[0]
    theta = np.deg2rad(lab.rotation_deg)
    rotation = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    action[:2] = rotation.T @ action[:2]
    action[:3] = np.clip(action[:3], -1.0, 1.0)
    apply_action(world, action)


@dataclasses.dataclass
class Episode:
    """One expert episode: images (T, H, W, 3) uint8, states (T, 7), actions (T, 7) in the lab's convention."""

    images: np.ndarray
    states: np.ndarray
    actions: np.ndarray
    instruction: str


def rollout(
    rng: np.random.Generator, lab: ConfigDict, generator: ConfigDict, image_size: int, task: int | None = None
) -> Episode:
    """Run the expert in a fresh random scene and view until the task is done (or
    `generator.max_episode_steps`); record every step. `task` (index into TASKS) fixes the task (default: drawn).

    With `generator.execution_noise` > 0 the robot executes each expert action with Gaussian noise of that std
    added to its xyz part (in action units, before the [-1, 1] clip), and the next label is the corrective
    expert's action in the state actually reached (noise injection, as DART collects demonstrations): the data
    then shows how to return to the path, which a policy that never leaves it exactly has to know. Without
    noise the plain `expert_action` acts (its path is exact, and the data as generated before the option).
    """
    world = sample_world(rng, task=task)
    view = sample_view(rng, lab, generator)
    execution_noise = float(generator.execution_noise)
    expert = corrective_expert_action if execution_noise > 0 else expert_action
    images, states, actions = [], [], []
    for _ in range(generator.max_episode_steps):
        canonical, done = expert(world)
        images.append(render(world, image_size, view))
        states.append(np.array([*world.gripper[:3], 0.0, 0.0, 0.0, world.gripper[3]], np.float32))
        actions.append(report_action(canonical, lab, rng))
        if done:
            break
        executed = canonical.copy()
        if execution_noise > 0:
            executed[:3] = np.clip(executed[:3] + rng.normal(0.0, execution_noise, size=3), -1.0, 1.0)
        apply_action(world, executed)
    return Episode(np.stack(images), np.stack(states), np.stack(actions), world.instruction)
