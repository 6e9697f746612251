"""The act batcher on its own, with a stand-in forward (so timings are the batcher's): robots in step share a
forward, a robot out of phase neither waits for the others nor holds them up, a new robot is waited for, and an
error in a batched forward reaches only the requests it concerns."""

from __future__ import annotations

import asyncio
import time

import numpy as np

from mosvla_jax.errors import InvalidInputError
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


class _DivergedError(InvalidInputError):
    """As the policy's NonFiniteActionError: the batch's bad rows and its actions (the other rows usable)."""

    def __init__(self, message: str, rows: list[int], actions: np.ndarray):
        super().__init__(message)
        self.rows, self.actions = rows, actions


def test_an_error_in_a_batched_forward_reaches_only_the_rows_it_names():
    """Three requests in one forward, the middle one's action NaN: the other two get their actions from that
    forward (the error holds them), the bad one alone is run again and gets the error; the next batch is served.
    An error without rows (any other) makes each row run alone; a forward returning the wrong number of rows
    is an error for its requests, and the batcher goes on."""
    forwards: list[list[str]] = []

    def act(images: np.ndarray, instructions: list[str], skills: list) -> np.ndarray:
        forwards.append(list(instructions))
        actions = np.array([[float(s)] * 2 for s in skills], np.float32)
        if "broken" in instructions:
            raise RuntimeError("the forward failed")
        if "short" in instructions:
            return actions[:-1]
        bad = [row for row, text in enumerate(instructions) if text == "diverge"]
        if bad:
            actions[bad] = np.nan
            raise _DivergedError(f"rows {bad} are NaN", bad, actions)
        return actions

    async def go() -> None:
        batcher = ActBatcher(act, max_batch=8, max_wait_s=WINDOW_S)
        image = np.zeros((4, 4, 3), np.uint8)

        async def batch(*texts: str) -> list:
            return await asyncio.gather(
                *(batcher.act(image, text, row, f"robot{row}") for row, text in enumerate(texts)),
                return_exceptions=True,
            )

        first, diverged, third = await batch("go", "diverge", "go")
        assert (first.tolist(), third.tolist()) == ([0.0, 0.0], [2.0, 2.0])
        assert isinstance(diverged, _DivergedError)
        assert forwards == [["go", "diverge", "go"], ["diverge"]]
        assert [a.tolist() for a in await batch("go", "go")] == [[0.0, 0.0], [1.0, 1.0]]
        forwards.clear()
        failed, fine = await batch("broken", "go")
        assert (isinstance(failed, RuntimeError), fine.tolist()) == (True, [1.0, 1.0])
        assert forwards == [["broken", "go"], ["broken"], ["go"]]
        short = await batch("short")
        assert isinstance(short[0], RuntimeError)
        assert "shape (0, 2) for 1 requests" in str(short[0])
        assert [a.tolist() for a in await batch("go")] == [[0.0, 0.0]]
        await batcher.close()

    asyncio.run(go())
