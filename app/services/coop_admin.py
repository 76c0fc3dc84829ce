"""Zones and rendezvous tasks: create, list, cancel; events: read."""

from __future__ import annotations

from datetime import UTC, datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.models import EventRecord, Task, Zone
from app.positioning.cooperation import Zone as ZoneShape
from app.schemas.coop import TaskCreate, ZoneCreate
from app.services.agents import get_agent
from app.services.errors import Conflict, Invalid, NotFound


def create_zone(session: Session, data: ZoneCreate) -> Zone:
    try:
        ZoneShape(data.name, data.polygon, data.safety_distance_m)  # type: ignore[arg-type]
    except ValueError as exc:
        raise Invalid(str(exc)) from exc
    if session.scalar(select(Zone.id).where(Zone.name == data.name)) is not None:
        raise Conflict(f"a zone named {data.name!r} exists")
    zone = Zone(**data.model_dump())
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


def list_tasks(session: Session, status: str | None = None) -> list[Task]:
    stmt = select(Task).order_by(Task.id.desc())
    if status is not None:
        stmt = stmt.where(Task.status == status)
    return list(session.scalars(stmt))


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
    session: Session, *, kind: str | None = None, after_id: int | None = None, limit: int = 100
) -> list[EventRecord]:
    """Newest first; ``after_id`` returns only later events (for polling)."""
    stmt = select(EventRecord).order_by(EventRecord.id.desc()).limit(limit)
    if kind is not None:
        stmt = stmt.where(EventRecord.kind == kind)
    if after_id is not None:
        stmt = stmt.where(EventRecord.id > after_id)
    return list(session.scalars(stmt))
