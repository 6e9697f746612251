"""One robosuite task as a scene: a Panda restricted to sideways and up/down motion, seen by one front camera.

`TaskScene` owns one robosuite environment (made once, reset per episode) and adds what the paper's protocol
needs on top of it: objects placed along the sideways axis only, a robot that holds its forward/backward position
and its orientation (the lab's robot executes canonical actions, conventions.py), a front camera aimed at the
workspace whose pose and tint each episode draws (`Look`), and success by the task's own `_check_success()`.
Rendering shows the collision geoms only (robosuite's `render_collision_mesh`): ~8 ms a frame on the CPU
against 70-110 ms with the Panda's visual meshes, and the arm, table, cube and door are all in it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from ml_collections import ConfigDict
from scipy.spatial.transform import Rotation

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.sim.robosuite.conventions import ACTION_DIM, robosuite_action
from mosvla_jax.sim.robosuite.install import import_robosuite

# the cameras a scene can see through (robosuite's names): "front", robosuite's front camera moved onto the task's
# workspace at every reset (the paper's), or "wrist", the camera in the Panda's hand, looking down past the fingers
CAMERAS = {"front": "frontview", "wrist": "robot0_eye_in_hand"}
CONTROL_FREQ = 20  # robosuite's default control rate (Hz)
HOLD_GAIN = 1.0  # the robot's own correction of forward/backward drift and orientation, per step
POSITION_LIMIT, ROTATION_LIMIT = 0.05, 0.5  # OSC_POSE's largest step (m, rad) for an input of 1


@dataclasses.dataclass(frozen=True)
class Task:
    """One task: robosuite environment, instruction, camera aim, horizon.

    env_name: robosuite's environment; instruction: the prompt; look_at / eye: the front camera's aim and position
    (world metres) before the episode's jitter; fovy: its vertical field of view (degrees); wrist_yaw: radians
    added to the Panda's last joint at reset (the door's handle is hooked with the hand turned a quarter);
    max_steps: the closed-loop horizon (actions) and the longest expert episode.
    """

    name: str
    env_name: str
    instruction: str
    look_at: tuple[float, float, float]
    eye: tuple[float, float, float]
    fovy: float
    wrist_yaw: float
    max_steps: int
    env_kwargs: tuple[tuple[str, Any], ...] = ()


TASKS: dict[str, Task] = {
    "lift": Task(
        name="lift",
        env_name="Lift",
        instruction="lift the red block",
        look_at=(-0.1, 0.0, 0.95),
        eye=(0.6, 0.0, 1.12),
        fovy=38.0,
        wrist_yaw=0.0,
        max_steps=80,
    ),
    "door": Task(
        name="door",
        env_name="Door",
        instruction="open the door",
        look_at=(-0.1, -0.15, 1.1),
        eye=(0.6, -0.15, 1.22),
        fovy=40.0,
        wrist_yaw=np.pi / 2,
        max_steps=80,
        env_kwargs=(("use_latch", False),),  # the latch off: the hooked handle only has to be pulled
    ),
}


def task(name: str) -> Task:
    """The Task called `name`; raises InvalidInputError listing the tasks for an unknown one."""
    if name not in TASKS:
        raise InvalidInputError(f"unknown robosuite task {name!r}; choose from {sorted(TASKS)}")
    return TASKS[name]


@dataclasses.dataclass
class Look:
    """How one episode looks: an RGB multiplier (3,) on the image and the camera offset (3,) in metres."""

    tint: np.ndarray
    camera_offset: np.ndarray


def sample_look(rng: np.random.Generator, setting: ConfigDict, generator: ConfigDict) -> Look:
    """A tint from `generator.tints` and a camera offset uniform in +-`generator.camera_jitter` metres per axis,
    drawn the same way for every setting (the look never tells the setting), times / plus the setting's own."""
    tint = np.asarray(generator.tints[int(rng.integers(len(generator.tints)))], np.float64)
    jitter = rng.uniform(-1.0, 1.0, size=3) * float(generator.camera_jitter)
    return Look(tint * np.asarray(setting.tint), jitter + np.asarray(setting.camera_shift))


def _look_at_quaternion(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """MuJoCo camera quaternion (w, x, y, z) looking from `eye` at `target` with the world's z up."""
    backward = (eye - target) / np.linalg.norm(eye - target)  # a camera looks along its -z axis
    right = np.cross([0.0, 0.0, 1.0], backward)
    right /= np.linalg.norm(right)
    up = np.cross(backward, right)
    x, y, z, w = Rotation.from_matrix(np.stack([right, up, backward], axis=1)).as_quat()
    return np.array([w, x, y, z])


class TaskScene:
    """One robosuite task, reset per episode; every method is for a single episode at a time.

    Args:
      task_name: a key of TASKS; image_size: side of the square camera image (pixels); camera: a key of CAMERAS.
      The episode's camera offset moves the front camera in the world, the wrist camera within the hand.
    """

    def __init__(self, task_name: str, image_size: int, camera: str = "front") -> None:
        if camera not in CAMERAS:
            raise InvalidInputError(f"unknown camera {camera!r} for {task_name}; choose from {sorted(CAMERAS)}")
        self.camera = camera
        self._camera_name = CAMERAS[camera]
        suite = import_robosuite()
        from robosuite.utils.placement_samplers import UniformRandomSampler

        self.task = task(task_name)
        self.image_size = int(image_size)
        # objects vary along the sideways axis only, at a fixed turn (the paper's restricted motion)
        if self.task.env_name == "Lift":
            self.sampler = UniformRandomSampler(
                name="placement",
                x_range=[-0.095, -0.095],  # moved under the gripper's start at every reset
                y_range=[-0.12, 0.12],
                rotation=0.0,
                rotation_axis="z",
                ensure_object_boundary_in_range=False,
                ensure_valid_placement=True,
                reference_pos=(0.0, 0.0, 0.8),
                z_offset=0.01,
            )
        else:
            self.sampler = UniformRandomSampler(
                name="placement",
                x_range=[0.08, 0.08],
                y_range=[-0.04, 0.04],
                rotation=(-np.pi / 2 - 0.05, -np.pi / 2),
                rotation_axis="z",
                ensure_object_boundary_in_range=False,
                ensure_valid_placement=True,
                reference_pos=(-0.2, -0.35, 0.8),
            )
        self.env = suite.make(
            self.task.env_name,
            robots="Panda",
            has_renderer=False,
            has_offscreen_renderer=True,
            use_camera_obs=True,
            camera_names=self._camera_name,
            camera_heights=self.image_size,
            camera_widths=self.image_size,
            render_collision_mesh=True,
            render_visual_mesh=False,
            control_freq=CONTROL_FREQ,
            horizon=10_000,
            ignore_done=True,
            hard_reset=False,  # one MuJoCo model for every episode
            seed=0,  # the model's own draws (Lift's cube size) are the same in every process
            placement_initializer=self.sampler,
            **dict(self.task.env_kwargs),
        )
        # no shadow map and no multisampling: the software renderer then draws a frame in about half the time
        model = self.env.sim.model._model
        model.vis.quality.shadowsize, model.vis.quality.offsamples = 0, 0
        self._gl = self.env.sim._render_context_offscreen.gl_ctx
        self._gl.make_current()
        self.env.sim._render_context_offscreen._set_mujoco_context_and_buffers()
        robot = self.env.robots[0]
        robot.init_qpos = np.asarray(robot.init_qpos, np.float64) + np.eye(7)[6] * self.task.wrist_yaw
        self._camera = self.env.sim.model.camera_name2id(self._camera_name)
        self._camera_mount = np.array(self.env.sim.model.cam_pos[self._camera])  # where the wrist camera sits
        self._handle = None
        if self.task.env_name == "Door":
            model = self.env.sim.model
            self._handle = model.geom_name2id("Door_handle")
            # the door's geoms collide but sit in the visual group; show them in the collision-geom view
            door = [i for i in range(model.ngeom) if (model.geom_id2name(i) or "").startswith("Door_")]
            model.geom_group[door] = 0
        self.look = Look(np.ones(3), np.zeros(3))
        self._obs: dict[str, np.ndarray] = {}
        self._hold_x, self._hold_rotation = 0.0, Rotation.identity()

    # ------------------------------------------------------------------ episodes
    def reset(self, rng: np.random.Generator, look: Look) -> None:
        """Start an episode: robot start noise and object placement from `rng`, the camera from `look`."""
        self._gl.make_current()  # robosuite renders into whichever GL context is current (one per scene)
        self.env.rng = np.random.default_rng(rng.integers(2**32))
        self.sampler.rng = np.random.default_rng(rng.integers(2**32))
        self._obs = self.env.reset()
        self._hold_x = float(self._obs["robot0_eef_pos"][0])
        self._hold_rotation = Rotation.from_quat(self._obs["robot0_eef_quat"])
        if self.task.env_name == "Lift":  # the block lies under the gripper's start, sideways only
            joint = self.env.cube.joints[0]
            qpos = np.array(self.env.sim.data.get_joint_qpos(joint))
            qpos[0] = self._hold_x
            self.env.sim.data.set_joint_qpos(joint, qpos)
        self.look = look
        model = self.env.sim.model
        if self.camera == "front":
            eye = np.asarray(self.task.eye) + look.camera_offset
            model.cam_pos[self._camera] = eye
            model.cam_quat[self._camera] = _look_at_quaternion(eye, np.asarray(self.task.look_at) + look.camera_offset)
            model.cam_fovy[self._camera] = self.task.fovy
        else:
            model.cam_pos[self._camera] = self._camera_mount + look.camera_offset
        self.env.sim.forward()
        self._obs = self.env._get_observations(force_update=True)

    def step(self, canonical: np.ndarray) -> None:
        """Execute one canonical action (7,) (conventions.py): sideways, up/down and the gripper as given; the
        robot itself holds its forward/backward position and orientation at their start values."""
        action = robosuite_action(np.asarray(canonical, np.float64))
        eef = self._obs["robot0_eef_pos"]
        action[0] = np.clip(HOLD_GAIN * (self._hold_x - eef[0]) / POSITION_LIMIT, -1.0, 1.0)
        turn = (self._hold_rotation * Rotation.from_quat(self._obs["robot0_eef_quat"]).inv()).as_rotvec()
        action[3:6] = np.clip(HOLD_GAIN * turn / ROTATION_LIMIT, -1.0, 1.0)
        self._gl.make_current()
        self._obs, _, _, _ = self.env.step(action)

    def image(self) -> np.ndarray:
        """The camera's current frame (S, S, 3) uint8, upright, with the episode's tint."""
        frame = np.asarray(self._obs[f"{self._camera_name}_image"])[::-1].astype(np.float64)
        return np.clip(np.round(frame * self.look.tint), 0, 255).astype(np.uint8)

    def success(self) -> bool:
        """robosuite's own success check of the task (`_check_success()`)."""
        return bool(self.env._check_success())

    # ------------------------------------------------------------------ what the expert may read
    @property
    def gripper_position(self) -> np.ndarray:
        """The gripper's grip site (3,) in world metres."""
        return np.asarray(self._obs["robot0_eef_pos"], np.float64)

    @property
    def object_position(self) -> np.ndarray:
        """The task's object (3,): the cube's centre (Lift) or the door handle bar's centre (Door)."""
        if self._handle is None:
            return np.asarray(self._obs["cube_pos"], np.float64)
        return np.asarray(self.env.sim.data.geom_xpos[self._handle], np.float64).copy()

    def state(self) -> np.ndarray:
        """The proprio state stored in the datasets (7,): gripper xyz, 3 zeros, open (1) / closed (0)."""
        opening = float(np.sum(np.abs(self._obs["robot0_gripper_qpos"])))
        return np.array([*self.gripper_position, 0.0, 0.0, 0.0, float(opening > 0.06)], np.float32)

    def close(self) -> None:
        """Free the renderer and the simulation."""
        self.env.close()


def scene_camera(generator: ConfigDict, task_name: str) -> str:
    """The camera `config.data.generator.cameras` gives a task (a key of CAMERAS; "front" when it names none)."""
    cameras = generator.get("cameras", None)
    if not isinstance(cameras, ConfigDict | dict):
        return "front"
    return str(cameras.get(task_name, "front"))


__all__ = ["ACTION_DIM", "CAMERAS", "TASKS", "Look", "Task", "TaskScene", "sample_look", "scene_camera", "task"]
