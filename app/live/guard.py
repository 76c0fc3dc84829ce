"""Who holds each open WebSocket: caps at the handshake, and a cut-off when tokens change.

A token is checked when a socket opens, but a socket can stay open for days. Every open socket
(live stream and ingest) is registered here with its principal and the token it presented.
Whenever tokens change (a revocation, a rotation, an agent deleted: the ``tokens_changed`` and
``agent_removed`` bus messages reach every replica) and every ``period_s`` besides (an overlap
window that ran out, a broadcast this replica missed), every registered token is resolved
again, through the token cache, and a socket whose token no longer resolves to the same
principal is told to close (1008 "token revoked"). The periodic pass costs a hash and a dict
look-up per distinct token; a cache miss goes to the database in a worker thread, all misses
of a pass in one session.

Caps (per replica, counted here): sockets per token (the bootstrap admin token is exempt),
anonymous live-stream sockets in all and per client address, ingest sockets per agent. A socket
over a cap is refused before it subscribes to anything (close 1013, try again later).

Notices: :meth:`SocketGuard.notify` hands a message to every open socket of a kind (each
replica for its own sockets: the bus delivers the message that causes it to every replica),
which its handler sends when it next can (``GuardedSocket.take_notices``; the latest of each
key); the ingest sockets get ``lamps_changed`` so that agents refetch the registry at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections import Counter as Tally
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Literal

from prometheus_client import Counter

from app.services.auth import Principal

log = logging.getLogger(__name__)

Kind = Literal["positions", "ingest"]
#: Resolves tokens again: token -> principal (None: no longer valid). Tokens it leaves out
#: could not be checked this time (the database is down) and are kept.
Resolver = Callable[[list[str]], Awaitable[dict[str, Principal | None]]]

REVOKED_REASON = "token revoked"

WS_REFUSED = Counter(
    "vlp_ws_refused_total", "WebSockets refused at the handshake for a cap (1013)", ["cap"]
)
WS_REVOKED = Counter(
    "vlp_ws_revoked_total", "Open WebSockets closed because their token stopped resolving"
)


@dataclass(frozen=True)
class SocketCaps:
    """Most sockets at once on one replica (0: no cap)."""

    per_token: int = 16
    anonymous: int = 64
    anonymous_per_client: int = 8
    ingest_per_agent: int = 2


@dataclass(eq=False)
class GuardedSocket:
    """One open socket. ``revoked`` is set (and ``on_revoke`` called) when it must close."""

    kind: Kind
    principal: Principal | None
    token: str | None
    client: str
    keys: tuple[str, ...] = ()
    revoked: asyncio.Event = field(default_factory=asyncio.Event)
    reason: str = ""
    on_revoke: Callable[[], None] | None = None
    #: Messages for the client that its handler has not sent yet, the latest of each key (a
    #: second lamps_changed before the handler sent the first says nothing more), and what
    #: wakes the handler.
    notices: dict[str, str] = field(default_factory=dict)
    on_notice: Callable[[], None] | None = None

    def notify(self, key: str, text: str) -> None:
        if self.revoked.is_set():
            return
        waiting = key in self.notices
        self.notices[key] = text
        if self.on_notice is not None and not waiting:
            try:
                self.on_notice()
            except Exception:  # the socket's own wake-up; the notice waits for its next turn
                log.exception("on_notice of a %s socket failed", self.kind)

    def take_notices(self) -> list[str]:
        out, self.notices = list(self.notices.values()), {}
        return out

    def revoke(self, reason: str) -> None:
        if self.revoked.is_set():
            return
        self.reason = reason
        self.revoked.set()
        if self.on_revoke is not None:
            try:
                self.on_revoke()
            except Exception:  # the socket's own wake-up; the event is set regardless
                log.exception("on_revoke of a %s socket failed", self.kind)


def _same(a: Principal | None, b: Principal | None) -> bool:
    if a is None or b is None:
        return a is b
    return (a.role, a.agent_id, a.token_id) == (b.role, b.agent_id, b.token_id)


class SocketGuard:
    def __init__(self, resolve: Resolver, caps: SocketCaps | None = None, period_s: float = 1.0):
        self._resolve = resolve
        self.caps = caps or SocketCaps()
        self._period_s = period_s
        self._sockets: set[GuardedSocket] = set()
        self._counts: Tally[str] = Tally()
        self._wake: asyncio.Event | None = None
        self._task: asyncio.Task[None] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.revoked_total = 0
        self.refused: Tally[str] = Tally()

    # ------------------------------------------------------------------ registry

    def __len__(self) -> int:
        return len(self._sockets)

    def count(self, kind: Kind | None = None) -> int:
        return sum(1 for s in self._sockets if kind is None or s.kind == kind)

    def _caps_of(
        self, kind: Kind, principal: Principal | None, client: str
    ) -> list[tuple[str, str, int]]:
        """The caps a new socket counts against: (counter key, cap name, cap)."""
        caps = self.caps
        if kind == "ingest":
            agent = principal.agent_id if principal is not None else None
            return [(f"ingest:{agent}", "ingest_per_agent", caps.ingest_per_agent)]
        if principal is None:
            return [
                ("anonymous", "anonymous", caps.anonymous),
                (f"anonymous:{client}", "anonymous_per_client", caps.anonymous_per_client),
            ]
        if principal.token_id is None:  # the bootstrap admin token: trusted, not capped
            return []
        return [(f"token:{principal.token_id}", "per_token", caps.per_token)]

    def admit(
        self, kind: Kind, principal: Principal | None, token: str | None, client: str
    ) -> GuardedSocket | str:
        """Register a socket that is about to be accepted, or say (a close reason) which cap
        refuses it."""
        limits = self._caps_of(kind, principal, client)
        for key, name, cap in limits:
            if cap and self._counts[key] >= cap:
                self.refused[name] += 1
                WS_REFUSED.labels(name).inc()
                return _REFUSALS[name].format(cap=cap)
        entry = GuardedSocket(kind, principal, token, client, tuple(k for k, _, _ in limits))
        for key in entry.keys:
            self._counts[key] += 1
        self._sockets.add(entry)
        if token is not None:
            self._ensure_running()
        return entry

    def release(self, entry: GuardedSocket) -> None:
        if entry not in self._sockets:
            return
        self._sockets.discard(entry)
        for key in entry.keys:
            self._counts[key] -= 1
            if self._counts[key] <= 0:
                del self._counts[key]
        if not self._sockets and self._wake is not None:
            self._wake.set()  # the loop sees nothing left and ends

    def notify(self, kind: Kind, key: str, text: str) -> int:
        """Queue ``text`` (an encoded message; it replaces a ``key`` one not sent yet) for
        every open socket of ``kind``; how many."""
        targets = [s for s in self._sockets if s.kind == kind]
        for sock in targets:
            sock.notify(key, text)
        return len(targets)

    # ------------------------------------------------------------------ re-checks

    def recheck_soon(self) -> None:
        """Re-validate every socket's token now (from the event loop)."""
        if self._wake is not None:
            self._wake.set()

    def recheck_from_thread(self) -> None:
        """``recheck_soon`` from a worker thread (a sync route that changed tokens)."""
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self.recheck_soon)

    async def recheck(self) -> int:
        """Resolve every registered token again; revoke the sockets whose token no longer
        gives the same principal. The number revoked."""
        live = [s for s in self._sockets if s.token is not None and not s.revoked.is_set()]
        if not live:
            return 0
        tokens = sorted({s.token for s in live if s.token is not None})
        try:
            resolved = await self._resolve(tokens)
        except Exception:  # the database is down: keep the sockets, try again next period
            log.warning("could not re-check %d socket tokens", len(tokens), exc_info=True)
            return 0
        revoked = 0
        for sock in live:
            if sock.token not in resolved:
                continue
            if not _same(resolved[sock.token], sock.principal):
                sock.revoke(REVOKED_REASON)
                revoked += 1
        if revoked:
            self.revoked_total += revoked
            WS_REVOKED.inc(revoked)
            log.info("closing %d WebSockets whose token was revoked", revoked)
        return revoked

    def _ensure_running(self) -> None:
        if self._task is not None and not self._task.done():
            return
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self._task = self._loop.create_task(self._run(), name="socket-guard")

    async def _run(self) -> None:
        assert self._wake is not None
        wake = self._wake
        while any(s.token is not None for s in self._sockets):
            with contextlib.suppress(TimeoutError):  # (not wait_for: see HubReader.get)
                async with asyncio.timeout(self._period_s):
                    await wake.wait()
            wake.clear()
            try:
                await self.recheck()
            except Exception:  # never let the guard die: the next pass tries again
                log.exception("socket re-check failed")

    async def stop(self) -> None:
        task, self._task = self._task, None
        if task is not None and not task.done():
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task


_REFUSALS = {
    "anonymous": "too many anonymous live-stream sockets on this server (at most {cap})",
    "anonymous_per_client": "at most {cap} anonymous live-stream sockets per client address",
    "per_token": "at most {cap} sockets per token; close one first",
    "ingest_per_agent": "at most {cap} ingest sockets per agent; close one first",
}
