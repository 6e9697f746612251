"""Simulated robots of the generated world driving the policy server: each robot stands in one lab, records one
expert demonstration of its task there, adapts through the server, and then runs closed-loop episodes in which
every action comes from the server.

    python -m mosvla_jax.serving.simulated_robots --workdir runs/tiny/mos_vla        # serves the run in-process
    python -m mosvla_jax.serving.simulated_robots --workdir runs/tiny/mos_vla --url ws://127.0.0.1:8765

The run directory gives the world (labs, renderer, image size, episode length); with --url the robots drive a
server started elsewhere (`python -m mosvla_jax.serving`). All robots act at once, each on its own connection,
so the server batches their steps. Every robot is scored on the same fresh scenes as the scripted expert, and,
where the policy is loaded here, as the in-process policy with the same one-shot skill, which the server must
match. Writes robots.md and robots.png (one filmstrip per robot) to --output_dir.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from ml_collections import ConfigDict
from tqdm import tqdm

from mosvla_jax.data.world.scene import TASKS, Episode, rollout, task_family, task_name
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.evaluation.closed_loop import (
    Policy,
    Rollouts,
    expert_policy,
    filmstrip,
    rollout_lockstep,
    sample_scenes,
)
from mosvla_jax.serving.client import PolicyClient

DEFAULT_ROBOTS = "heldout_rot45:pick up,heldout_rot135_inverted:touch"
MAX_DEMO_TRIES = 100  # a fresh scene asks for a random task; the demonstration is the first of the robot's task


@dataclasses.dataclass(frozen=True)
class Robot:
    """A robot in lab `lab` (a name of config.data.datasets) doing task `task` (an index into TASKS)."""

    lab: str
    task: int

    @property
    def label(self) -> str:
        """E.g. "heldout_rot45 / pick up"."""
        return f"{self.lab} / {task_name(self.task)}"


@dataclasses.dataclass
class RobotResult:
    """What one robot did: its skill id, the adaptation's relative residual, the demonstration's length, the
    closed-loop Rollouts through the server and, in the same scenes, the expert's (and the in-process policy's
    with the same skill, where it was run), and the median act round trip in ms."""

    robot: Robot
    skill_id: str
    relative_residual: float
    demo_steps: int
    served: Rollouts
    expert: Rollouts
    act_ms: float
    in_process: Rollouts | None = None


def parse_robots(text: str, labs: ConfigDict) -> list[Robot]:
    """Robots from "lab:task,lab:task" (task: its name, e.g. "pick up", or its index into TASKS); raises
    InvalidInputError naming an unknown lab or task."""
    names = [task_name(t) for t in range(len(TASKS))]
    robots = []
    for item in filter(None, (part.strip() for part in text.split(","))):
        lab, _, task = item.partition(":")
        if lab not in labs:
            raise InvalidInputError(f"robot {item!r}: no lab {lab!r} in the run's datasets; pick one of {list(labs)}")
        task = task.strip()
        if task.isdigit() and int(task) < len(TASKS):
            robots.append(Robot(lab, int(task)))
        elif task in names:
            robots.append(Robot(lab, names.index(task)))
        else:
            raise InvalidInputError(f"robot {item!r}: unknown task {task!r}; write lab:task with a task of {names}")
    if not robots:
        raise InvalidInputError("no robots given; write them as lab:task,lab:task (e.g. heldout_rot45:pick up)")
    return robots


def record_demonstration(config: ConfigDict, robot: Robot, seed: int) -> Episode:
    """One expert episode of the robot's task in its lab, as its demonstrator would record it (the lab's
    reporting convention and noise), from the first of the seeded fresh scenes that asks for that task."""
    lab, generator = config.data.datasets[robot.lab], config.data.generator
    rng = np.random.default_rng([seed, robot.task, 11])
    for _ in range(MAX_DEMO_TRIES):
        episode = rollout(rng, lab, generator, int(config.data.image_size))
        if task_family(episode.instruction) == task_name(robot.task):
            return episode
    raise RuntimeError(f"no scene of task {task_name(robot.task)!r} in {MAX_DEMO_TRIES} tries")


def served_policy(client: PolicyClient, skill_id: str, round_trips: list[float]) -> Policy:
    """The closed-loop policy of one robot: each running episode's image goes to the server as one act request
    (a robot sees one camera), with the robot's skill; `round_trips` collects each request's seconds."""

    def policy(images: np.ndarray, instructions: list[str], worlds: list) -> np.ndarray:
        actions = []
        for image, instruction in zip(images, instructions, strict=True):
            start = time.perf_counter()
            actions.append(client.act(image, instruction, skill_id))
            round_trips.append(time.perf_counter() - start)
        return np.stack(actions)

    return policy


def one_robot_rollouts(
    policy: Policy, robot: Robot, config: ConfigDict, episodes: int, seed: int, bar=None
) -> Rollouts:
    """`episodes` closed-loop episodes of the robot's task in its lab, one scene at a time (a robot is in one
    scene), the first one's frames recorded; `bar` (a tqdm) advances per episode."""
    lab = config.data.datasets[robot.lab]
    size, max_steps = int(config.data.image_size), int(config.eval.closed_loop_max_steps)
    scenes = sample_scenes(lab, config.data.generator, robot.task, episodes, seed, robot.lab)
    parts = []
    for episode, (world, view) in enumerate(zip(*scenes, strict=True)):
        parts.append(rollout_lockstep(policy, [world], [view], lab, size, max_steps, record=episode == 0))
        if bar is not None:
            bar.update(1)
    return _joined(parts)


def drive_robot(
    url: str, robot: Robot, config: ConfigDict, episodes: int, seed: int, token: str | None = None, bar=None
) -> RobotResult:
    """Demonstrate, adapt through the server at `url`, then run `episodes` closed-loop episodes of the robot's
    task through it (and the expert on the same scenes). Returns the RobotResult (served rollouts recorded)."""
    lab, generator = config.data.datasets[robot.lab], config.data.generator
    size, max_steps = int(config.data.image_size), int(config.eval.closed_loop_max_steps)
    demo = record_demonstration(config, robot, seed)
    round_trips: list[float] = []
    with PolicyClient(url, token=token) as client:
        adapted = client.adapt(demo.images, demo.instruction, demo.actions)
        policy = served_policy(client, adapted["skill_id"], round_trips)
        served = one_robot_rollouts(policy, robot, config, episodes, seed, bar)
    worlds, views = sample_scenes(lab, generator, robot.task, episodes, seed, robot.lab)
    expert = rollout_lockstep(expert_policy(lab, np.random.default_rng(seed)), worlds, views, lab, size, max_steps)
    return RobotResult(
        robot=robot,
        skill_id=str(adapted["skill_id"]),
        relative_residual=float(adapted["relative_residual"]),
        demo_steps=len(demo.actions),
        served=served,
        expert=expert,
        act_ms=float(np.median(round_trips) * 1000) if round_trips else float("nan"),
    )


def in_process_rollouts(policy_run, robot: Robot, config: ConfigDict, episodes: int, seed: int) -> Rollouts:
    """The same robot with the policy called directly (MoSVLAPolicy.adapt on the same demonstration, act one
    image at a time): what the server's rollouts must equal (the first episode's frames recorded, as there)."""
    demo = record_demonstration(config, robot, seed)
    skill = policy_run.adapt(images=demo.images, instruction=demo.instruction, actions=demo.actions)

    def policy(images: np.ndarray, instructions: list[str], worlds: list) -> np.ndarray:
        return np.concatenate(
            [policy_run.act(images[i : i + 1], instructions[i : i + 1], skill) for i in range(len(images))]
        )

    return one_robot_rollouts(policy, robot, config, episodes, seed)


def run_robots(
    url: str, robots: list[Robot], config: ConfigDict, episodes: int, seed: int, token: str | None = None
) -> list[RobotResult]:
    """Every robot driving the server at `url` at once, each in its own thread and connection (so their act
    requests meet in the server's batches). Returns one RobotResult per robot, in order; re-raises the first
    robot's error."""
    results: list[RobotResult | None] = [None] * len(robots)
    errors: list[BaseException] = []
    bar = tqdm(total=len(robots) * episodes, desc="robots' episodes", unit="episode")

    def work(index: int) -> None:
        try:
            results[index] = drive_robot(url, robots[index], config, episodes, seed, token, bar)
        except BaseException as error:  # reported by the caller's thread
            errors.append(error)

    threads = [threading.Thread(target=work, args=(i,), name=f"robot-{i}") for i in range(len(robots))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    bar.close()
    if errors:
        raise errors[0]
    return [r for r in results if r is not None]


def results_markdown(results: list[RobotResult]) -> str:
    """One row per robot: lab / task, demonstration steps, residual, success through the server, in process
    (where run) and of the expert, and the median act round trip."""
    lines = [
        "| robot | demo steps | relative residual | success via server | in process | expert | act round trip (ms) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        in_process = "-" if r.in_process is None else f"{r.in_process.success.mean():.2f}"
        lines.append(
            f"| {r.robot.label} | {r.demo_steps} | {r.relative_residual:.3f} | {r.served.success.mean():.2f} | "
            f"{in_process} | {r.expert.success.mean():.2f} | {r.act_ms:.1f} |"
        )
    return "\n".join(lines) + "\n"


def _joined(parts: list[Rollouts]) -> Rollouts:
    return Rollouts(
        success=np.concatenate([p.success for p in parts]),
        steps_to_success=np.concatenate([p.steps_to_success for p in parts]),
        frames=parts[0].frames,  # the first episode's, for the filmstrip
        instructions=[i for p in parts for i in p.instructions],
    )


def main() -> None:
    """Parse the flags, serve the run here unless --url is given, drive the robots, print and write the table."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--workdir", required=True, help="the trained MoS-VLA run (its world, and served here)")
    parser.add_argument("--url", default=None, help="a running server (default: serve --workdir in this process)")
    parser.add_argument("--robots", default=DEFAULT_ROBOTS, help="lab:task,... (task by name or index)")
    parser.add_argument("--episodes", type=int, default=10, help="closed-loop episodes per robot")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output_dir", default=None, help="default: <workdir>/simulated_robots")
    parser.add_argument("--token", default=None, help="the server's token, if it asks for one")
    args = parser.parse_args()
    from mosvla_jax.cli import run_main
    from mosvla_jax.policy import MoSVLAPolicy
    from mosvla_jax.serving.server import PolicyServer, ServerThread

    def go(_: list[str]) -> None:
        if args.episodes < 1:
            raise InvalidInputError(f"--episodes must be at least 1, got {args.episodes}")
        policy = MoSVLAPolicy.load(args.workdir)
        config = policy.config
        robots = parse_robots(args.robots, config.data.datasets)
        with tempfile.TemporaryDirectory() as skills_dir:
            running = None if args.url else ServerThread(PolicyServer(policy, skills_dir))
            try:
                url = args.url or running.url  # type: ignore[union-attr]
                print(f"{len(robots)} robots driving {url}")
                results = run_robots(url, robots, config, args.episodes, args.seed, args.token)
            finally:
                if running is not None:
                    running.stop()
        for result in results:
            result.in_process = in_process_rollouts(policy, result.robot, config, args.episodes, args.seed)
        table = results_markdown(results)
        out = Path(args.output_dir or Path(args.workdir) / "simulated_robots")
        out.mkdir(parents=True, exist_ok=True)
        (out / "robots.md").write_text(table)
        filmstrip(
            {r.robot.label: r.served.episode(0) for r in results},
            out / "robots.png",
            "first episode of each robot, every action from the policy server",
        )
        print(table + f"\nwritten to {out}/robots.md and robots.png")

    run_main(go)([])


if __name__ == "__main__":
    main()
