"""The fleet against a fake server (httpx.MockTransport): schedule, counting, resilience."""

from __future__ import annotations

import asyncio
import json
import math
from collections import Counter
from typing import Any

import httpx
import pytest

from app.sim.fleet import FleetSetupError, PostRecord, run_fleet
from app.sim.scenarios import all_lamps

ADMIN = "mock-admin"


class FakeServer:
    """Just enough of the contract for the fleet; failure injection knobs."""

    def __init__(self, *, fail_first_posts: int = 0, flaky_every: int = 0) -> None:
        self.lamps: dict[str, dict[str, Any]] = {}
        self.agents: dict[int, dict[str, Any]] = {}
        self.tokens: dict[str, int] = {}
        self.calls: Counter[str] = Counter()
        self.posts_per_agent: Counter[int] = Counter()
        self.obs_ts: dict[int, list[float]] = {}
        self.fail_first_posts = fail_first_posts
        self.flaky_every = flaky_every
        self.seen_posts = 0
        self.import_bodies: list[list[dict[str, Any]]] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        path = request.url.path
        auth = request.headers.get("authorization", "")
        key = f"{request.method} {path.split('/')[3] if path.count('/') > 2 else path}"
        self.calls[key] += 1
        if path.endswith("/observations"):
            return self.observation(request, auth)
        if auth != f"Bearer {ADMIN}":
            return httpx.Response(401, json={"detail": "bad token"})
        if request.method == "GET" and path == "/api/v1/lamps":
            floor = request.url.params.get("floor")
            return httpx.Response(200, json=[v for v in self.lamps.values() if v["floor"] == floor])
        if request.method == "POST" and path == "/api/v1/lamps/import":
            body = json.loads(request.content)
            self.import_bodies.append(body)
            created = sum(b["uid"] not in self.lamps for b in body)
            self.lamps.update({b["uid"]: b for b in body})
            return httpx.Response(
                200, json={"created": created, "updated": len(body) - created, "total": 0}
            )
        if request.method == "GET" and path == "/api/v1/agents":
            return httpx.Response(200, json=[{"id": i, **a} for i, a in self.agents.items()])
        if request.method == "DELETE" and path.startswith("/api/v1/agents/"):
            self.agents.pop(int(path.rsplit("/", 1)[1]), None)
            return httpx.Response(204)
        if request.method == "POST" and path == "/api/v1/agents":
            body = json.loads(request.content)
            assert {"name", "kind", "camera", "height_m", "floor"} <= set(body)
            aid = len(self.tokens) + 1
            self.agents[aid] = body
            self.tokens[f"tok{aid}"] = aid
            return httpx.Response(201, json={"id": aid, "token": f"tok{aid}", "agent": body})
        return httpx.Response(404, json={"detail": "nope"})

    def observation(self, request: httpx.Request, auth: str) -> httpx.Response:
        aid = int(request.url.path.split("/")[4])
        if self.tokens.get(auth.removeprefix("Bearer ")) != aid or aid not in self.agents:
            return httpx.Response(403, json={"detail": "wrong agent"})
        self.seen_posts += 1
        if self.seen_posts <= self.fail_first_posts:
            raise httpx.ConnectError("connection refused", request=request)
        if self.flaky_every and self.seen_posts % self.flaky_every == 0:
            return httpx.Response(503, json={"detail": "busy"})
        body = json.loads(request.content)
        self.posts_per_agent[aid] += 1
        self.obs_ts.setdefault(aid, []).append(body["ts"])
        assert isinstance(body["ts"], float)
        assert len(body["gravity_cam"]) == 3
        if len(body["lamps"]) < 3:
            return httpx.Response(
                422, json={"detail": {"reason": "too_few_lamps", "message": "need 3"}}
            )
        truth = body.get("pose") or {"x": 1.0, "y": 1.0, "z": 0.3}
        return httpx.Response(
            200,
            json={
                "pose": {**truth, "yaw_deg": 0, "roll_deg": 0, "pitch_deg": 0},
                "accuracy_m": 0.05,
                "method": "pnp",
                "lamps_used": len(body["lamps"]),
                "residual_px": 0.5,
                "unknown_uids": [],
                "seq": self.seen_posts,
            },
        )


async def test_fleet_posts_on_schedule_and_counts() -> None:
    server = FakeServer()
    records: list[PostRecord] = []
    stats = await run_fleet(
        "http://sim.test",
        ADMIN,
        robots=3,
        people=2,
        rate_hz=20.0,
        duration_s=1.5,
        transport=httpx.MockTransport(server),
        on_post=records.append,
        include_pose=True,
    )
    assert len(stats.per_agent) == 5 and len(server.agents) == 5
    assert set(server.lamps) == {lamp["uid"] for lamp in all_lamps()}
    assert stats.posted == stats.accepted + stats.rejected + stats.errors
    assert stats.errors == 0
    assert stats.posted == len(records) == sum(server.posts_per_agent.values())
    # fixed schedule: ~20 Hz per agent, no drift or bunching
    for aid, ts in server.obs_ts.items():
        assert 26 <= len(ts) <= 32, (aid, len(ts))
        gaps = [b - a for a, b in zip(ts, ts[1:], strict=False)]
        assert sum(gaps) / len(gaps) == pytest.approx(0.05, abs=0.01)
    robots = [a for a in stats.per_agent.values() if a.kind == "robot"]
    assert all(a.rejected == 0 and a.accepted > 0 for a in robots)
    assert all(a.mean_error_m is not None and a.mean_error_m < 0.01 for a in robots)
    # phones sometimes see fewer than 3 lamps in this fake: counted, not fatal
    assert set(stats.reject_reasons) <= {"too_few_lamps"}
    assert "posted" in stats.summary()


async def test_second_run_reuses_lamps_and_replaces_agents() -> None:
    server = FakeServer()
    mock = httpx.MockTransport(server)
    await run_fleet(
        "http://sim.test",
        ADMIN,
        robots=2,
        people=1,
        include_testbed=False,
        rate_hz=10,
        duration_s=0.2,
        transport=mock,
    )
    await run_fleet(
        "http://sim.test",
        ADMIN,
        robots=2,
        people=1,
        include_testbed=False,
        rate_hz=10,
        duration_s=0.2,
        transport=mock,
    )
    assert len(server.import_bodies) == 1  # second run: nothing missing
    assert len(server.agents) == 3  # old ones replaced


async def test_connection_errors_and_5xx_back_off_without_crashing() -> None:
    server = FakeServer(fail_first_posts=4, flaky_every=7)
    stats = await run_fleet(
        "http://sim.test",
        ADMIN,
        robots=2,
        people=0,
        include_testbed=False,
        rate_hz=20.0,
        duration_s=2.0,
        transport=httpx.MockTransport(server),
    )
    assert stats.error_kinds["ConnectError"] == 4
    assert stats.error_kinds["http_503"] >= 1
    assert stats.accepted > 5  # recovered
    assert stats.posted == stats.accepted + stats.rejected + stats.errors


async def test_deleted_agent_is_registered_again() -> None:
    server = FakeServer()

    async def delete_later() -> None:
        await asyncio.sleep(0.3)
        server.agents.pop(1)

    task = asyncio.create_task(delete_later())
    stats = await run_fleet(
        "http://sim.test",
        ADMIN,
        robots=1,
        people=0,
        include_testbed=False,
        rate_hz=20.0,
        duration_s=1.0,
        transport=httpx.MockTransport(server),
    )
    await task
    agent = next(iter(stats.per_agent.values()))
    assert agent.reregistered == 1 and agent.agent_id == 2
    assert server.posts_per_agent[2] > 0


async def test_stop_event_and_unlimited_rate() -> None:
    server = FakeServer()
    stop = asyncio.Event()
    asyncio.get_running_loop().call_later(0.5, stop.set)
    stats = await run_fleet(
        "http://sim.test",
        ADMIN,
        robots=1,
        people=1,
        include_testbed=False,
        rate_hz=math.inf,
        stop_event=stop,
        transport=httpx.MockTransport(server),
    )
    assert stats.posted > 20  # well above 10 Hz x 0.5 s x 2, even on a busy machine
    # It stops soon after the event (a loaded CI machine adds scheduling delay).
    assert 0.4 <= stats.duration_s <= 3.0


async def test_bad_admin_token_is_a_setup_error() -> None:
    with pytest.raises(FleetSetupError):
        await run_fleet(
            "http://sim.test",
            "wrong",
            robots=1,
            people=0,
            duration_s=0.1,
            transport=httpx.MockTransport(FakeServer()),
        )


async def test_unreachable_server_gives_up_after_setup_timeout() -> None:
    def refuse(request: httpx.Request) -> httpx.Response:
        raise httpx.ConnectError("refused", request=request)

    with pytest.raises(FleetSetupError):
        await run_fleet(
            "http://sim.test",
            ADMIN,
            robots=1,
            people=0,
            duration_s=0.1,
            setup_timeout_s=0.5,
            transport=httpx.MockTransport(refuse),
        )
