"""The demo's rendezvous: every so often a warehouse robot is sent to a walking worker, so the
dashboard always has a live task with its goal, distance and ETA."""

from __future__ import annotations

import asyncio
import logging

import httpx

log = logging.getLogger(__name__)
API = "/api/v1"


async def run_demo_tasks(
    base_url: str,
    admin_token: str,
    stop: asyncio.Event,
    *,
    floor: str = "warehouse",
    every_s: float = 5.0,
) -> None:
    """Keep one task active: robot -> person on ``floor``; never raises."""
    admin = {"Authorization": f"Bearer {admin_token}"}
    async with httpx.AsyncClient(base_url=base_url, timeout=10.0) as client:
        turn = 0
        while not stop.is_set():
            try:
                await _ensure_task(client, admin, floor, turn)
                turn += 1
            except httpx.HTTPError as exc:
                log.debug("demo task: %s", exc)
            try:
                await asyncio.wait_for(stop.wait(), every_s)
            except TimeoutError:
                pass


async def _ensure_task(
    client: httpx.AsyncClient, admin: dict[str, str], floor: str, turn: int
) -> None:
    active = (await client.get(f"{API}/tasks", params={"status": "active"}, headers=admin)).json()
    if active:
        return
    agents = [
        a
        for a in (await client.get(f"{API}/agents", headers=admin)).json()
        if a.get("floor") == floor and a.get("last_pose")
    ]
    robots = [a for a in agents if a["kind"] == "robot"]
    people = [a for a in agents if a["kind"] == "phone"]
    if not robots or not people:
        return
    robot, person = robots[turn % len(robots)], people[turn % len(people)]
    r = await client.post(
        f"{API}/tasks",
        headers=admin,
        json={"robot": robot["id"], "target_agent": person["id"], "arrive_tolerance_m": 1.5},
    )
    if r.status_code == 201:
        log.info("demo: %s sent to %s", robot["name"], person["name"])
