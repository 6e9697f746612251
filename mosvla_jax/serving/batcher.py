"""Concurrent `act` requests batched into one forward, each row with its own skill, run in a worker thread while
the event loop goes on taking requests.

A batch waits for as many requests as there are active robots (clients that asked for an action within the last
`active_s`; a robot at control rate asks once per step), at most `max_batch` and at most `max_wait_s` after its
first request. So one robot alone never waits, and robots that ask together share one forward.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np

log = logging.getLogger(__name__)
ActFunction = Callable[[np.ndarray, list[str], list[Any]], np.ndarray]  # (B,H,W,3), B texts, B skills -> (B, d_a)


@dataclasses.dataclass
class _Pending:
    image: np.ndarray
    instruction: str
    skill: Any
    future: asyncio.Future


@dataclasses.dataclass
class BatchStats:
    """What the batcher has run: forwards, rows, and the size of the largest batch."""

    batches: int = 0
    rows: int = 0
    largest: int = 0


class ActBatcher:
    """Collects act requests into batches of up to `max_batch` rows, waiting at most `max_wait_s` after the
    first; with `batching` off every request is a batch of one. `act` is called in one worker thread."""

    def __init__(
        self,
        act: ActFunction,
        max_batch: int = 32,
        max_wait_s: float = 0.005,
        batching: bool = True,
        active_s: float = 1.0,
    ):
        self._act, self.max_batch, self.max_wait_s = act, (max_batch if batching else 1), max_wait_s
        self.active_s = active_s
        self._queue: asyncio.Queue[_Pending] | None = None
        self._runner: asyncio.Task | None = None
        self._last_seen: dict[Any, float] = {}
        self.stats = BatchStats()

    def active_clients(self) -> int:
        """How many clients asked for an action within the last `active_s` (at least 1)."""
        now = time.perf_counter()
        self._last_seen = {c: t for c, t in self._last_seen.items() if now - t <= self.active_s}
        return max(1, len(self._last_seen))

    def forget(self, client: Any) -> None:
        """`client` left (its connection closed): batches stop waiting for it."""
        self._last_seen.pop(client, None)

    async def act(self, image: np.ndarray, instruction: str, skill: Any, client: Any = None) -> np.ndarray:
        """The action (d_a,) for one image (H, W, 3) uint8, instruction and skill, computed in some batch;
        `client` says which robot asks (a batch waits for every active one)."""
        self._last_seen[client] = time.perf_counter()
        if self._queue is None:
            self._queue = asyncio.Queue()
            self._runner = asyncio.create_task(self._run())
        future = asyncio.get_running_loop().create_future()
        await self._queue.put(_Pending(image, instruction, skill, future))
        return await future

    async def close(self) -> None:
        """Stop the batching task (pending requests are cancelled)."""
        if self._runner is not None:
            self._runner.cancel()
            await asyncio.gather(self._runner, return_exceptions=True)

    async def _run(self) -> None:
        assert self._queue is not None
        while True:
            batch = [await self._queue.get()]
            deadline = time.perf_counter() + self.max_wait_s
            expected = min(self.max_batch, self.active_clients())
            while len(batch) < expected:
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    break
                try:
                    batch.append(await asyncio.wait_for(self._queue.get(), remaining))
                except TimeoutError:
                    break
            live = [p for p in batch if not p.future.done()]  # a vanished client's request is dropped
            for group in _by_image_shape(live):
                await self._forward(group)

    async def _forward(self, group: list[_Pending]) -> None:
        images = np.stack([p.image for p in group])
        loop = asyncio.get_running_loop()
        try:
            actions = await loop.run_in_executor(
                None, self._act, images, [p.instruction for p in group], [p.skill for p in group]
            )
        except Exception as error:
            if len(group) > 1:  # one bad row must not fail the others: act on each alone
                for pending in group:
                    await self._forward([pending])
                return
            _settle(group[0], error=error)
            return
        self.stats.batches += 1
        self.stats.rows += len(group)
        self.stats.largest = max(self.stats.largest, len(group))
        for pending, action in zip(group, actions, strict=True):
            _settle(pending, result=np.asarray(action, np.float32))


def _by_image_shape(batch: list[_Pending]) -> list[list[_Pending]]:
    groups: dict[tuple, list[_Pending]] = {}
    for pending in batch:
        groups.setdefault(pending.image.shape, []).append(pending)
    return list(groups.values())


def _settle(pending: _Pending, result: Any = None, error: BaseException | None = None) -> None:
    if pending.future.done():  # the client went away meanwhile
        return
    if error is not None:
        pending.future.set_exception(error)
    else:
        pending.future.set_result(result)
