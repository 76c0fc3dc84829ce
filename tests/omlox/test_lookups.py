"""The ingest's agent and floor maps (``OmloxLive.lookups``): old maps are answered at once
while one read renews them in the background; a miss waits for a read; one read at a time;
a read that overlapped an agent's removal is not kept."""

from __future__ import annotations

import asyncio
import threading
import time
from types import SimpleNamespace
from typing import Any

import pytest

from app.live.hub import StreamHub
from app.omlox import live as live_module
from app.omlox.live import OmloxLive


class SlowDatabase:
    """A session factory whose queries wait until ``release`` is set, counting the reads."""

    def __init__(self) -> None:
        self.reads = 0
        self.release = threading.Event()
        self.agents = [1, 2]

    def __call__(self) -> Any:
        db = self

        class Session:
            def __enter__(self) -> Session:
                return self

            def __exit__(self, *_: object) -> None:
                return None

            def scalars(self, stmt: Any) -> list[Any]:
                if "agents" in str(stmt):
                    db.reads += 1
                    db.release.wait(5)
                    return list(db.agents)
                return ["0"]

        return Session()


@pytest.fixture
def slow() -> tuple[OmloxLive, SlowDatabase]:
    db = SlowDatabase()
    return OmloxLive(StreamHub(), SimpleNamespace(session_factory=db)), db  # type: ignore[arg-type]


def test_old_maps_are_answered_at_once_and_renewed_in_the_background(
    slow: tuple[OmloxLive, SlowDatabase], monkeypatch: pytest.MonkeyPatch
) -> None:
    live, db = slow

    async def scenario() -> None:
        db.release.set()
        agents, floors = await live.lookups()  # nothing yet: waited for
        assert sorted(agents.values()) == [1, 2] and list(floors.values()) == ["0"]
        assert db.reads == 1
        monkeypatch.setattr(live_module, "LOOKUP_TTL_S", 0.0)  # the maps are old now
        db.release.clear()
        db.agents = [1, 2, 3]
        t0 = time.perf_counter()
        answers = await asyncio.gather(*(live.lookups() for _ in range(5)))
        assert time.perf_counter() - t0 < 0.5, "old maps are answered without waiting"
        assert all(sorted(a.values()) == [1, 2] for a, _ in answers)
        await asyncio.sleep(0.05)
        assert db.reads == 2, "one read renews them, however many requests asked"
        db.release.set()
        for _ in range(100):
            await asyncio.sleep(0.01)
            if live._lookup_read is None:
                break
        monkeypatch.setattr(live_module, "LOOKUP_TTL_S", 60.0)
        agents, _ = await live.lookups()
        assert sorted(agents.values()) == [1, 2, 3]

    asyncio.run(scenario())


def test_a_miss_waits_for_the_read_and_a_removal_drops_an_overlapping_one(
    slow: tuple[OmloxLive, SlowDatabase], monkeypatch: pytest.MonkeyPatch
) -> None:
    live, db = slow

    async def scenario() -> None:
        db.release.set()
        await live.lookups()
        monkeypatch.setattr(live_module, "LOOKUP_REFRESH_S", 0.0)
        db.agents = [1, 2, 4]
        agents, _ = await live.lookups(refresh=True)  # a name was missed: read, waited for
        assert sorted(agents.values()) == [1, 2, 4]
        # a read that started before an agent's removal is not kept
        db.release.clear()
        pending = asyncio.ensure_future(live.lookups(refresh=True))
        await asyncio.sleep(0.05)
        live.dispatch([{"type": "agent_removed", "data": {"agent_id": 4}}], time.time())
        db.release.set()
        await pending
        assert live._lookups is None  # the next request reads again

    asyncio.run(scenario())
