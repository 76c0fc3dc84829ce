"""WebSocket ingest of observations: same payloads, acked in order with the live seq."""

from __future__ import annotations

import time

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from app.positioning.geometry import Pose
from tests.api.test_observations import LAMPS, sightings
from tests.conftest import ADMIN, create_agent, create_lamps


def test_observations_over_websocket_are_acked_and_streamed(client: TestClient) -> None:
    create_lamps(client, LAMPS)
    agent_id, headers = create_agent(client)
    token = headers["Authorization"].split()[1]
    lamps = sightings(Pose.from_ypr(0.6, 0.6, 0.2))
    with client.websocket_connect(f"/ws/v1/positions?token={ADMIN}") as live, \
            client.websocket_connect(f"/ws/v1/agents/{agent_id}?token={token}") as ingest:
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
        with pytest.raises(WebSocketDisconnect) as exc, \
                client.websocket_connect(f"/ws/v1/agents/{a_id}{query}") as ws:
            ws.receive_json()
        assert exc.value.code == 1008
