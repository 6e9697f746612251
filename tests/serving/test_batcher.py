"""The act batcher on its own, with a stand-in forward (so timings are the batcher's): robots in step share a
forward, a robot out of phase neither waits for the others nor holds them up, a new robot is waited for."""

from __future__ import annotations

import asyncio
import time

import numpy as np

from mosvla_jax.serving.batcher import ActBatcher

WINDOW_S = 0.2  # long against the loop's own latency, so waiting or not is unmistakable


def _recording_act(calls: list[tuple[float, int]]):
    def act(images: np.ndarray, instructions: list[str], skills: list) -> np.ndarray:
        calls.append((time.perf_counter(), len(images)))
        return np.array([[float(s)] * 2 for s in skills], np.float32)  # each row: its own skill's "action"

    return act


async def _robot(batcher: ActBatcher, client: str, skill: int, period_s: float, offset_s: float, steps: int):
    """A robot at a fixed control rate: returns how long each of its requests took (s)."""
    await asyncio.sleep(offset_s)
    took = []
    for step in range(steps):
        tick = time.perf_counter()
        action = await batcher.act(np.zeros((4, 4, 3), np.uint8), "go", skill, client)
        took.append(time.perf_counter() - tick)
        assert action.tolist() == [float(skill)] * 2
        await asyncio.sleep(max(0.0, offset_s + (step + 1) * period_s - (time.perf_counter() - started[0])))
    return took


started = [0.0]


async def _run(robots: list[tuple[str, int, float, float]], steps: int) -> tuple[list[tuple[float, int]], list]:
    calls: list[tuple[float, int]] = []
    batcher = ActBatcher(_recording_act(calls), max_batch=8, max_wait_s=WINDOW_S)
    started[0] = time.perf_counter()
    took = await asyncio.gather(*(_robot(batcher, *robot, steps) for robot in robots))
    await batcher.close()
    return calls, took


def test_robots_in_step_share_every_forward_after_the_first():
    calls, _ = asyncio.run(_run([("a", 1, 0.05, 0.0), ("b", 2, 0.05, 0.0), ("c", 3, 0.05, 0.0)], steps=6))
    assert [size for _, size in calls[-5:]] == [3] * 5


def test_a_robot_out_of_phase_neither_waits_nor_is_waited_for():
    """Two robots at 1/0.6 s, half a period (300 ms) apart, with a 200-ms window: once each has a period (from
    its third request on), no request waits for the other robot (every batch is one row and is run at once)."""
    calls, took = asyncio.run(_run([("a", 1, 0.6, 0.0), ("b", 2, 0.6, 0.3)], steps=6))
    assert [size for _, size in calls[-6:]] == [1] * 6
    for robot in took:
        assert max(robot[3:]) < WINDOW_S / 2  # waiting for the other would take the whole window


def test_a_robot_without_a_period_yet_is_waited_for():
    """b's first request comes 50 ms after a's: a's batch waits for it (b has no period, so it counts as due)."""

    async def go() -> list[tuple[float, int]]:
        calls: list[tuple[float, int]] = []
        batcher = ActBatcher(_recording_act(calls), max_batch=8, max_wait_s=WINDOW_S)
        image = np.zeros((4, 4, 3), np.uint8)
        await batcher.act(image, "go", 0, "b")  # b is known, without a period
        calls.clear()

        async def later() -> np.ndarray:
            await asyncio.sleep(0.05)
            return await batcher.act(image, "go", 2, "b")

        first, second = await asyncio.gather(batcher.act(image, "go", 1, "a"), later())
        assert (first.tolist(), second.tolist()) == ([1.0, 1.0], [2.0, 2.0])
        await batcher.close()
        return calls

    assert [size for _, size in asyncio.run(go())] == [2]
