"""Caps on open WebSockets: anonymous live-stream sockets in all and per
client address, sockets per token, ingest sockets per agent. The socket over a cap is refused
at once with 1013 and a reason, before it is subscribed to anything; closing one frees its
place. Plus the socket guard on its own (re-checks, a database that is down)."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient
from starlette.testclient import WebSocketTestSession
from starlette.websockets import WebSocketDisconnect

from app.core.config import Settings
from app.services.auth import Principal
from tests.conftest import ADMIN, create_agent, make_client, viewer_headers


def _client(settings: Settings, **overrides: object) -> TestClient:
    return make_client(settings.model_copy(update=overrides))


def _open(client: TestClient, url: str, stack: contextlib.ExitStack) -> WebSocketTestSession:
    """An accepted socket that got its first message (a snapshot), kept open by ``stack``."""
    ws = stack.enter_context(client.websocket_connect(url))
    assert ws.receive_json()["type"] == "snapshot"
    return ws


def _refused(client: TestClient, url: str) -> tuple[int, str]:
    with pytest.raises(WebSocketDisconnect) as exc, client.websocket_connect(url) as ws:
        ws.receive_json()
    return exc.value.code, exc.value.reason


@pytest.fixture
def public(settings: Settings) -> Iterator[TestClient]:
    with _client(settings, public_dashboard=True) as c:
        yield c


def test_the_anonymous_socket_over_the_per_address_default_is_refused_1013(
    public: TestClient, settings: Settings
) -> None:
    n = settings.ws_max_anonymous_per_client
    assert 3 <= n <= 16  # a dashboard may open a few tabs; a flood may not
    with contextlib.ExitStack() as stack:
        for _ in range(n):
            _open(public, "/ws/v1/positions", stack)
        code, reason = _refused(public, "/ws/v1/positions")
        assert code == 1013 and "per client address" in reason
        # A token is not anonymous: an admin still gets in.
        _open(public, f"/ws/v1/positions?token={ADMIN}", stack)
    # Closed sockets free their places.
    with contextlib.ExitStack() as stack:
        _open(public, "/ws/v1/positions", stack)


def test_anonymous_sockets_are_capped_per_replica(settings: Settings) -> None:
    with (
        _client(
            settings, public_dashboard=True, ws_max_anonymous=3, ws_max_anonymous_per_client=0
        ) as c,
        contextlib.ExitStack() as stack,
    ):
        for _ in range(3):
            _open(c, "/ws/v1/positions", stack)
        code, reason = _refused(c, "/ws/v1/positions")
        assert code == 1013 and "anonymous" in reason
        assert c.get("/metrics").text.count('vlp_ws_refused_total{cap="anonymous"}') == 1


def test_sockets_per_token_are_capped_the_bootstrap_admin_is_not(settings: Settings) -> None:
    with _client(settings, ws_max_per_token=2) as c, contextlib.ExitStack() as stack:
        first = viewer_headers(c)["Authorization"].split()[1]
        second = viewer_headers(c)["Authorization"].split()[1]
        for _ in range(2):
            _open(c, f"/ws/v1/positions?token={first}", stack)
        code, reason = _refused(c, f"/ws/v1/positions?token={first}")
        assert code == 1013 and "per token" in reason
        _open(c, f"/ws/v1/positions?token={second}", stack)  # another token: its own cap
        for _ in range(4):
            _open(c, f"/ws/v1/positions?token={ADMIN}", stack)


def test_ingest_sockets_per_agent_are_capped(settings: Settings) -> None:
    with _client(settings) as c, contextlib.ExitStack() as stack:
        agent_id, headers = create_agent(c)
        token = headers["Authorization"].split()[1]
        url = f"/ws/v1/agents/{agent_id}?token={token}"
        cap = settings.ws_max_ingest_per_agent
        assert cap == 2
        for _ in range(cap):
            stack.enter_context(c.websocket_connect(url))
        with pytest.raises(WebSocketDisconnect) as exc, c.websocket_connect(url) as ws:
            ws.send_text("{nope")  # an open socket answers it (a 422), a refused one is closed
            ws.receive_json()
        assert exc.value.code == 1013 and "per agent" in exc.value.reason
        other_id, other = create_agent(c, "other")
        other_token = other["Authorization"].split()[1]
        stack.enter_context(c.websocket_connect(f"/ws/v1/agents/{other_id}?token={other_token}"))


# ------------------------------------------------------------------------------ the guard


def _viewer(token_id: int) -> Principal:
    return Principal(role="viewer", token_id=token_id)


async def test_a_recheck_revokes_only_sockets_whose_token_stopped_resolving() -> None:
    from app.live.guard import GuardedSocket, SocketCaps, SocketGuard

    valid = {"a": _viewer(1), "b": _viewer(2)}

    async def resolve(tokens: list[str]) -> dict[str, Principal | None]:
        return {t: valid.get(t) for t in tokens}

    guard = SocketGuard(resolve, SocketCaps(), period_s=60)
    a = guard.admit("positions", _viewer(1), "a", "h")
    b = guard.admit("positions", _viewer(2), "b", "h")
    anon = guard.admit("positions", None, None, "h")
    assert isinstance(a, GuardedSocket) and isinstance(b, GuardedSocket)
    assert isinstance(anon, GuardedSocket)
    woken: list[str] = []
    a.on_revoke = lambda: woken.append("a")
    del valid["a"]
    guard.recheck_soon()  # what a tokens_changed broadcast does
    await asyncio.wait_for(a.revoked.wait(), 2)
    assert a.reason == "token revoked" and woken == ["a"]
    assert not b.revoked.is_set() and not anon.revoked.is_set()
    # A token that resolves to another principal (a reused secret) is not the same socket.
    valid["b"] = Principal(role="admin", token_id=2)
    assert await guard.recheck() == 1 and b.revoked.is_set()
    for s in (a, b, anon):
        guard.release(s)
    assert len(guard) == 0
    await guard.stop()


async def test_the_periodic_recheck_needs_no_broadcast_and_a_database_error_closes_nothing() -> (
    None
):
    from app.live.guard import GuardedSocket, SocketCaps, SocketGuard

    state = {"fail": True, "valid": True}

    async def resolve(tokens: list[str]) -> dict[str, Principal | None]:
        if state["fail"]:
            raise ConnectionError("database down")
        return {t: _viewer(1) if state["valid"] else None for t in tokens}

    guard = SocketGuard(resolve, SocketCaps(), period_s=0.05)
    sock = guard.admit("ingest", Principal(role="agent", agent_id=1, token_id=1), "t", "h")
    assert isinstance(sock, GuardedSocket)
    sock.principal = _viewer(1)  # what resolve answers when it works
    await asyncio.sleep(0.2)
    assert not sock.revoked.is_set()  # fail open on a database error
    state.update(fail=False, valid=False)
    await asyncio.wait_for(sock.revoked.wait(), 2)
    guard.release(sock)
    await asyncio.sleep(0.1)
    assert guard._task is None or guard._task.done()  # the loop ends with the last socket


async def test_notices_reach_the_open_sockets_of_one_kind_the_latest_once() -> None:
    """``notify("ingest", key, text)``: every open ingest socket queues it, woken once; a
    second one of the same key before the handler took the first replaces it (the latest
    is told once); live-stream sockets, revoked and closed sockets get nothing."""
    from app.live.guard import GuardedSocket, SocketCaps, SocketGuard

    async def resolve(tokens: list[str]) -> dict[str, Principal | None]:
        return {}

    guard = SocketGuard(resolve, SocketCaps(), period_s=60)
    robot = Principal(role="agent", agent_id=1, token_id=1)
    a = guard.admit("ingest", robot, None, "h")
    b = guard.admit("ingest", Principal(role="agent", agent_id=2, token_id=2), None, "h")
    live = guard.admit("positions", _viewer(3), None, "h")
    gone = guard.admit("ingest", robot, None, "h")
    assert isinstance(a, GuardedSocket) and isinstance(b, GuardedSocket)
    assert isinstance(live, GuardedSocket) and isinstance(gone, GuardedSocket)
    guard.release(gone)
    woken: list[str] = []
    a.on_notice = lambda: woken.append("a")
    b.revoke("token revoked")
    assert guard.notify("ingest", "lamps_changed", '{"type":"lamps_changed","seq":7}') == 2
    assert guard.notify("ingest", "lamps_changed", '{"type":"lamps_changed","seq":8}') == 2
    assert a.take_notices() == ['{"type":"lamps_changed","seq":8}'] and woken == ["a"]
    assert a.take_notices() == [] and not b.notices and not live.notices and not gone.notices
    guard.notify("ingest", "lamps_changed", '{"type":"lamps_changed","seq":9}')
    assert woken == ["a", "a"] and a.take_notices() == ['{"type":"lamps_changed","seq":9}']
    await guard.stop()
