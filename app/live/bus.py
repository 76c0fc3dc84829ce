"""The fan-out bus: numbers live messages and delivers them to every replica.

``LocalBus`` (default) delivers within this process. ``RedisBus`` (``VLP_REDIS_URL``) appends
each message to a Redis stream with a sequence number taken atomically in the same Lua call, so
every replica sees the same messages in the same order with consecutive ``seq``; each replica
reads the stream and delivers to its own WebSocket clients. After a Redis restart the counter
starts again, the hub notices the jump and tells its clients to resync.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import uuid
from collections.abc import Callable
from typing import Any, Protocol

import orjson

from app.live.hub import encode

log = logging.getLogger(__name__)

Deliver = Callable[[dict[str, Any]], None]


class Bus(Protocol):
    async def start(self) -> None: ...

    async def stop(self) -> None: ...

    async def publish(self, msg_type: str, data: Any = None, **fields: Any) -> int | None: ...

    async def publish_many(
        self, msg_type: str, items: list[tuple[Any, dict[str, Any]]]
    ) -> list[int | None]: ...

    async def ping(self) -> bool: ...

    async def try_lead(self, name: str, ttl_s: float) -> bool: ...

    async def put_mark(self, name: str, value: int, ttl_s: float) -> None: ...

    async def get_mark(self, name: str) -> int | None: ...


def _message(msg_type: str, seq: int, data: Any, fields: dict[str, Any]) -> dict[str, Any]:
    message: dict[str, Any] = {"type": msg_type, "seq": seq, **fields}
    if data is not None:
        message["data"] = data
    return message


class LocalBus:
    """Single process: numbering and delivery happen at once, in the event loop."""

    def __init__(self, deliver: Deliver, current_seq: Callable[[], int]) -> None:
        self._deliver = deliver
        self._current_seq = current_seq
        self._marks: dict[str, int] = {}

    async def start(self) -> None:
        return None

    async def stop(self) -> None:
        return None

    async def publish(self, msg_type: str, data: Any = None, **fields: Any) -> int:
        seq = self._current_seq() + 1
        self._deliver(_message(msg_type, seq, data, fields))
        return seq

    async def publish_many(
        self, msg_type: str, items: list[tuple[Any, dict[str, Any]]]
    ) -> list[int | None]:
        """``publish`` of each (data, fields) in order; their seqs."""
        return [await self.publish(msg_type, data, **fields) for data, fields in items]

    async def ping(self) -> bool:
        return True

    async def try_lead(self, name: str, ttl_s: float) -> bool:
        return True

    async def put_mark(self, name: str, value: int, ttl_s: float) -> None:
        self._marks[name] = value

    async def get_mark(self, name: str) -> int | None:
        return self._marks.get(name)


# KEYS[1] counter, KEYS[2] stream; ARGV[1] approximate maxlen, ARGV[2..] bodies (JSON without
# seq). Numbers them consecutively, atomically for the whole batch; returns the first seq.
_PUBLISH_LUA = """
local n = #ARGV - 1
local last = redis.call('INCRBY', KEYS[1], n)
local first = last - n + 1
for i = 1, n do
  redis.call('XADD', KEYS[2], 'MAXLEN', '~', ARGV[1], '*',
             'seq', first + i - 1, 'body', ARGV[i + 1])
end
return first
"""

#: Most messages one round trip to Redis carries (a bound on the script's run time).
PUBLISH_BATCH_MAX = 256


class RedisBus:
    def __init__(
        self,
        url: str,
        deliver: Deliver,
        *,
        prefix: str = "vlp",
        maxlen: int = 10_000,
        block_ms: int = 1000,
        set_seq: Callable[[int], None] | None = None,
    ) -> None:
        import redis.asyncio as aioredis

        self._redis = aioredis.from_url(
            url, socket_connect_timeout=2, socket_timeout=5, health_check_interval=10
        )
        self._deliver = deliver
        self._set_seq = set_seq
        self._counter = f"{prefix}:live:seq"
        self._stream = f"{prefix}:live:stream"
        self._maxlen = maxlen
        self._block_ms = block_ms
        self._script = self._redis.register_script(_PUBLISH_LUA)
        self._pending: list[tuple[str, asyncio.Future[int | None]]] = []
        self._stopping = False
        self._flusher: asyncio.Task[None] | None = None
        self._reader: asyncio.Task[None] | None = None
        self._last_id = "$"
        self.connected = False
        self.reconnects = 0
        self._replica_id = uuid.uuid4().hex

    async def start(self) -> None:
        with contextlib.suppress(Exception):
            # Start after the newest entry (history before this replica started is not
            # replayed) and at its seq, so this replica's first snapshot numbers like the rest.
            newest = await self._redis.xrevrange(self._stream, count=1)
            if newest:
                entry_id, fields = newest[0]
                self._last_id = entry_id.decode() if isinstance(entry_id, bytes) else entry_id
                if self._set_seq is not None:
                    self._set_seq(int(fields[b"seq"]))
        if self._last_id == "$":
            self._last_id = "0-0"
        self._reader = asyncio.create_task(self._read_forever(), name="redis-bus-reader")

    async def stop(self) -> None:
        if self._flusher is not None and not self._flusher.done():
            with contextlib.suppress(Exception):
                await asyncio.wait_for(asyncio.shield(self._flusher), timeout=2.0)
        self._stopping = True
        if self._reader is not None:
            self._reader.cancel()
            # A cancel that lands while redis-py's socket timeout expires can come out of the
            # command as a TimeoutError; the flag ends the loop then, the bound ends the wait.
            with contextlib.suppress(asyncio.CancelledError, TimeoutError):
                await asyncio.wait_for(self._reader, timeout=5.0)
        await self._redis.aclose()

    async def publish(self, msg_type: str, data: Any = None, **fields: Any) -> int | None:
        """Number and append one message; its seq, or None when Redis is unreachable.

        Group commit: messages published while a round trip is in flight wait for it and then
        go together in the next one, so under load one script call carries many fixes (the
        per-call client cost was a tenth of a fix's CPU) while an idle bus adds no delay.
        """
        return await self._enqueue(msg_type, data, fields)

    async def publish_many(
        self, msg_type: str, items: list[tuple[Any, dict[str, Any]]]
    ) -> list[int | None]:
        """``publish`` of each (data, fields), numbered in order, in as few round trips as
        the batch limit allows; their seqs (None where Redis was unreachable)."""
        if not items:
            return []
        waits = [self._enqueue(msg_type, data, fields) for data, fields in items]
        return list(await asyncio.gather(*waits))

    def _enqueue(
        self, msg_type: str, data: Any, fields: dict[str, Any]
    ) -> asyncio.Future[int | None]:
        body: dict[str, Any] = {"type": msg_type, **fields}
        if data is not None:
            body["data"] = data
        done: asyncio.Future[int | None] = asyncio.get_running_loop().create_future()
        self._pending.append((encode(body), done))
        if self._flusher is None or self._flusher.done():
            self._flusher = asyncio.create_task(self._flush(), name="redis-bus-publish")
        return done

    async def _flush(self) -> None:
        while self._pending:
            batch = self._pending[:PUBLISH_BATCH_MAX]
            del self._pending[:PUBLISH_BATCH_MAX]
            try:
                first = int(
                    await self._script(
                        keys=[self._counter, self._stream],
                        args=[self._maxlen, *(text for text, _ in batch)],
                    )
                )
                results: list[int | None] = [first + i for i in range(len(batch))]
            except asyncio.CancelledError:
                for _, done in batch:
                    if not done.done():
                        done.set_result(None)
                raise
            except Exception as exc:  # Redis down: fixes are still stored, only fan-out fails
                log.warning("live publish failed (%s): %s", type(exc).__name__, exc)
                results = [None] * len(batch)
            for (_, done), seq in zip(batch, results, strict=True):
                if not done.done():
                    done.set_result(seq)

    async def ping(self) -> bool:
        try:
            return bool(await self._redis.ping())
        except Exception:
            return False

    async def try_lead(self, name: str, ttl_s: float) -> bool:
        """Hold a lease so that one replica runs cluster-wide jobs (SET NX PX, renewed by the
        holder); False when another replica holds it or Redis is unreachable."""
        key = f"{self._counter.rsplit(':', 2)[0]}:lead:{name}"
        ttl_ms = int(ttl_s * 1000)
        try:
            if await self._redis.set(key, self._replica_id, nx=True, px=ttl_ms):
                return True
            if await self._redis.get(key) == self._replica_id.encode():
                await self._redis.pexpire(key, ttl_ms)
                return True
        except Exception:
            return False
        return False

    async def put_mark(self, name: str, value: int, ttl_s: float) -> None:
        """Record a number for whichever replica needs it next (e.g. the last ``seq`` a lease
        holder's job finished), kept ``ttl_s``; Redis away: not recorded."""
        key = f"{self._counter.rsplit(':', 2)[0]}:mark:{name}"
        with contextlib.suppress(Exception):
            await self._redis.set(key, str(int(value)), px=int(ttl_s * 1000))

    async def get_mark(self, name: str) -> int | None:
        key = f"{self._counter.rsplit(':', 2)[0]}:mark:{name}"
        try:
            value = await self._redis.get(key)
        except Exception:
            return None
        return int(value) if value is not None else None

    async def _read_forever(self) -> None:
        backoff = 0.1
        while not self._stopping:
            try:
                entries = await self._redis.xread(
                    {self._stream: self._last_id}, block=self._block_ms, count=1000
                )
                if not self.connected:
                    self.connected = True
                backoff = 0.1
                for _stream, items in entries or []:
                    for entry_id, fields in items:
                        self._last_id = (
                            entry_id.decode() if isinstance(entry_id, bytes) else entry_id
                        )
                        self._deliver_entry(fields)
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                if self._stopping:
                    return
                if self.connected:
                    log.warning("redis bus disconnected: %s; reconnecting", exc)
                    self.reconnects += 1
                self.connected = False
                # Keep _last_id: a restarted Redis numbers new entries from the current time,
                # so they still come after it, and the hub sees the seq restart and resyncs.
                await asyncio.sleep(backoff)
                backoff = min(backoff * 2, 5.0)

    def _deliver_entry(self, fields: dict[bytes, bytes]) -> None:
        try:
            message = orjson.loads(fields[b"body"])
            seq = int(fields[b"seq"])
        except (KeyError, ValueError) as exc:
            log.error("bad live stream entry %r: %s", fields, exc)
            return
        self._deliver({"type": message.pop("type"), "seq": seq, **message})
