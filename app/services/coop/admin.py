"""Zones and rendezvous tasks: create, list, cancel; events: read."""

from __future__ import annotations

from datetime import UTC, datetime

from sqlalchemy import or_, select
from sqlalchemy.orm import Session

from app.db.models import EventRecord, Task, Zone
from app.positioning.coop.proximity import Zone as ZoneShape
from app.schemas.coop import TaskCreate, ZoneCreate
from app.services.agents import get_agent
from app.services.errors import Conflict, Invalid, NotFound


def create_zone(session: Session, data: ZoneCreate) -> Zone:
    try:
        ZoneShape(data.name, data.polygon, data.safety_distance_m, radius_m=data.radius_m)  # type: ignore[arg-type]
    except ValueError as exc:
        raise Invalid(str(exc)) from exc
    if session.scalar(select(Zone.id).where(Zone.name == data.name)) is not None:
        raise Conflict(f"a zone named {data.name!r} exists")
    zone = Zone(**data.columns())
    session.add(zone)
    session.commit()
    return zone


def list_zones(session: Session, floor: str | None = None) -> list[Zone]:
    stmt = select(Zone).order_by(Zone.id)
    if floor is not None:
        stmt = stmt.where(Zone.floor == floor)
    return list(session.scalars(stmt))


def delete_zone(session: Session, zone_id: int) -> None:
    zone = session.get(Zone, zone_id)
    if zone is None:
        raise NotFound(f"zone {zone_id} not found")
    session.delete(zone)
    session.commit()


def create_task(session: Session, data: TaskCreate, actor: str) -> Task:
    robot = get_agent(session, data.robot)
    target = get_agent(session, data.target_agent)
    if robot.kind != "robot":
        raise Invalid(f"agent {robot.id} is a {robot.kind!r}, not a robot")
    if target.id == robot.id:
        raise Invalid("a robot cannot be sent to itself")
    busy = session.scalar(select(Task.id).where(Task.robot_id == robot.id, Task.status == "active"))
    if busy is not None:
        raise Conflict(f"robot {robot.id} already has active task {busy}; cancel it first")
    task = Task(
        robot_id=robot.id,
        target_id=target.id,
        created_by=actor,
        arrive_tolerance_m=data.arrive_tolerance_m,
    )
    session.add(task)
    session.commit()
    return task


def get_task(session: Session, task_id: int) -> Task:
    task = session.get(Task, task_id)
    if task is None:
        raise NotFound(f"task {task_id} not found")
    return task


def list_tasks(
    session: Session, status: str | None = None, *, party: int | None = None
) -> list[Task]:
    """Newest first; ``party``: only the tasks whose robot or target is that agent."""
    stmt = select(Task).order_by(Task.id.desc())
    if status is not None:
        stmt = stmt.where(Task.status == status)
    if party is not None:
        stmt = stmt.where(or_(Task.robot_id == party, Task.target_id == party))
    return list(session.scalars(stmt))


def is_party(task: Task, agent_id: int) -> bool:
    return agent_id in (task.robot_id, task.target_id)


#: The keys of an event's data that name the agents it is about.
EVENT_AGENT_KEYS = ("agent_id", "robot_id", "person_id", "target_id")
#: Most event rows scanned to find ``limit`` events about one agent.
PARTY_SCAN_ROWS = 20_000


def event_involves(record: EventRecord, agent_id: int) -> bool:
    data = record.data or {}
    return any(data.get(k) == agent_id for k in EVENT_AGENT_KEYS)


def cancel_task(session: Session, task_id: int) -> Task:
    task = get_task(session, task_id)
    if task.status != "active":
        raise Conflict(f"task {task_id} is already {task.status}")
    task.status, task.finished_at = "cancelled", datetime.now(UTC)
    session.commit()
    return task


def active_task_of(session: Session, robot_id: int) -> Task | None:
    return session.scalar(select(Task).where(Task.robot_id == robot_id, Task.status == "active"))


def list_events(
    session: Session,
    *,
    kind: str | None = None,
    after_id: int | None = None,
    limit: int = 100,
    party: int | None = None,
) -> list[EventRecord]:
    """Newest first; ``after_id`` returns only later events (for polling); ``party``: only
    events about that agent (the agent ids live in the JSON data, which SQLite and
    PostgreSQL index differently, so they are filtered here over a bounded scan)."""
    stmt = select(EventRecord).order_by(EventRecord.id.desc())
    if kind is not None:
        stmt = stmt.where(EventRecord.kind == kind)
    if after_id is not None:
        stmt = stmt.where(EventRecord.id > after_id)
    if party is None:
        return list(session.scalars(stmt.limit(limit)))
    found: list[EventRecord] = []
    for record in session.scalars(stmt.limit(PARTY_SCAN_ROWS)):
        if event_involves(record, party):
            found.append(record)
            if len(found) >= limit:
                break
    return found
