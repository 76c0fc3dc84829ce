"""MicroBatcher: what arrives together is processed together, every caller gets its own."""

from __future__ import annotations

import asyncio

import pytest

from app.services.batcher import MicroBatcher


class Recorder:
    def __init__(self, delay_s: float = 0.0, fail_on: object = None) -> None:
        self.calls: list[list[object]] = []
        self.delay_s = delay_s
        self.fail_on = fail_on

    async def __call__(self, items: list[object]) -> list[object]:
        self.calls.append(list(items))
        await asyncio.sleep(self.delay_s)
        if self.fail_on in items:
            raise ValueError(f"cannot process {self.fail_on}")
        return [f"done:{item}" for item in items]


def run(coro: object) -> object:
    return asyncio.run(asyncio.wait_for(coro, timeout=5.0))  # type: ignore[arg-type]


def test_items_from_many_callers_go_in_one_call_and_come_back_to_their_callers() -> None:
    async def main() -> None:
        rec = Recorder()
        batcher = MicroBatcher(rec)
        results = await asyncio.gather(*(batcher.submit(i) for i in range(10)))
        assert results == [f"done:{i}" for i in range(10)]
        assert rec.calls == [list(range(10))]

    run(main())


def test_what_arrives_during_a_batch_goes_into_the_next_one_in_order() -> None:
    async def main() -> None:
        rec = Recorder(delay_s=0.05)
        sizes: list[int] = []
        batcher = MicroBatcher(rec, on_batch=sizes.append)
        first = asyncio.create_task(batcher.submit("a"))
        await asyncio.sleep(0.01)  # "a" is being processed
        later = asyncio.gather(batcher.submit_many(["b", "c"]), batcher.submit("d"))
        assert await first == "done:a"
        assert await later == [["done:b", "done:c"], "done:d"]
        assert rec.calls == [["a"], ["b", "c", "d"]]
        assert sizes == [1, 3] and batcher.items == 4 and batcher.batches == 2

    run(main())


def test_batches_are_capped() -> None:
    async def main() -> None:
        rec = Recorder()
        batcher = MicroBatcher(rec, max_items=4)
        assert await batcher.submit_many(list(range(10))) == [f"done:{i}" for i in range(10)]
        assert [len(c) for c in rec.calls] == [4, 4, 2]

    run(main())


def test_a_failing_batch_fails_its_callers_only() -> None:
    async def main() -> None:
        rec = Recorder(fail_on="bad")
        batcher = MicroBatcher(rec)
        with pytest.raises(ValueError, match="cannot process bad"):
            await asyncio.gather(batcher.submit("ok"), batcher.submit("bad"))
        assert await batcher.submit("next") == "done:next"

    run(main())


def test_stop_cancels_what_is_waiting() -> None:
    async def main() -> None:
        batcher = MicroBatcher(Recorder(delay_s=10.0))
        waiting = asyncio.create_task(batcher.submit("slow"))
        await asyncio.sleep(0.01)
        await batcher.stop()
        with pytest.raises(asyncio.CancelledError):
            await waiting
        assert await batcher.submit_many([]) == []

    run(main())


def test_a_batch_that_follows_another_lingers_until_it_fills() -> None:
    async def main() -> None:
        rec = Recorder(delay_s=0.02)
        batcher = MicroBatcher(rec, linger_s=1.0, linger_items=4)
        loop = asyncio.get_running_loop()
        first = asyncio.create_task(batcher.submit("a"))
        await asyncio.sleep(0.005)  # "a" is being processed; "b" arrives meanwhile
        second = asyncio.create_task(batcher.submit("b"))
        await first
        await asyncio.sleep(0.05)  # the batch of "b" lingers for more
        assert rec.calls == [["a"]]
        t0 = loop.time()
        rest = [asyncio.create_task(batcher.submit(x)) for x in "cde"]
        await asyncio.gather(second, *rest)
        assert loop.time() - t0 < 0.5  # filled: it went at once, not after linger_s
        assert rec.calls == [["a"], ["b", "c", "d", "e"]]

    run(main())


def test_a_lingering_batch_goes_after_linger_s_when_it_does_not_fill() -> None:
    async def main() -> None:
        rec = Recorder(delay_s=0.02)
        batcher = MicroBatcher(rec, linger_s=0.05, linger_items=16)
        loop = asyncio.get_running_loop()
        first = asyncio.create_task(batcher.submit("a"))
        await asyncio.sleep(0.005)
        t0 = loop.time()
        assert await asyncio.gather(first, batcher.submit("b")) == ["done:a", "done:b"]
        # "b" waited for "a" (~0.015 s more), then lingered 0.05 s, then took 0.02 s
        assert 0.07 <= loop.time() - t0 < 0.5
        assert rec.calls == [["a"], ["b"]]

    run(main())


def test_a_lone_caller_and_an_idle_batcher_never_linger() -> None:
    async def main() -> None:
        rec = Recorder()
        batcher = MicroBatcher(rec, linger_s=1.0)
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        for i in range(20):  # each waits for its answer before sending the next
            assert await batcher.submit(i) == f"done:{i}"
        assert loop.time() - t0 < 0.5
        assert rec.calls == [[i] for i in range(20)]

    run(main())


def test_stop_while_lingering_cancels_the_waiting_callers() -> None:
    async def main() -> None:
        rec = Recorder(delay_s=0.02)
        batcher = MicroBatcher(rec, linger_s=10.0)
        first = asyncio.create_task(batcher.submit("a"))
        await asyncio.sleep(0.005)
        second = asyncio.create_task(batcher.submit("b"))
        await first
        await asyncio.sleep(0.01)  # "b" lingers
        await batcher.stop()
        with pytest.raises(asyncio.CancelledError):
            await second

    run(main())
