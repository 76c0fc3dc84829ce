"""RedisBus against this machine's Redis: group-committed publishes keep the cluster numbering."""

from __future__ import annotations

import asyncio
import os
import uuid
from typing import Any

import pytest

from app.live.bus import PUBLISH_BATCH_MAX, RedisBus

REDIS_URL = os.environ.get("VLP_TEST_REDIS_URL")
pytestmark = pytest.mark.skipif(
    not REDIS_URL, reason="VLP_TEST_REDIS_URL not set (e.g. redis://127.0.0.1:6379/0)"
)


async def _bus(prefix: str, got: list[dict[str, Any]]) -> RedisBus:
    assert REDIS_URL
    bus = RedisBus(REDIS_URL, got.append, prefix=prefix, block_ms=100)
    await bus.start()
    return bus


async def _wait_for(got: list[dict[str, Any]], n: int, timeout_s: float = 10.0) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while len(got) < n and loop.time() < deadline:
        await asyncio.sleep(0.02)


def test_concurrent_publishes_share_round_trips_and_number_consecutively() -> None:
    prefix = f"vlptest:{uuid.uuid4().hex[:8]}"

    async def scenario() -> None:
        got_a: list[dict[str, Any]] = []
        got_b: list[dict[str, Any]] = []
        a, b = await _bus(prefix, got_a), await _bus(prefix, got_b)
        calls = 0
        script = a._script

        async def counting(*args: Any, **kwargs: Any) -> Any:
            nonlocal calls
            calls += 1
            return await script(*args, **kwargs)

        a._script = counting  # type: ignore[assignment]
        try:
            n = PUBLISH_BATCH_MAX + 100
            seqs = await asyncio.gather(
                *(a.publish("pose", {"i": i}) for i in range(n)),
                *(b.publish("pose", {"i": -i}) for i in range(1, 11)),
            )
            assert None not in seqs
            assert sorted(seqs) == list(range(min(seqs), min(seqs) + n + 10))  # type: ignore
            assert seqs[:n] == sorted(seqs[:n])  # in publish order within a replica
            assert calls <= 4, calls  # batched: not one round trip per message
            await _wait_for(got_a, n + 10)
            await _wait_for(got_b, n + 10)
            # Every replica sees every message once, numbered alike.
            assert [m["seq"] for m in got_a] == [m["seq"] for m in got_b]
            assert sorted(m["seq"] for m in got_a) == sorted(seqs)  # type: ignore[type-var]
            by_seq = {m["seq"]: m["data"]["i"] for m in got_a}
            assert [by_seq[s] for s in seqs[:n]] == list(range(n))
        finally:
            await a.stop()
            await b.stop()
            cleanup = RedisBus(REDIS_URL or "", lambda m: None, prefix=prefix)
            keys = await cleanup._redis.keys(f"{prefix}:*")
            if keys:
                await cleanup._redis.delete(*keys)
            await cleanup.stop()

    asyncio.run(asyncio.wait_for(scenario(), timeout=60))


def test_publish_answers_none_when_redis_is_unreachable() -> None:
    async def scenario() -> None:
        bus = RedisBus("redis://127.0.0.1:1/0", lambda m: None, prefix="vlptest:down")
        try:
            seqs = await asyncio.gather(*(bus.publish("pose", {"i": i}) for i in range(5)))
            assert seqs == [None] * 5
        finally:
            await bus.stop()

    asyncio.run(asyncio.wait_for(scenario(), timeout=30))


def test_stop_ends_the_reader_even_when_it_is_mid_command() -> None:
    """Stopping many times at random points of the reader's blocking XREAD never hangs."""

    async def scenario() -> None:
        for i in range(20):
            bus = await _bus(f"vlptest:stop:{uuid.uuid4().hex[:8]}", [])
            await asyncio.sleep(0.005 * i)  # land the stop at different points of the read
            await asyncio.wait_for(bus.stop(), timeout=10)
            assert bus._reader is not None and bus._reader.done()

    asyncio.run(asyncio.wait_for(scenario(), timeout=120))
