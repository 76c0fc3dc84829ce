"""To the server and back: the ingest WebSocket (``/ws/v1/agents/{id}``) for decoded lamps and
``POST /api/v1/agents/{id}/frames`` for crops.

Flow control: at most ``max_in_flight`` (2) messages unanswered; a newer frame replaces the one
waiting to go (the newest frame wins; the replaced one is reported ``superseded``). While the
link is down, decoded observations go to a bounded offline buffer (the oldest dropped and
counted) and are sent as one burst when it is back; a message sent but not answered when the
link broke is reported ``lost`` and never sent again (the server may have solved it), so no
observation is sent twice. Reconnects back off exponentially with jitter up to
``backoff_max_s``. A refused token (HTTP 401/403 on the handshake, close code 1008) raises
:class:`AuthRefused`: there is no point in retrying it.

Notices: the server also pushes messages that answer nothing (``{"type": "lamps_changed"}``
when the lamp registry changes); they carry no ``id``, go to ``on_notice`` and leave the
unanswered count alone. ``on_reconnect`` is called each time the link comes back (a notice
pushed while it was down was missed).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import random
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import httpx
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidStatus, WebSocketException

from app.agent.local import AuthRefused

log = logging.getLogger("vlp.agent")


@dataclass
class Outgoing:
    """One frame's message: ``payload`` the observation (or frames meta), ``files`` crops."""

    id: int
    frame: Any
    payload: dict[str, Any]
    files: list[bytes] = field(default_factory=list)
    offsets: list[list[int]] = field(default_factory=list)
    sent_at: float | None = None
    bytes_sent: int = 0
    edge_ms: float | None = None  # CPU ms the robot spent decoding the frame


@dataclass
class Answer:
    out: Outgoing
    kind: str  # ack | error | skipped | superseded | dropped | lost
    result: dict[str, Any] | None = None
    detail: Any = None
    at: float = field(default_factory=time.time)


AnswerFn = Callable[[Answer], None]

#: The server's pushes on the ingest socket (``type``): never an answer to an observation.
NOTICE_TYPES = frozenset({"lamps_changed"})


@dataclass
class LinkStats:
    sent: int = 0
    acked: int = 0
    errors: int = 0
    skipped: int = 0
    superseded: int = 0
    dropped: int = 0
    lost: int = 0
    buffered_sent: int = 0
    notices: int = 0
    reconnects: int = 0
    bytes_sent: int = 0
    state: str = "connecting"
    refused: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


class _Window:
    """What both links share: the unanswered set, the one waiting slot, the answers."""

    def __init__(self, on_answer: AnswerFn, max_in_flight: int) -> None:
        self.on_answer = on_answer
        self.max_in_flight = max_in_flight
        self.in_flight: dict[int, Outgoing] = {}
        self.pending: Outgoing | None = None
        self.stats = LinkStats()
        self.idle = asyncio.Event()
        self.idle.set()

    def _answer(self, out: Outgoing, kind: str, **kw: Any) -> None:
        counter = {"ack": "acked", "error": "errors", "skipped": "skipped"}.get(kind, kind)
        setattr(self.stats, counter, getattr(self.stats, counter) + 1)
        self.on_answer(Answer(out, kind, **kw))

    def _update_idle(self) -> None:
        if not self.in_flight and self.pending is None and not self._backlog():
            self.idle.set()
        else:
            self.idle.clear()

    def _backlog(self) -> int:
        return 0

    async def drain(self, timeout_s: float) -> bool:
        """Wait until every message is answered (or dropped); False on timeout."""
        self._update_idle()
        try:
            async with asyncio.timeout(timeout_s):
                await self.idle.wait()
        except TimeoutError:
            return False
        return True


class IngestLink(_Window):
    """The ingest WebSocket, kept up by :meth:`run` (a task)."""

    def __init__(
        self,
        url: str,
        on_answer: AnswerFn,
        *,
        max_in_flight: int = 2,
        offline_buffer: int = 600,
        backoff_max_s: float = 2.0,
        on_notice: Callable[[dict[str, Any]], None] | None = None,
        on_reconnect: Callable[[], None] | None = None,
    ) -> None:
        super().__init__(on_answer, max_in_flight)
        self.on_notice = on_notice
        self.on_reconnect = on_reconnect
        self.url = url
        self.offline: deque[Outgoing] = deque()
        self.offline_max = offline_buffer
        self.backoff_max_s = backoff_max_s
        self.ws: ClientConnection | None = None
        self.up = asyncio.Event()
        self._lock = asyncio.Lock()
        self.up_since: float | None = None

    def _backlog(self) -> int:
        return len(self.offline)

    async def submit(self, out: Outgoing) -> None:
        if self.ws is None:
            self._buffer(out)
        elif len(self.in_flight) < self.max_in_flight:
            await self._send(out)
        else:
            if self.pending is not None:
                self._answer(self.pending, "superseded")
            self.pending = out
        self._update_idle()

    def _buffer(self, out: Outgoing) -> None:
        if self.offline_max == 0:
            self._answer(out, "dropped")
            return
        while len(self.offline) >= self.offline_max:
            self._answer(self.offline.popleft(), "dropped")
        self.offline.append(out)

    async def _send(self, out: Outgoing) -> None:
        ws = self.ws
        if ws is None:
            self._buffer(out)
            return
        text = json.dumps({"id": out.id, **out.payload}, separators=(",", ":"))
        out.sent_at = time.time()
        out.bytes_sent = len(text) + (6 if len(text) < 126 else 8)  # + the frame header
        self.in_flight[out.id] = out
        self.stats.sent += 1
        self.stats.bytes_sent += out.bytes_sent
        try:
            await ws.send(text)
        except (ConnectionClosed, OSError):
            pass  # the reader sees the close and reports what was in flight as lost

    async def _pump(self) -> None:
        async with self._lock:
            while self.ws is not None and self.offline:
                self.stats.buffered_sent += 1
                await self._send(self.offline.popleft())
            if (
                self.ws is not None
                and self.pending is not None
                and len(self.in_flight) < self.max_in_flight
            ):
                out, self.pending = self.pending, None
                await self._send(out)
        self._update_idle()

    async def run(self) -> None:
        """Connect, read answers, reconnect with backoff; returns only by cancellation or
        :class:`AuthRefused` (raised)."""
        attempt = 0
        while True:
            try:
                async with connect(
                    self.url, open_timeout=5, ping_interval=5, ping_timeout=10, max_size=2**22
                ) as ws:
                    again = self.stats.state != "connecting"
                    if again:
                        self.stats.reconnects += 1
                    self.ws = ws
                    self.stats.state = "up"
                    self.up_since = time.time()
                    self.up.set()
                    attempt = 0
                    if again and self.on_reconnect is not None:
                        self.on_reconnect()
                    await self._pump()
                    await self._read(ws)
            except InvalidStatus as exc:
                code = exc.response.status_code
                if code in (401, 403):
                    self._refused(f"the server refused the token (HTTP {code} on {self._path()})")
                log.warning("ingest handshake: HTTP %s", code)
            except ConnectionClosed as exc:
                rcvd = exc.rcvd
                if rcvd is not None and rcvd.code == 1008:
                    self._refused(f"the server closed the link: {rcvd.reason or 'policy'}")
                log.warning("ingest link closed: %s", exc)
            except (OSError, WebSocketException, TimeoutError) as exc:
                if self.stats.state == "up":
                    log.warning("ingest link down: %s", exc)
            finally:
                self._down()
            attempt += 1
            delay = min(self.backoff_max_s, 0.1 * 2 ** min(attempt, 10))
            await asyncio.sleep(delay * random.uniform(0.5, 1.0))

    def _path(self) -> str:
        return self.url.split("?")[0]

    def _refused(self, why: str) -> None:
        self.stats.refused = why
        self.stats.state = "refused"
        self._down()
        raise AuthRefused(why)

    def _down(self) -> None:
        self.ws = None
        self.up.clear()
        if self.stats.state != "refused":
            self.stats.state = "down"
        for out in list(self.in_flight.values()):
            self._answer(out, "lost")
        self.in_flight.clear()
        if self.pending is not None:
            out, self.pending = self.pending, None
            self._buffer(out)
        self._update_idle()

    async def _read(self, ws: ClientConnection) -> None:
        async for raw in ws:
            try:
                msg = json.loads(raw)
            except ValueError:
                continue
            if not isinstance(msg, dict):
                continue
            kind = msg.get("type")
            if kind in NOTICE_TYPES:  # pushed by the server: no observation's answer
                self.stats.notices += 1
                if self.on_notice is not None:
                    self.on_notice(msg)
                continue
            out = self.in_flight.pop(msg.get("id"), None)
            if out is None:
                continue
            if kind == "ack":
                self._answer(out, "ack", result=msg.get("result"))
            elif kind == "skipped":
                self._answer(out, "skipped", detail=msg.get("reason"))
            else:
                self._answer(out, "error", detail={"status": msg.get("status"), **_d(msg)})
            await self._pump()
        rcvd = ws.close_code
        if rcvd == 1008:
            self._refused(f"the server closed the link: {ws.close_reason or 'policy'}")


def _d(msg: dict[str, Any]) -> dict[str, Any]:
    return {"detail": msg.get("detail")}


class FramesLink(_Window):
    """``POST /frames`` with the crops (or the frame), the same window and newest-wins rule;
    crops are not buffered offline (dropped and counted)."""

    def __init__(
        self,
        client: httpx.AsyncClient,
        url: str,
        token: str,
        on_answer: AnswerFn,
        *,
        max_in_flight: int = 2,
        backoff_max_s: float = 2.0,
    ) -> None:
        super().__init__(on_answer, max_in_flight)
        self.client = client
        self.url = url
        self.headers = {"Authorization": f"Bearer {token}"}
        self.backoff_max_s = backoff_max_s
        self._retry_at = 0.0
        self._attempt = 0
        self._tasks: set[asyncio.Task[None]] = set()
        self.refused: AuthRefused | None = None
        self.stats.state = "up"

    async def submit(self, out: Outgoing) -> None:
        if self.refused is not None:
            raise self.refused
        if time.monotonic() < self._retry_at:
            self._answer(out, "dropped")
        elif len(self.in_flight) < self.max_in_flight:
            self._start(out)
        else:
            if self.pending is not None:
                self._answer(self.pending, "superseded")
            self.pending = out
        self._update_idle()

    def _start(self, out: Outgoing) -> None:
        self.in_flight[out.id] = out
        task = asyncio.create_task(self._post(out))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _post(self, out: Outgoing) -> None:
        meta = json.dumps(out.payload, separators=(",", ":"))
        files = [
            ("image", (f"crop{i}.png", b, "application/octet-stream"))
            for i, b in enumerate(out.files)
        ]
        out.sent_at = time.time()
        out.bytes_sent = len(meta) + sum(len(b) for b in out.files) + 180 * (1 + len(files))
        self.stats.sent += 1
        self.stats.bytes_sent += out.bytes_sent
        try:
            r = await self.client.post(
                self.url, data={"meta": meta}, files=files, headers=self.headers
            )
        except httpx.HTTPError as exc:
            self.in_flight.pop(out.id, None)
            self._attempt += 1
            delay = min(self.backoff_max_s, 0.1 * 2 ** min(self._attempt, 10))
            self._retry_at = time.monotonic() + delay * random.uniform(0.5, 1.0)
            self.stats.state = "down"
            self._answer(out, "lost", detail=str(exc))
        else:
            self.in_flight.pop(out.id, None)
            self._attempt = 0
            self.stats.state = "up"
            if r.status_code in (401, 403):
                self.refused = AuthRefused(f"the server refused the token (HTTP {r.status_code})")
                self.stats.refused = str(self.refused)
                self.stats.state = "refused"
                self._answer(out, "error", detail={"status": r.status_code})
            elif r.status_code == 200:
                self._answer(out, "ack", result=r.json())
            else:
                try:
                    detail = r.json().get("detail")
                except ValueError:
                    detail = r.text[:200]
                self._answer(out, "error", detail={"status": r.status_code, "detail": detail})
        if self.pending is not None and len(self.in_flight) < self.max_in_flight:
            nxt, self.pending = self.pending, None
            self._start(nxt)
        self._update_idle()

    async def close(self) -> None:
        for task in list(self._tasks):
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task


class SurveyRefused(RuntimeError):
    """The server will not take samples for this survey (unknown, applied, not this robot's):
    not worth retrying."""


@dataclass
class SurveyStats:
    queued: int = 0
    posted: int = 0
    batches: int = 0
    dropped: int = 0
    failures: int = 0
    bytes_sent: int = 0
    state: str = "up"

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


class SurveyLink:
    """``POST /api/v1/surveys/{id}/samples`` in batches (``batch`` samples, or what a second
    gathered), each with its own ``Idempotency-Key`` so a batch retried after a lost answer is
    stored once. While the server is away samples wait in a bounded buffer (the oldest dropped,
    counted) and are retried with backoff and jitter; 401/403 raise :class:`AuthRefused`,
    404/409/422 :class:`SurveyRefused` (from :meth:`run`)."""

    def __init__(
        self,
        client: httpx.AsyncClient,
        url: str,
        token: str,
        *,
        batch: int = 50,
        buffer_max: int = 5000,
        backoff_max_s: float = 2.0,
        flush_s: float = 1.0,
    ) -> None:
        self.client = client
        self.url = url
        self.headers = {"Authorization": f"Bearer {token}"}
        self.batch = batch
        self.buffer_max = buffer_max
        self.backoff_max_s = backoff_max_s
        self.flush_s = flush_s
        self.pending: deque[dict[str, Any]] = deque()
        self.inflight: list[dict[str, Any]] | None = None
        self.stats = SurveyStats()
        self.server_total: int | None = None
        self._wake = asyncio.Event()
        self._idle = asyncio.Event()
        self._idle.set()
        self._flush = False

    def add(self, sample: dict[str, Any]) -> None:
        while len(self.pending) >= self.buffer_max:
            self.pending.popleft()
            self.stats.dropped += 1
        self.pending.append(sample)
        self.stats.queued += 1
        self._idle.clear()
        if len(self.pending) >= self.batch:
            self._wake.set()

    async def run(self) -> None:
        attempt = 0
        key = ""
        while True:
            if not self.pending and self.inflight is None:
                self._idle.set()
            # asyncio.timeout, not wait_for: 3.11's wait_for can swallow the cancellation that
            # stops this task when the two meet (the task then never ends)
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(self.flush_s):
                    await self._wake.wait()
            self._wake.clear()
            while self.pending or self.inflight is not None:
                if self.inflight is None:
                    n = min(self.batch, len(self.pending))
                    self.inflight = [self.pending.popleft() for _ in range(n)]
                    key = f"vlp-agent-{random.getrandbits(64):016x}"  # kept across retries
                body = self.inflight
                text = json.dumps({"samples": body}, separators=(",", ":"))
                headers = {**self.headers, "Content-Type": "application/json"}
                headers["Idempotency-Key"] = key
                retry_after = 0.0
                try:
                    r = await self.client.post(self.url, content=text, headers=headers)
                except httpx.HTTPError as exc:
                    if self.stats.state == "up":
                        log.warning("survey samples: %s", exc)
                    r = None
                if r is not None and r.status_code in (401, 403):
                    self.stats.state = "refused"
                    raise AuthRefused(
                        f"the server refused the survey samples (HTTP {r.status_code}: "
                        f"{_detail_of(r)})"
                    )
                if r is not None and r.status_code in (404, 409, 413, 422):
                    self.stats.state = "refused"
                    raise SurveyRefused(f"HTTP {r.status_code}: {_detail_of(r)}")
                if r is None or r.status_code != 200:  # unreachable, 5xx, 429: again, same key
                    self.stats.failures += 1
                    self.stats.state = "down"
                    attempt += 1
                    ra = r.headers.get("Retry-After", "") if r is not None else ""
                    retry_after = min(float(ra), 10.0) if ra.isdigit() else 0.0
                    delay = max(retry_after, min(self.backoff_max_s, 0.1 * 2 ** min(attempt, 10)))
                    await asyncio.sleep(delay * random.uniform(0.5, 1.0))
                    continue
                self.inflight, attempt = None, 0
                self.stats.state = "up"
                self.stats.posted += len(body)
                self.stats.batches += 1
                self.stats.bytes_sent += len(text)
                with contextlib.suppress(ValueError, AttributeError, TypeError):
                    self.server_total = int(r.json().get("samples", 0))
                if len(self.pending) < self.batch and not self._flush:
                    break

    async def drain(self, timeout_s: float) -> bool:
        """Post what is left now; False if it is not all in after ``timeout_s``."""
        self._flush = True
        self._wake.set()
        try:
            async with asyncio.timeout(timeout_s):
                await self._idle.wait()
        except TimeoutError:
            return False
        return not self.pending and self.inflight is None


def _detail_of(r: httpx.Response) -> str:
    try:
        return str(r.json().get("detail"))
    except (ValueError, AttributeError):
        return r.text[:200]
