"""Micro-batching: many callers' items processed by one call, without a timer.

The pose solve of one observation is mostly fixed per-call overhead (tiny matrices), so the
observations of every agent that arrive together are solved together. Callers submit items
and await their results; items submitted while a batch is being processed (or within the same
event-loop turn) go together into the next call. An idle service adds no delay: the first item
starts a batch at once.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable
from typing import Generic, TypeVar

T = TypeVar("T")
R = TypeVar("R")


class MicroBatcher(Generic[T, R]):
    def __init__(
        self,
        process: Callable[[list[T]], Awaitable[list[R]]],
        max_items: int = 256,
        on_batch: Callable[[int], None] | None = None,
    ) -> None:
        """``process`` gets a list of items and returns one result per item, in order."""
        self._process = process
        self.max_items = max_items
        self._on_batch = on_batch
        self._waiting: list[tuple[T, asyncio.Future[R]]] = []
        self._runner: asyncio.Task[None] | None = None
        self.batches = 0
        self.items = 0

    async def submit(self, item: T) -> R:
        future: asyncio.Future[R] = asyncio.get_running_loop().create_future()
        self._enqueue([(item, future)])
        return await future

    async def submit_many(self, items: list[T]) -> list[R]:
        """The results of ``items`` in order (they stay in order among themselves, and after
        anything submitted earlier)."""
        if not items:
            return []
        loop = asyncio.get_running_loop()
        futures: list[asyncio.Future[R]] = [loop.create_future() for _ in items]
        self._enqueue(list(zip(items, futures, strict=True)))
        if len(futures) == 1:
            return [await futures[0]]
        return list(await asyncio.gather(*futures))

    def _enqueue(self, entries: list[tuple[T, asyncio.Future[R]]]) -> None:
        self._waiting.extend(entries)
        if self._runner is None or self._runner.done():
            self._runner = asyncio.create_task(self._drain(), name="micro-batcher")

    @property
    def waiting(self) -> int:
        return len(self._waiting)

    async def stop(self) -> None:
        if self._runner is not None and not self._runner.done():
            self._runner.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._runner
        self._fail(self._waiting, asyncio.CancelledError())
        self._waiting = []

    async def _drain(self) -> None:
        while self._waiting:
            await asyncio.sleep(0)  # one loop turn: sockets with a message ready add it
            batch = self._waiting[: self.max_items]
            del self._waiting[: self.max_items]
            try:
                results = await self._process([item for item, _ in batch])
                if len(results) != len(batch):
                    raise RuntimeError(f"{len(results)} results for {len(batch)} items")
            except asyncio.CancelledError:
                self._fail(batch, asyncio.CancelledError())
                raise
            except Exception as exc:  # a bug in process: every caller of the batch hears it
                self._fail(batch, exc)
                continue
            self.batches += 1
            self.items += len(batch)
            if self._on_batch is not None:
                self._on_batch(len(batch))
            for (_, future), result in zip(batch, results, strict=True):
                if not future.done():
                    future.set_result(result)

    @staticmethod
    def _fail(batch: list[tuple[T, asyncio.Future[R]]], exc: BaseException) -> None:
        for _, future in batch:
            if not future.done():
                if isinstance(exc, asyncio.CancelledError):
                    future.cancel()
                else:
                    future.set_exception(exc)
