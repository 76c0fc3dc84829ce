"""Cooperative rules over the live fused poses: robot-person proximity (per zone, with
hysteresis), rendezvous tasks (a robot sent to a person's live position), track statuses.

Statuses are judged by the replica that holds the agent's track. Proximity and tasks run on one
replica at a time (a lease on the bus), from the fused poses that every replica receives.

The coordinator is given what it reads and writes (built in ``app.main``'s lifespan): the
settings, the database, the bus, this replica's tracks and the latest pose message of each agent
(kept current by every replica from the bus).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from datetime import UTC, datetime
from typing import Any

from anyio import to_thread
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.core.config import Settings
from app.db.models import EventRecord, Task, Zone
from app.live.bus import Bus
from app.positioning.coop.proximity import AgentSnapshot, ProximityMonitor
from app.positioning.coop.proximity import Zone as ZoneShape
from app.positioning.coop.rendezvous import RendezvousTask
from app.services.tracking import TrackBook

log = logging.getLogger(__name__)
LEASE = "coordinator"


class Coordinator:
    def __init__(
        self,
        settings: Settings,
        session_factory: sessionmaker[Session],
        bus: Bus,
        tracks: TrackBook,
        latest: dict[int, dict[str, Any]],
    ) -> None:
        self.settings = settings
        self.session_factory = session_factory
        self.bus = bus
        self.tracks = tracks
        #: The latest pose message of each agent (``PoseMessage.stream_data``), by agent id.
        self.latest = latest
        self.monitor = self._monitor([])
        self.tasks: dict[int, RendezvousTask] = {}
        self._task_sent: dict[int, float] = {}
        self._zones_dirty = True
        self._tasks_dirty = True
        self._loop: asyncio.Task[None] | None = None
        self.leader = False

    def _monitor(self, zones: list[ZoneShape]) -> ProximityMonitor:
        s = self.settings
        return ProximityMonitor(s.safety_distance_m, s.clear_distance_m, zones)

    def zones_changed(self) -> None:
        self._zones_dirty = True

    def tasks_changed(self) -> None:
        self._tasks_dirty = True

    def start(self) -> None:
        self._loop = asyncio.create_task(self._run(), name="coordinator")

    async def stop(self) -> None:
        if self._loop is not None:
            self._loop.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._loop

    async def _run(self) -> None:
        period = self.settings.coop_period_s
        while True:
            await asyncio.sleep(period)
            try:
                await self.tick(time.time())
            except Exception:  # keep the loop alive; the next tick retries
                log.exception("coordinator tick failed")

    async def tick(self, now: float) -> None:
        for agent_id, status in self.tracks.changed_statuses(now):
            await self.bus.publish("status", {"agent_id": agent_id, "status": status, "ts": now})
        self.leader = await self.bus.try_lead(LEASE, 3 * self.settings.coop_period_s + 1.0)
        if not self.leader:
            return
        if self._zones_dirty or self._tasks_dirty:
            await to_thread.run_sync(self._reload)
        snapshots = self._snapshots(now)
        for event in self.monitor.update(list(snapshots.values()), now):
            await self._emit(
                "proximity",
                {
                    "type": event.type,
                    "robot_id": event.robot_id,
                    "person_id": event.person_id,
                    "distance_m": event.distance_m,
                    "closing_speed_mps": event.closing_speed_mps,
                    "zone": event.zone,
                    "threshold_m": event.threshold_m,
                    "reason": event.reason,
                    "ts": event.ts,
                    "robot": self._name(event.robot_id),
                    "person": self._name(event.person_id),
                },
            )
        await self._update_tasks(snapshots, now)

    def _snapshots(self, now: float) -> dict[int, AgentSnapshot]:
        out = {}
        for agent_id, pose in list(self.latest.items()):
            if pose.get("status") == "offline":
                continue
            out[agent_id] = AgentSnapshot.make(
                agent_id,
                pose["kind"],
                pose.get("floor"),
                (pose["x"], pose["y"]),
                tuple(pose.get("velocity") or (0.0, 0.0)),
                float(pose.get("accuracy_m") or 0.0),
            )
        return out

    def _reload(self) -> None:
        with self.session_factory() as session:
            if self._zones_dirty:
                zones = [
                    ZoneShape(
                        z.name, z.polygon, z.safety_distance_m, floor=z.floor, radius_m=z.radius_m
                    )
                    for z in session.scalars(select(Zone))
                ]
                self.monitor.zones = zones
                self._zones_dirty = False
            if self._tasks_dirty:
                active = {
                    t.id: t for t in session.scalars(select(Task).where(Task.status == "active"))
                }
                for task_id in list(self.tasks):
                    if task_id not in active:
                        self.tasks.pop(task_id)
                for task_id, row in active.items():
                    self.tasks.setdefault(
                        task_id,
                        RendezvousTask(
                            row.robot_id, row.target_id, arrive_tolerance_m=row.arrive_tolerance_m
                        ),
                    )
                self._tasks_dirty = False

    async def _update_tasks(self, snapshots: dict[int, AgentSnapshot], now: float) -> None:
        for task_id, task in list(self.tasks.items()):
            robot = snapshots.get(task.robot_id)
            if robot is None:
                continue
            status = task.update(robot, snapshots.get(task.target_id), now)
            data = {
                "task_id": task_id,
                "robot_id": task.robot_id,
                "target_id": task.target_id,
                "arrive_tolerance_m": task.arrive_tolerance_m,
                "goal": {
                    "x": float(status.goal[0]),
                    "y": float(status.goal[1]),
                    "floor": robot.floor,
                },
                "distance_m": status.distance_m,
                "eta_s": status.eta_s,
                "state": status.state,
                "reason": status.reason,
                "ts": now,
            }
            finished = status.state != "active"
            if status.changed or finished or now - self._task_sent.get(task_id, 0.0) >= 1.0:
                self._task_sent[task_id] = now
                await self.bus.publish("task", data)
            if finished:
                self.tasks.pop(task_id)
                await to_thread.run_sync(self._finish_task, task_id, data)
                await self._emit("task", data | {"type": f"task_{status.state}"})

    def _finish_task(self, task_id: int, data: dict[str, Any]) -> None:
        with self.session_factory() as session:
            row = session.get(Task, task_id)
            if row is not None and row.status == "active":
                row.status, row.finished_at, row.last = data["state"], datetime.now(UTC), data
                session.commit()

    async def _emit(self, kind: str, data: dict[str, Any]) -> None:
        """An event goes to the events table, then to the stream with its id (so clients can
        de-duplicate and catch up with ``GET /events?after_id=``)."""
        event_id = await to_thread.run_sync(self._store_event, kind, data)
        await self.bus.publish("event", data | {"kind": kind, "id": event_id})

    def _store_event(self, kind: str, data: dict[str, Any]) -> int:
        with self.session_factory() as session:
            row = EventRecord(kind=kind, data=data)
            session.add(row)
            session.commit()
            return int(row.id)

    def _name(self, agent_id: Any) -> str | None:
        pose = self.latest.get(agent_id)
        return pose.get("name") if pose else None
