"""The fleet against the real application, in process (httpx.ASGITransport), for ~2 s."""

from __future__ import annotations

import asyncio

import httpx

from app.core.config import Settings
from app.main import create_app
from app.sim.fleet import run_fleet
from app.sim.scenarios import TESTBED, WAREHOUSE
from tests.conftest import ADMIN, ADMIN_HEADERS


async def test_fleet_runs_against_the_app(settings: Settings) -> None:
    app = create_app(settings)
    async with asyncio.timeout(30), app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        stats = await run_fleet(
            "http://vlp.test",
            ADMIN,
            robots=3,
            people=2,
            include_testbed=True,
            rate_hz=10.0,
            duration_s=2.0,
            include_pose=True,
            transport=transport,
        )
        async with httpx.AsyncClient(transport=transport, base_url="http://vlp.test") as c:
            floors = {
                f["name"]: f for f in (await c.get("/api/v1/floors", headers=ADMIN_HEADERS)).json()
            }
            agents = (await c.get("/api/v1/agents", headers=ADMIN_HEADERS)).json()
    assert floors[TESTBED]["lamp_count"] == 9 and floors[WAREHOUSE]["lamp_count"] == 48
    assert stats.errors == 0, stats.summary()
    assert stats.posted >= 5 * 15  # ~10 Hz x 2 s x 5 agents, allowing for a slow CI box
    robots = [a for a in stats.per_agent.values() if a.kind == "robot"]
    phones = [a for a in stats.per_agent.values() if a.kind == "phone"]
    assert all(a.accepted >= 0.9 * a.posted for a in robots), stats.summary()
    assert all(a.accepted >= 0.5 * a.posted for a in phones), stats.summary()
    # the server's poses agree with the simulation's truth
    for a in robots:
        assert a.mean_error_m is not None and a.mean_error_m < 0.05, a.as_dict()
    for a in phones:
        assert a.mean_error_m is not None and a.mean_error_m < 0.15, a.as_dict()
    # the true pose, sent as the agent's claim, is judged consistent
    assert sum(a.inconsistent for a in stats.per_agent.values()) <= 0.05 * stats.accepted
    assert {a["name"] for a in agents} == set(stats.per_agent)
    assert all(a["last_pose"] is not None for a in agents)
