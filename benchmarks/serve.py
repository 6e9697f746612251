"""The policy server under load: p50 / p99 latency of `act` and actions per second for 1, 4 and 16 robots on
loopback, with batching (one forward for the requests that arrive within max_wait_ms) and without.

    python benchmarks/serve.py                              # the make-run model (runs/tiny/mos_vla)
    python benchmarks/serve.py --workdir runs/seeds/0/mos_vla --clients 1,4,16 --requests 200

The server runs in its own process (`python -m mosvla_jax.serving`, every batch size compiled first), as it
would for remote robots. Every robot is a coroutine of this process on one asyncio loop (AsyncPolicyClient), with
its own connection, that asks for the next action as soon as it has the last (a closed control loop), each with
its own one-shot skill adapted through the server first; all robots start together (one loop is the cheapest
load generator: on a small machine the robots' own CPU time is taken from the server's). Each setting is bounded
by --requests per robot and --max_seconds. Target: with batching, actions/s at 16 robots >= 4 x one robot's,
and p99 at 16 robots <= 2 x one robot's p99. Writes benchmarks/results/serve.json:
{"clients": {"<n>": {"batching": {"p50_ms", "p99_ms", "actions_per_s"}, "no_batching": {...}}}, ...}.

    python benchmarks/serve.py --oversized                  # 16 robots, one of them sending oversized images

--oversized: one batching server and 16 robots; in every trial the 16th robot first acts like the others, then
sends, in a closed loop of its own process, act requests with the largest image a message within the server's
limit carries (--oversized_shape: another shape; one over twice the limit gets its connection closed, and the
robot connects again), which the server refuses from the array's header. The table gives the other
15 robots' latency in both runs. Target: their p99 with the oversized robot <= 2 x their p99 without it.
Writes benchmarks/results/serve_oversized.json.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing
import re
import subprocess
import sys
import tempfile
import time
from multiprocessing.queues import Queue
from multiprocessing.synchronize import Event
from pathlib import Path

if not __package__:
    import common  # noqa: F401  (run as a file: importing it puts the repository root on sys.path)

import numpy as np
from tqdm import tqdm

from benchmarks.common import RESULTS_DIR, ROOT, comma_separated, machine_info, write_json

LAB = "heldout_rot45"
THROUGHPUT_TARGET, LATENCY_TARGET = 4.0, 2.0  # at the most robots, against one robot
OVERSIZED_TARGET = 2.0  # the other robots' p99 with one robot sending oversized images, against without it


def robots_demos(frames, count: int) -> list[tuple[np.ndarray, str, np.ndarray]]:
    """One demonstration per robot: episode r of `frames` (cycling), as (images, instruction, actions)."""
    demos = []
    for robot in range(count):
        episode = robot % frames.num_episodes
        rows = np.flatnonzero(frames.episode_ids == episode)
        demos.append((frames.images[rows], frames.instructions[frames.prompt_ids[rows[0]]], frames.actions[rows]))
    return demos


def load(
    url: str, skills: list[str], demos: list, requests: int, max_seconds: float, report: int | None = None
) -> dict[str, float]:
    """len(skills) robots acting at once through `url`, each up to `requests` times within `max_seconds`:
    {"p50_ms", "p99_ms", "max_ms", "actions_per_s", "actions"} of the first `report` robots (default: all)."""
    return asyncio.run(_load(url, skills, demos, requests, max_seconds, report))


async def _load(
    url: str, skills: list[str], demos: list, requests: int, max_seconds: float, report: int | None = None
) -> dict[str, float]:
    from mosvla_jax.serving.client import AsyncPolicyClient

    clients = [await AsyncPolicyClient.connect(url) for _ in skills]
    latencies: list[list[float]] = [[] for _ in skills]
    stop_at = time.perf_counter() + max_seconds

    async def robot(index: int) -> None:
        images, instruction, _ = demos[index]
        for step in range(requests):
            if time.perf_counter() > stop_at:
                break
            start = time.perf_counter()
            await clients[index].act(images[step % len(images)], instruction, skills[index])
            latencies[index].append(time.perf_counter() - start)

    start = time.perf_counter()
    await asyncio.gather(*(robot(i) for i in range(len(skills))))
    wall = time.perf_counter() - start
    for client in clients:
        await client.close()
    every = np.concatenate([np.asarray(x) for x in latencies[:report]]) * 1000
    return {
        "p50_ms": float(np.percentile(every, 50)),
        "p99_ms": float(np.percentile(every, 99)),
        "max_ms": float(every.max()),
        "actions_per_s": float(len(every) / wall),
        "actions": len(every),
    }


def start_server(workdir: str, skills_dir: str, batching: bool, max_wait_ms: float, image_size: int, max_batch: int):
    """`python -m mosvla_jax.serving` on a free loopback port, every batch size compiled first, in its own
    process (as a robot's server would be: the clients' Python does not share its interpreter). Returns
    (process, url)."""
    command = [sys.executable, "-m", "mosvla_jax.serving", "--workdir", workdir, "--port", "0"]
    command += ["--skills_dir", skills_dir, "--max_wait_ms", str(max_wait_ms), "--max_batch", str(max_batch)]
    command += ["--warm_up", str(image_size)]
    command += [str(image_size), *([] if batching else ["--no_batching"])]
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, text=True)
    assert process.stdout is not None
    for line in process.stdout:
        match = re.search(r"on (ws://\S+)", line)
        if match:
            return process, match.group(1)
    process.wait()
    raise SystemExit(f"error: the server exited with status {process.returncode} before listening")


def measure(
    workdir: str,
    frames,
    counts: list[int],
    requests: int,
    max_seconds: float,
    max_wait_ms: float,
    max_batch: int,
    trials: int,
) -> tuple[dict, dict]:
    """Both servers at once (the batching one and the one without), every robot count `trials` times,
    interleaved, so that the machine's drift over minutes falls on both alike. Returns ({"<n>": {"batching":
    figures, "no_batching": figures}} with each figure the median over trials, and every trial's figures by the
    same keys). Each figures dict also has "mean_batch", the rows per forward the server ran."""
    from mosvla_jax.serving.client import PolicyClient

    demos = robots_demos(frames, max(counts))
    size = int(frames.images.shape[1])
    every: dict[str, dict[str, list[dict]]] = {str(n): {"batching": [], "no_batching": []} for n in counts}
    servers: dict[str, tuple] = {}
    with tempfile.TemporaryDirectory() as skills_dir:
        try:
            for label, batching in (("batching", True), ("no_batching", False)):
                servers[label] = start_server(workdir, skills_dir, batching, max_wait_ms, size, max_batch)
            skills = {}
            for label, (_, url) in servers.items():
                with PolicyClient(url) as setup:
                    skills[label] = [setup.adapt(*demo)["skill_id"] for demo in demos]
                for n in counts:  # the clients' own first calls
                    load(url, skills[label][:n], demos, min(requests, 5), max_seconds)
            for _ in tqdm(range(trials), desc="trials", unit="trial"):
                for n in counts:
                    for label, (_, url) in servers.items():
                        with PolicyClient(url) as probe:
                            before = probe.health()["batches"]
                        figures = load(url, skills[label][:n], demos, requests, max_seconds)
                        with PolicyClient(url) as probe:
                            figures["mean_batch"] = figures["actions"] / max(1, probe.health()["batches"] - before)
                        every[str(n)][label].append(figures)
        finally:
            for process, _ in servers.values():
                process.terminate()
                process.wait(timeout=60)
    medians = {
        n: {label: {key: float(np.median([t[key] for t in runs])) for key in runs[0]} for label, runs in modes.items()}
        for n, modes in every.items()
    }
    return medians, every


def oversized_robot(
    url: str, shape: tuple[int, ...], skill: str, instruction: str, ready: Event, stop: Event, out: Queue
) -> None:
    """A robot (in its own process) that acts with uint8 images of `shape` in a closed loop until `stop` is set:
    one message, encoded once, sent again as soon as its reply comes, or on a new connection when the server
    closed the last one (a message over twice its limit). Sets `ready` once connected; puts {"requests",
    "refused", "closed", "mean_ms", "message_mb", "error"} (the first reply's error) on the queue `out`."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    from mosvla_jax.serving.protocol import decode, encode

    image = np.zeros(shape, np.uint8)
    message = encode({"verb": "act", "image": image, "instruction": instruction, "skill": skill, "id": 0})
    del image
    took, refused, closed, error = [], 0, 0, ""
    while not stop.is_set():
        with connect(url, max_size=None, compression=None, open_timeout=60) as raw:
            ready.set()
            while not stop.is_set():
                start = time.perf_counter()
                try:
                    raw.send(message)
                    answer = decode(raw.recv(timeout=120))
                except ConnectionClosed as reason:
                    took.append(time.perf_counter() - start)
                    closed += 1
                    error = error or f"connection closed: {reason}"
                    break
                took.append(time.perf_counter() - start)
                refused += not answer["ok"]
                error = error or str(answer.get("error", ""))
    mean_ms = float(np.mean(took) * 1000) if took else float("nan")
    out.put(
        {
            "requests": len(took),
            "refused": refused,
            "closed": closed,
            "mean_ms": mean_ms,
            "message_mb": len(message) / 1e6,
            "error": error,
        }
    )


def largest_image_shape(max_message_bytes: int) -> tuple[int, int, int]:
    """The (1, W, 3) image whose act message is the largest a server with this limit reads (4 KB to spare)."""
    return (1, (max_message_bytes - 4096) // 3, 3)


def peak_rss_mb(pid: int) -> float | None:
    """The peak resident memory (VmHWM) of process `pid` in MB, where the system reports it (Linux)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    match = re.search(r"VmHWM:\s+(\d+) kB", status)
    return int(match.group(1)) / 1024 if match else None


def measure_oversized(
    workdir: str,
    frames,
    robots: int,
    shape: tuple[int, ...] | None,
    requests: int,
    max_seconds: float,
    trials: int,
    max_wait_ms: float,
    max_batch: int,
) -> dict:
    """One batching server; every trial runs `robots` robots for `max_seconds` (the last acting like the others),
    then the same with the last one sending images of `shape` (None: the largest a message within the server's
    limit carries) from its own process. Returns {"shape", "max_message_bytes", "without",
    "with": medians over trials of the other robots' figures, "every_trial", "oversized_robot": its figures
    (summed requests and refusals, mean round trip), "server_peak_rss_mb": {"before", "after"} oversized images}."""
    from mosvla_jax.serving.client import PolicyClient

    demos = robots_demos(frames, robots)
    others = robots - 1
    size = int(frames.images.shape[1])
    every: dict[str, list[dict]] = {"without": [], "with": []}
    sender: list[dict] = []
    context = multiprocessing.get_context("spawn")  # a process of its own: its copies of 120 MB take no GIL here
    with tempfile.TemporaryDirectory() as skills_dir:
        process, url = start_server(workdir, skills_dir, True, max_wait_ms, size, max_batch)
        try:
            with PolicyClient(url) as setup:
                skills = [setup.adapt(*demo)["skill_id"] for demo in demos]
                limit = int(setup.hello()["max_message_bytes"])
            shape = shape or largest_image_shape(limit)
            load(url, skills, demos, min(requests, 5), max_seconds)  # the clients' own first calls
            rss = {"before": peak_rss_mb(process.pid)}
            for _ in tqdm(range(trials), desc="trials", unit="trial"):
                every["without"].append(load(url, skills, demos, requests, max_seconds, report=others))
                ready, stop, out = context.Event(), context.Event(), context.Queue()
                robot = context.Process(
                    target=oversized_robot, args=(url, shape, skills[-1], demos[-1][1], ready, stop, out)
                )
                robot.start()
                if not ready.wait(timeout=120):
                    raise SystemExit("error: the oversized robot did not connect within 120 s")
                every["with"].append(load(url, skills[:others], demos, requests, max_seconds))
                stop.set()
                sender.append(out.get(timeout=300))
                robot.join(timeout=60)
            rss["after"] = peak_rss_mb(process.pid)
        finally:
            process.terminate()
            process.wait(timeout=60)
    medians = {mode: {key: float(np.median([t[key] for t in runs])) for key in runs[0]} for mode, runs in every.items()}
    robot_figures = {
        "requests": sum(s["requests"] for s in sender),
        "refused": sum(s["refused"] for s in sender),
        "closed": sum(s["closed"] for s in sender),
        "mean_ms": float(np.mean([s["mean_ms"] for s in sender])),
        "message_mb": sender[0]["message_mb"],
        "error": sender[0]["error"],
    }
    return {
        "shape": list(shape),
        "max_message_bytes": limit,
        **medians,
        "every_trial": every,
        "oversized_robot": robot_figures,
        "server_peak_rss_mb": rss,
    }


def forward_ms(workdir: str, frames, counts: list[int], repeats: int = 50) -> dict[str, float]:
    """The policy's own act (one forward, no server) on n rows, for every n in `counts`, in this process with the
    servers stopped: {"<n>": median ms}. The compute a batch of n costs whatever the server does."""
    from mosvla_jax import MoSVLAPolicy

    policy = MoSVLAPolicy.load(workdir)
    instruction = frames.instructions[frames.prompt_ids[0]]
    out = {}
    for n in counts:
        images, skill = frames.images[:n], policy.datasets[0]
        for _ in range(3):  # compile, warm
            policy.act(images, [instruction] * n, skill)
        took = []
        for _ in range(repeats):
            start = time.perf_counter()
            policy.act(images, [instruction] * n, skill)
            took.append(time.perf_counter() - start)
        out[str(n)] = float(np.median(took) * 1000)
    return out


def main() -> None:
    """Measure every setting; print the table and write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", default="runs/tiny/mos_vla", help="the trained MoS-VLA run to serve")
    parser.add_argument("--clients", default="1,4,16", help="comma-separated robot counts")
    parser.add_argument("--requests", type=int, default=1000, help="act requests per robot and setting")
    parser.add_argument("--max_seconds", type=float, default=5.0, help="wall-time bound of each setting")
    parser.add_argument("--trials", type=int, default=3, help="runs of every setting (the table: their medians)")
    parser.add_argument("--max_wait_ms", type=float, default=5.0, help="the server's batching window")
    parser.add_argument("--max_batch", type=int, default=32, help="the server's largest batch")
    parser.add_argument("--output", default=None, help="default: benchmarks/results/serve.json")
    parser.add_argument(
        "--oversized", action="store_true", help="16 robots (the most of --clients), one sending oversized images"
    )
    parser.add_argument(
        "--oversized_shape",
        default="largest",
        help="--oversized: that robot's image shape, e.g. 1,40000000,3 (default: the largest a message can carry)",
    )
    args = parser.parse_args()
    from mosvla_jax import MoSVLAPolicy
    from mosvla_jax.data.loading import load_split

    if not (Path(args.workdir) / "checkpoints").is_dir():
        raise SystemExit(f"error: no trained run at {args.workdir}; run `make run` first, or pass --workdir")
    config = MoSVLAPolicy.load(args.workdir).config
    frames = load_split(config, [LAB], "train")[0]
    counts = comma_separated(args.clients, int)
    if args.oversized:
        shape = None if args.oversized_shape == "largest" else tuple(comma_separated(args.oversized_shape, int))
        report_oversized(args, frames, max(counts), shape)
        return
    results, trials = measure(
        args.workdir, frames, counts, args.requests, args.max_seconds, args.max_wait_ms, args.max_batch, args.trials
    )
    forwards = forward_ms(args.workdir, frames, counts)
    described = f"trained run {args.workdir}"
    print(
        f"\n{described}, batching window {args.max_wait_ms} ms, up to {args.requests} actions per robot in "
        f"{args.max_seconds} s, medians of {args.trials} trials"
    )
    print(
        "| robots | batching p50 / p99 / max (ms) | actions/s | rows per forward | no batching p50 / p99 / max (ms) "
        "| actions/s | one forward of that many rows (ms) |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for n, r in results.items():
        b, u = r["batching"], r["no_batching"]
        print(
            f"| {n} | {b['p50_ms']:.1f} / {b['p99_ms']:.1f} / {b['max_ms']:.0f} | {b['actions_per_s']:.0f} | "
            f"{b['mean_batch']:.1f} | {u['p50_ms']:.1f} / {u['p99_ms']:.1f} / {u['max_ms']:.0f} | "
            f"{u['actions_per_s']:.0f} | {forwards[n]:.2f} |"
        )
    one, most = results[str(min(counts))]["batching"], results[str(max(counts))]["batching"]
    throughput = most["actions_per_s"] / one["actions_per_s"]
    latency = most["p99_ms"] / one["p99_ms"]
    met = throughput >= THROUGHPUT_TARGET and latency <= LATENCY_TARGET
    print(
        f"\nbatching, {max(counts)} robots against {min(counts)}: actions/s x{throughput:.2f} (target >= "
        f"{THROUGHPUT_TARGET}), p99 x{latency:.2f} (target <= {LATENCY_TARGET}): {'met' if met else 'NOT met'}"
    )
    forward_ratio = forwards[str(max(counts))] / forwards[str(min(counts))]
    print(f"one forward of {max(counts)} rows costs x{forward_ratio:.2f} of one of {min(counts)} (compute alone)")
    write_json(
        args.output or RESULTS_DIR / "serve.json",
        {
            "model": described,
            "max_wait_ms": args.max_wait_ms,
            "requests_per_client": args.requests,
            "max_seconds": args.max_seconds,
            "trials": args.trials,
            "forward_ms": forwards,
            "forward_ratio": forward_ratio,
            "throughput_ratio": throughput,
            "p99_ratio": latency,
            "target_met": met,
            "machine": machine_info(),
            "clients": results,
            "every_trial": trials,
        },
    )


def report_oversized(args: argparse.Namespace, frames, robots: int, shape: tuple[int, ...] | None) -> None:
    """--oversized: measure, print the table and write benchmarks/results/serve_oversized.json."""
    figures = measure_oversized(
        args.workdir,
        frames,
        robots,
        shape,
        args.requests,
        args.max_seconds,
        args.trials,
        args.max_wait_ms,
        args.max_batch,
    )
    without, with_it, robot = figures["without"], figures["with"], figures["oversized_robot"]
    ratio = with_it["p99_ms"] / without["p99_ms"]
    met = ratio <= OVERSIZED_TARGET
    described = f"trained run {args.workdir}"
    image = " x ".join(map(str, figures["shape"]))
    print(
        f"\n{described}, batching window {args.max_wait_ms} ms, {robots} robots, up to {args.requests} actions per "
        f"robot in {args.max_seconds} s, medians of {args.trials} trials; figures of the other {robots - 1} robots"
    )
    print("| the last robot | others p50 / p99 / max (ms) | others actions/s |")
    print("|---|---:|---:|")
    for label, row in (("acts like the others", without), (f"sends {image} images", with_it)):
        latency = f"{row['p50_ms']:.1f} / {row['p99_ms']:.1f} / {row['max_ms']:.0f}"
        print(f"| {label} | {latency} | {row['actions_per_s']:.0f} |")
    print(
        f"\nothers' p99 with the oversized robot against without: x{ratio:.2f} (target <= {OVERSIZED_TARGET}): "
        f"{'met' if met else 'NOT met'}"
    )
    print(
        f"the oversized robot: {robot['refused']} of {robot['requests']} requests refused, {robot['closed']} "
        f"connections closed ({robot['message_mb']:.1f} MB each), mean round trip {robot['mean_ms']:.0f} ms; "
        f"the reply: {robot['error']!r}"
    )
    rss = figures["server_peak_rss_mb"]
    if rss["before"] is not None:
        print(f"server peak RSS: {rss['before']:.0f} MB before the oversized requests, {rss['after']:.0f} MB after")
    write_json(
        args.output or RESULTS_DIR / "serve_oversized.json",
        {
            "model": described,
            "max_wait_ms": args.max_wait_ms,
            "requests_per_client": args.requests,
            "max_seconds": args.max_seconds,
            "trials": args.trials,
            "robots": robots,
            "oversized_shape": figures["shape"],
            "p99_ratio": ratio,
            "target_met": met,
            "machine": machine_info(),
            **figures,
        },
    )


if __name__ == "__main__":
    main()
