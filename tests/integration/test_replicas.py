"""Two replicas as real uvicorn processes on PostgreSQL, fanning out through Redis."""

from __future__ import annotations

import json
import time
from typing import Any

import httpx
import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from app.positioning.camera import CameraModel
from app.positioning.geometry import Pose
from tests.integration.conftest import ADMIN, ADMIN_HEADERS

CAMERA = {"width": 1600, "height": 1200, "fx": 1100.0, "fy": 1100.0, "cx": 799.5, "cy": 599.5}
LAMPS = [
    {"uid": f"{101 + i * 3 + j:04d}", "x": j * 0.62, "y": i * 0.62, "z": 2.04}
    for i in range(3)
    for j in range(3)
]


def _sightings(x: float) -> list[dict[str, Any]]:
    cam = CameraModel(**CAMERA)  # type: ignore[arg-type]
    world = np.array([[lp["x"], lp["y"], lp["z"]] for lp in LAMPS])
    uv, _ = cam.project(world, Pose.from_ypr(x, 0.6, 0.2))
    return [
        {"uid": lp["uid"], "u": float(p[0]), "v": float(p[1])}
        for lp, p in zip(LAMPS, uv, strict=True)
    ]


def _setup(base: str) -> tuple[int, dict[str, str]]:
    r = httpx.post(f"{base}/api/v1/lamps/import", json=LAMPS, headers=ADMIN_HEADERS)
    assert r.status_code == 200, r.text
    r = httpx.post(
        f"{base}/api/v1/agents",
        json={"name": "r1", "kind": "robot", "camera": CAMERA},
        headers=ADMIN_HEADERS,
    )
    assert r.status_code == 201, r.text
    return r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}


def _post(base: str, agent_id: int, headers: dict[str, str], x: float = 0.6) -> dict[str, Any]:
    r = httpx.post(
        f"{base}/api/v1/agents/{agent_id}/observations",
        json={"ts": time.time(), "lamps": _sightings(x)},
        headers=headers,
        timeout=10,
    )
    assert r.status_code == 200, r.text
    return r.json()  # type: ignore[no-any-return]


def _recv(
    ws: ClientConnection, timeout: float = 10.0, skip_heartbeats: bool = True
) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        msg = json.loads(ws.recv(timeout=max(0.01, deadline - time.monotonic())))
        if not (skip_heartbeats and msg["type"] == "heartbeat"):
            return msg  # type: ignore[no-any-return]


def test_observation_posted_to_a_reaches_a_dashboard_on_b(
    postgres_url: str, redis_url: str, start_replica: Any, prefix: str
) -> None:
    a = start_replica(postgres_url, redis_url, prefix, migrate=True)
    b = start_replica(postgres_url, redis_url, prefix)
    agent_id, headers = _setup(a.base)
    with connect(f"{b.ws}/ws/v1/positions?token={ADMIN}") as ws:
        assert _recv(ws)["type"] == "snapshot"
        for i in range(5):
            out = _post(a.base, agent_id, headers, 0.5 + 0.02 * i)
            msg = _recv(ws)
            while msg["type"] != "pose":
                msg = _recv(ws)
            assert msg["seq"] == out["seq"]
            assert msg["data"]["agent_id"] == agent_id
            assert abs(msg["data"]["fix"]["x"] - (0.5 + 0.02 * i)) < 0.01
    # B learnt the latest pose from the bus: its agent list and a fresh snapshot have it.
    with connect(f"{b.ws}/ws/v1/positions?token={ADMIN}") as ws:
        snap = _recv(ws)
        assert [p["agent_id"] for p in snap["data"]] == [agent_id]


def test_fan_out_recovers_after_a_redis_restart(
    postgres_url: str, own_redis: Any, start_replica: Any, prefix: str
) -> None:
    url, server = own_redis
    a = start_replica(postgres_url, url, prefix, migrate=True)
    b = start_replica(postgres_url, url, prefix)
    agent_id, headers = _setup(a.base)
    with connect(f"{b.ws}/ws/v1/positions?token={ADMIN}") as ws:
        _restart_redis_while_streaming(ws, server, a, agent_id, headers)
    with connect(f"{b.ws}/ws/v1/positions?token={ADMIN}") as fresh:
        assert _recv(fresh)["type"] == "snapshot"
        out = _post(a.base, agent_id, headers, 0.7)
        msg = _recv(fresh)
        assert msg["type"] == "pose" and msg["seq"] == out["seq"]
    assert httpx.get(f"{a.base}/readyz").status_code == 200


def _restart_redis_while_streaming(
    ws: ClientConnection, server: Any, a: Any, agent_id: int, headers: dict[str, str]
) -> None:
    assert _recv(ws)["type"] == "snapshot"
    out = _post(a.base, agent_id, headers)
    assert _recv(ws)["seq"] == out["seq"]

    server.stop()
    during = _post(a.base, agent_id, headers)  # the fix is still accepted and stored
    assert during["seq"] is None
    assert httpx.get(f"{a.base}/readyz").status_code == 503
    server.start()

    # Posts after the restart restart the numbering; B's clients are told to resync.
    told: dict[str, Any] | None = None
    deadline = time.monotonic() + 20
    while told is None and time.monotonic() < deadline:
        _post(a.base, agent_id, headers)
        try:
            msg = _recv(ws, timeout=1.0)
            if msg["type"] == "resync":
                told = msg
        except TimeoutError:
            continue
        except ConnectionClosed:
            break
    assert told is not None, "client was not told to resync"


def test_resume_on_another_replica_delivers_every_missed_seq_once(
    postgres_url: str, redis_url: str, start_replica: Any, prefix: str
) -> None:
    a = start_replica(postgres_url, redis_url, prefix, migrate=True)
    b = start_replica(postgres_url, redis_url, prefix)
    agent_id, headers = _setup(a.base)
    with connect(f"{b.ws}/ws/v1/positions?token={ADMIN}") as ws:
        last = _recv(ws)["seq"]
        out = _post(a.base, agent_id, headers)
        assert _recv(ws)["seq"] == out["seq"]
        last = out["seq"]
    missed = [_post(a.base, agent_id, headers, 0.5 + 0.01 * i)["seq"] for i in range(6)]
    time.sleep(0.5)  # let A's reader take them from the stream into its replay ring
    with connect(f"{a.ws}/ws/v1/positions?token={ADMIN}&since={last}") as ws:
        note = _recv(ws)
        assert note == {"type": "resumed", "seq": last, "replayed": 6}
        got = [_recv(ws)["seq"] for _ in range(6)]
        assert got == missed
        out = _post(b.base, agent_id, headers)
        assert _recv(ws)["seq"] == out["seq"] == missed[-1] + 1


def test_a_replica_started_later_numbers_like_the_others(
    postgres_url: str, redis_url: str, start_replica: Any, prefix: str
) -> None:
    a = start_replica(postgres_url, redis_url, prefix, migrate=True)
    agent_id, headers = _setup(a.base)
    last = [_post(a.base, agent_id, headers)["seq"] for _ in range(3)][-1]
    late = start_replica(postgres_url, redis_url, prefix)
    with connect(f"{late.ws}/ws/v1/positions?token={ADMIN}") as ws:
        snap = _recv(ws)["seq"]
        assert snap >= last  # status changes may have been numbered since
        out = _post(a.base, agent_id, headers)
        seqs = []
        while not seqs or seqs[-1] != out["seq"]:
            seqs.append(_recv(ws)["seq"])
        assert seqs == list(range(snap + 1, out["seq"] + 1))  # no gap after the snapshot


def test_a_lamp_added_on_a_is_pushed_on_an_agents_ingest_socket_on_b(
    postgres_url: str, redis_url: str, start_replica: Any, prefix: str
) -> None:
    """The registry changes on replica A; the agent's ingest socket is held by B: B, told by
    the bus, pushes lamps_changed on it, between the replies to the agent's observations."""
    a = start_replica(postgres_url, redis_url, prefix, migrate=True)
    b = start_replica(postgres_url, redis_url, prefix)
    agent_id, headers = _setup(a.base)
    token = headers["Authorization"].split()[1]
    with connect(f"{b.ws}/ws/v1/agents/{agent_id}?token={token}") as ws:
        ws.send(json.dumps({"id": 1, "ts": time.time(), "lamps": _sightings(0.6)}))
        ack = _recv(ws)
        assert ack["type"] == "ack" and ack["id"] == 1
        r = httpx.post(
            f"{a.base}/api/v1/lamps",
            json={"uid": "0999", "x": 9.0, "y": 9.0, "z": 2.04},
            headers=ADMIN_HEADERS,
        )
        assert r.status_code == 201, r.text
        msg = _recv(ws)
        assert msg["type"] == "lamps_changed" and msg["seq"] > ack["seq"], msg
        ws.send(json.dumps({"id": 2, "ts": time.time(), "lamps": _sightings(0.62)}))
        ack = _recv(ws)
        assert ack["type"] == "ack" and ack["id"] == 2 and ack["seq"] > msg["seq"]
