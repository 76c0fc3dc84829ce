"""In-process fan-out of live messages to WebSocket clients.

Each message gets the next ``seq`` and is encoded once. Every client has a bounded queue; a
client whose queue is full is disconnected (it reconnects and gets a fresh snapshot), so a
slow reader never delays the others.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)


class Subscriber:
    def __init__(self, maxsize: int) -> None:
        self.queue: asyncio.Queue[str] = asyncio.Queue(maxsize=maxsize)
        self.overflowed = asyncio.Event()

    def offer(self, message: str) -> bool:
        try:
            self.queue.put_nowait(message)
            return True
        except asyncio.QueueFull:
            self.overflowed.set()
            return False


class StreamHub:
    def __init__(self, queue_size: int = 1000) -> None:
        self.seq = 0
        self._queue_size = queue_size
        self._subscribers: set[Subscriber] = set()
        self.dropped_clients = 0

    def bind_loop(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop

    def publish_soon(self, msg_type: str, data: Any = None, **fields: Any) -> None:
        """Publish from any thread (sync routes run in a thread pool)."""
        loop = getattr(self, "_loop", None)
        if loop is None or loop.is_closed():
            return
        loop.call_soon_threadsafe(lambda: self.publish(msg_type, data, **fields))

    @property
    def client_count(self) -> int:
        return len(self._subscribers)

    def publish(self, msg_type: str, data: Any = None, **fields: Any) -> int:
        """Send ``{"type", "seq", **fields, "data"}`` to every subscriber; returns its seq."""
        self.seq += 1
        message: dict[str, Any] = {"type": msg_type, "seq": self.seq, **fields}
        if data is not None:
            message["data"] = data
        text = json.dumps(message, separators=(",", ":"))
        for sub in list(self._subscribers):
            if not sub.offer(text):
                self._subscribers.discard(sub)
                self.dropped_clients += 1
        return self.seq

    def subscribe(self, snapshot: Callable[[], list[Any]]) -> tuple[Subscriber, str]:
        """Register a subscriber and build its snapshot with no await in between, so the
        snapshot's seq and the first queued message are consecutive."""
        sub = Subscriber(self._queue_size)
        text = json.dumps(
            {"type": "snapshot", "seq": self.seq, "data": snapshot()}, separators=(",", ":")
        )
        self._subscribers.add(sub)
        return sub, text

    def unsubscribe(self, sub: Subscriber) -> None:
        self._subscribers.discard(sub)

    def heartbeat(self) -> str:
        return json.dumps(
            {"type": "heartbeat", "seq": self.seq, "ts": time.time()}, separators=(",", ":")
        )
