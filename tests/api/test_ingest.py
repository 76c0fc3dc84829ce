"""WebSocket ingest of observations: same payloads, acked in order with the live seq."""

from __future__ import annotations

import asyncio
import time

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from app.core.config import Settings
from app.pipeline import observations
from app.positioning.geometry import Pose
from tests.api.test_observations import LAMPS, sightings
from tests.conftest import ADMIN, ADMIN_HEADERS, create_agent, create_lamps, lamp, make_client


def test_observations_over_websocket_are_acked_and_streamed(client: TestClient) -> None:
    create_lamps(client, LAMPS)
    agent_id, headers = create_agent(client)
    token = headers["Authorization"].split()[1]
    lamps = sightings(Pose.from_ypr(0.6, 0.6, 0.2))
    with (
        client.websocket_connect(f"/ws/v1/positions?token={ADMIN}") as live,
        client.websocket_connect(f"/ws/v1/agents/{agent_id}?token={token}") as ingest,
    ):
        live.receive_json()
        for i in range(3):
            ingest.send_json({"id": i, "ts": time.time(), "lamps": lamps})
            ack = ingest.receive_json()
            assert ack["type"] == "ack" and ack["id"] == i
            assert ack["result"]["method"] == "pnp"
            assert live.receive_json()["seq"] == ack["seq"]
        ingest.send_json({"id": "bad", "ts": time.time(), "lamps": []})
        err = ingest.receive_json()
        assert err["type"] == "error" and err["status"] == 422 and err["id"] == "bad"
        ingest.send_text("{nope")
        assert ingest.receive_json()["status"] == 422
        ingest.send_json({"ts": "never", "lamps": []})
        assert ingest.receive_json()["status"] == 422


def test_ingest_needs_the_agents_own_token(client: TestClient) -> None:
    a_id, _ = create_agent(client, "a")
    _, b_headers = create_agent(client, "b")
    b_token = b_headers["Authorization"].split()[1]
    for query in ("", "?token=bad", f"?token={b_token}", f"?token={ADMIN}"):
        with (
            pytest.raises(WebSocketDisconnect) as exc,
            client.websocket_connect(f"/ws/v1/agents/{a_id}{query}") as ws,
        ):
            ws.receive_json()
        assert exc.value.code == 1008


def _ingest_client(settings: Settings, **overrides: object) -> TestClient:
    return make_client(settings.model_copy(update=overrides))


def test_a_server_that_is_behind_skips_stale_messages_and_solves_the_newest(
    settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = observations.process_observations

    async def slow(*args: object, **kwargs: object) -> object:
        await asyncio.sleep(0.15)  # the server is behind: each solve takes 150 ms
        return await real(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(observations, "process_observations", slow)
    with _ingest_client(settings, ingest_stale_ms=50.0) as client:
        create_lamps(client, LAMPS)
        agent_id, headers = create_agent(client)
        token = headers["Authorization"].split()[1]
        lamps = sightings(Pose.from_ypr(0.6, 0.6, 0.2))
        with client.websocket_connect(f"/ws/v1/agents/{agent_id}?token={token}") as ws:
            for i in range(5):
                ws.send_json({"id": i, "ts": time.time() + i * 0.1, "lamps": lamps})
            replies = [ws.receive_json() for _ in range(5)]
    assert [r["id"] for r in replies] == [0, 1, 2, 3, 4]  # in order, one reply each
    assert replies[0]["type"] == "ack" and replies[-1]["type"] == "ack"
    skipped = [r for r in replies if r["type"] == "skipped"]
    # 3 when the first solve starts before the rest arrive; 2 if the second came with it.
    assert len(skipped) >= 2
    assert all(r["reason"] == "superseded" and r["waited_ms"] >= 50.0 for r in skipped)


def test_a_burst_is_solved_in_full_when_the_server_keeps_up(client: TestClient) -> None:
    create_lamps(client, LAMPS)
    agent_id, headers = create_agent(client)
    token = headers["Authorization"].split()[1]
    lamps = sightings(Pose.from_ypr(0.6, 0.6, 0.2))
    t0 = time.time()
    with client.websocket_connect(f"/ws/v1/agents/{agent_id}?token={token}") as ws:
        for i in range(8):  # e.g. buffered during a radio gap, sent at once
            ws.send_json({"id": i, "ts": t0 + i * 0.1, "lamps": lamps})
        replies = [ws.receive_json() for _ in range(8)]
        ws.send_bytes(b'{"id": "bin", "ts": 1, "lamps": []}')  # JSON in a binary frame
        assert ws.receive_json()["id"] == "bin"
        ws.send_bytes(b"\xff\xfe")
        assert ws.receive_json()["status"] == 422
    assert [(r["type"], r["id"]) for r in replies] == [("ack", i) for i in range(8)]


def test_a_registry_change_is_pushed_on_every_ingest_socket(client: TestClient) -> None:
    """A lamp added, moved or deleted through the API, a lamps_changed the bus delivers from
    another replica, or a gap in the bus's seq (one may have been lost): every open ingest
    socket gets ``{"type": "lamps_changed", "seq"}``, which answers no observation (the
    replies stay one per message, in order)."""
    create_lamps(client, LAMPS)
    a_id, a_headers = create_agent(client, "a")
    b_id, b_headers = create_agent(client, "b")
    a_token, b_token = a_headers["Authorization"].split()[1], b_headers["Authorization"].split()[1]
    state = client.app.state.vlp  # type: ignore[attr-defined]
    lamps = sightings(Pose.from_ypr(0.6, 0.6, 0.2))
    with (
        client.websocket_connect(f"/ws/v1/agents/{a_id}?token={a_token}") as a,
        client.websocket_connect(f"/ws/v1/agents/{b_id}?token={b_token}") as b,
    ):
        a.send_json({"id": 1, "ts": time.time(), "lamps": lamps})
        assert a.receive_json()["type"] == "ack"
        seq0 = state.hub.seq
        r = client.post("/api/v1/lamps", json=lamp("0999", 9.0, 9.0), headers=ADMIN_HEADERS)
        assert r.status_code == 201, r.text
        for ws in (a, b):
            assert ws.receive_json() == {"type": "lamps_changed", "seq": seq0 + 1}
        r = client.patch("/api/v1/lamps/0999", json={"x": 8.0}, headers=ADMIN_HEADERS)
        assert r.status_code == 200, r.text
        assert a.receive_json() == {"type": "lamps_changed", "seq": seq0 + 2}
        assert b.receive_json()["type"] == "lamps_changed"
        # the next observation is answered as usual, after the notices
        a.send_json({"id": 2, "ts": time.time(), "lamps": lamps})
        ack = a.receive_json()
        assert ack["type"] == "ack" and ack["id"] == 2
        # another replica's change, as the bus hands it to this one
        loop = state.loop
        message = {"type": "lamps_changed", "seq": state.hub.seq + 1}
        loop.call_soon_threadsafe(state.apply_message, message)
        assert a.receive_json() == message and b.receive_json() == message
        # messages were lost (the bus restarted): agents are told to check their registry
        jump = {"type": "zones_changed", "seq": state.hub.seq + 50}
        loop.call_soon_threadsafe(state.apply_message, jump)
        assert a.receive_json() == {"type": "lamps_changed", "seq": jump["seq"]}
        assert b.receive_json() == {"type": "lamps_changed", "seq": jump["seq"]}
        r = client.delete("/api/v1/lamps/0999", headers=ADMIN_HEADERS)
        assert r.status_code == 204, r.text
        assert a.receive_json()["type"] == "lamps_changed"
        assert b.receive_json()["type"] == "lamps_changed"
