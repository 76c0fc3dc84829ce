"""The omlox side of a replica, fed from the live hub (the stream the dashboard reads):

- the provider registry (bindings loaded from ``omlox_providers`` at start, kept current from
  the bus: ``omlox_provider`` announcements of every replica's ingest, agents removed);
- the floors' georeferences (``omlox_zone_georef``) and the fences with their rules: the
  safety zones, and the areas of active rendezvous tasks (from the coordinator's ``task``
  messages, each moved with its target's poses; their events are streamed, not stored);
- the hub's fence watch: every fence's events judged once with the fence's own rules, stored
  (``omlox_fence_events``: the history, and "inside now" again after a restart);
- the fan-out to the omlox WebSockets: one reader of the hub for all of them, each burst of
  live messages decoded once, each Location / motion / event built and serialised once per
  variant (``crs``, GeoJSON) and spliced into each subscription's ``message`` frame.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import orjson
from sqlalchemy import func, select
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session

from app.db.models import Agent, Floor, Task, Zone
from app.live.hub import StreamHub
from app.omlox import geo, model
from app.omlox.fences import (
    FenceShape,
    FenceWatch,
    TaskArea,
    fence_event,
    shape_of,
    task_area,
)
from app.omlox.registry import (
    PROVIDER_MESSAGE,
    OmloxRegistry,
    load_bindings,
    provider_of_message,
)
from app.omlox.tables import OmloxFenceEvent, OmloxFenceRules, OmloxZoneGeoref

if TYPE_CHECKING:
    from app.state import AppState

log = logging.getLogger(__name__)

#: Bus messages of the omlox API: a floor's georeference or a fence's rules were written.
GEOREF_MESSAGE = "omlox_georef_changed"
FENCES_MESSAGE = "omlox_fences_changed"
WGS84 = "EPSG:4326"
#: A fence event and the fence it is of.
FenceEvent = tuple[dict[str, Any], FenceShape]
#: Fence events written per flush at most, and the flush period (s).
STORE_BATCH = 500
STORE_PERIOD_S = 0.25
GEOREF_REFRESH_S = 10.0
#: How long the ingest's agent and floor lookups are reused (s).
LOOKUP_TTL_S = 2.0
#: A miss reads them again, but not more often than this (s): a provider's own zone ids,
#: which are no VLP floor, do not cost a query each.
LOOKUP_REFRESH_S = 0.5


def _log_failed_read(read: asyncio.Future[Any]) -> None:
    if not read.cancelled() and read.exception() is not None:
        log.warning("omlox: agents and floors not read again: %s", read.exception())


class HubReader:
    """The live hub's messages, decoded, in order. A reader the hub drops for being too slow
    subscribes again (``drops`` counts it): what it missed is gone, the rest keeps coming."""

    def __init__(self, hub: StreamHub) -> None:
        self.hub = hub
        self.drops = 0
        self._sub = hub.subscribe(lambda: [], internal=True)[0]  # the snapshot is not wanted

    def close(self) -> None:
        self.hub.unsubscribe(self._sub)

    async def get(self, timeout: float | None = None) -> list[dict[str, Any]]:
        """The next messages (at least one; [] after ``timeout`` seconds without any)."""
        sub = self._sub
        if sub.queue.empty() and (sub.overflowed.is_set() or sub.must_resync):
            self.drops += 1
            self.hub.unsubscribe(sub)
            self._sub = sub = self.hub.subscribe(lambda: [], internal=True)[0]
        if sub.queue.empty():
            # asyncio.timeout, not wait_for: 3.11's wait_for can swallow the cancellation that
            # stops the reader's task when a message arrives at the same moment, and the
            # task's loop then never ends (a shutdown that waited for it hung)
            try:
                async with asyncio.timeout(timeout):
                    first = await sub.queue.get()
            except TimeoutError:
                return []
            texts = [first]
        else:
            texts = []
        while not sub.queue.empty():
            texts.append(sub.queue.get_nowait())
        out = []
        for text in texts:
            message = orjson.loads(text)
            if message.get("type") not in ("snapshot", "resync", "resumed", "heartbeat"):
                out.append(message)
        return out

    async def __aiter__(self) -> AsyncIterator[dict[str, Any]]:
        while True:
            for message in await self.get():
                yield message


class Consumer(Protocol):
    """An omlox WebSocket connection, as the fan-out sees it (``app.omlox.ws.Connection``)."""

    @property
    def pending(self) -> bool: ...

    def feed(self, burst: Burst) -> None: ...


@dataclass
class Burst:
    """One burst of live messages, as the omlox topics see it. ``encoded`` builds and
    serialises each topic's items once (per ``crs``) for every subscription."""

    live: OmloxLive
    now: float
    poses: list[dict[str, Any]] = field(default_factory=list)
    locations: list[dict[str, Any]] = field(default_factory=list)
    collisions: list[dict[str, Any]] = field(default_factory=list)
    #: the hub's fence events (each with its fence)
    fence_events: list[tuple[dict[str, Any], FenceShape]] = field(default_factory=list)
    _cache: dict[tuple[str, str], list[tuple[Any, str]]] = field(default_factory=dict)

    def encoded(self, topic: str, crs: str = "local") -> list[tuple[Any, str]]:
        """(what a subscription filters on, the item's JSON) of every item of ``topic``."""
        key = (topic, crs)
        got = self._cache.get(key)
        if got is None:
            got = self._cache[key] = self._encode(topic, crs)
        return got

    def _encode(self, topic: str, crs: str) -> list[tuple[Any, str]]:
        dumps = orjson.dumps
        if topic in ("location_updates", "location_updates:geojson", "trackable_motions"):
            locs: list[dict[str, Any] | None] = list(self.locations)
            if crs == WGS84:
                locs = self.live.to_wgs84_many(self.locations)
            out = []
            for pose, loc in zip(self.poses, locs, strict=True):
                if loc is None:
                    continue
                if topic == "location_updates":
                    body: dict[str, Any] = loc
                elif topic == "trackable_motions":
                    body = model.motion(pose, loc)
                else:
                    body = model.geojson_location(loc)
                out.append((loc, dumps(body).decode()))
            return out
        if topic == "collision_events":
            return [(c, dumps(c).decode()) for c in self.collisions]
        if topic == "fence_events":
            return [((e, f), dumps(e).decode()) for e, f in self.fence_events]
        if topic == "fence_events:geojson":
            return [
                ((e, f), dumps(model.fence_feature(e, f.body)).decode())
                for e, f in self.fence_events
            ]
        return []


class OmloxLive:
    """The replica's omlox state and the task that keeps it current from the bus."""

    def __init__(self, hub: StreamHub, state: AppState | None = None) -> None:
        self.hub = hub
        self.state = state
        self.registry = OmloxRegistry()
        #: floor name -> its georeference
        self.georefs: dict[str, geo.Georef] = {}
        self.zone_fences: list[FenceShape] = []
        #: the active tasks (task id ->) and their areas, where the target's position is known
        self.tasks: dict[int, TaskArea] = {}
        self.task_fences: dict[int, FenceShape] = {}
        self._fences: list[FenceShape] | None = None
        #: tasks seen finish (a reload of tasks racing the coordinator's commit keeps them out)
        self._finished: set[int] = set()
        #: the hub's fence watch (each fence's own rules)
        self.watch = FenceWatch()
        #: each agent's external provider in stream order (names the ``omlox_*`` poses)
        self.stream_current: dict[int, model.ExternalProvider] = {}
        self.connections: set[Consumer] = set()
        self.ready = asyncio.Event()
        self.stats = {"bursts": 0, "fence_events": 0, "stored": 0, "store_failures": 0}
        self._reader: HubReader | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._to_store: list[tuple[dict[str, Any], FenceShape]] = []
        self._lookups: tuple[float, dict[str, int], dict[str, str]] | None = None
        self._lookup_read: asyncio.Future[tuple[dict[str, int], dict[str, str]]] | None = None
        self._lookup_generation = 0
        self._reloads: set[asyncio.Task[None]] = set()

    @property
    def fences(self) -> list[FenceShape]:
        """Every fence: the safety zones, then the task areas."""
        if self._fences is None:
            self._fences = [*self.zone_fences, *self.task_fences.values()]
        return self._fences

    @fences.setter
    def fences(self, zone_fences: list[FenceShape]) -> None:
        self.zone_fences = zone_fences
        self._fences = None

    # ------------------------------------------------------------------ task areas

    def set_tasks(self, tasks: list[TaskArea]) -> None:
        """The active tasks now (a task gone takes its area with it)."""
        self.tasks = {t.task_id: t for t in tasks if t.task_id not in self._finished}
        for task_id in [t for t in self.task_fences if t not in self.tasks]:
            self.task_fences.pop(task_id)
        latest = self._latest()
        for task in self.tasks.values():
            pose = latest.get(task.target_id)
            if pose is not None and task.task_id not in self.task_fences:
                self._move_area(task, pose)
        self._fences = None

    def _on_task(self, data: dict[str, Any], now: float) -> list[FenceEvent]:
        """A coordinator ``task`` message: an active task's area (placed at its target's
        latest position, else the goal it reports), or a finished one's gone, with its events:
        the robot's entry where it arrived before its next pose reached the watch, and an exit
        of everyone still inside (the area is no more)."""
        task_id = int(data["task_id"])
        if data.get("state") != "active":
            if len(self._finished) > 10_000:
                self._finished.clear()
            self._finished.add(task_id)
            task = self.tasks.pop(task_id, None)
            fence = self.task_fences.pop(task_id, None)
            if fence is None:
                return []
            self._fences = None
            return self._area_closed(fence, task, now)
        radius = data.get("arrive_tolerance_m")
        task = self.tasks.get(task_id)
        if task is None:
            if not isinstance(radius, int | float):
                return []  # a replica of an older release: the next reload of tasks brings it
            task = TaskArea(task_id, int(data["robot_id"]), int(data["target_id"]), radius)
            self.tasks[task_id] = task
        pose = self._latest().get(task.target_id)
        goal = data.get("goal") or {}
        if pose is None and isinstance(goal.get("x"), int | float) and goal.get("floor"):
            pose = {"x": goal["x"], "y": goal["y"], "floor": goal["floor"]}
        if pose is not None and task_id not in self.task_fences:
            self._move_area(task, pose)
            self._fences = None
        return []

    def _area_closed(
        self, fence: FenceShape, task: TaskArea | None, now: float
    ) -> list[FenceEvent]:
        out = []
        watch = self.watch
        robot = self._latest().get(task.robot_id) if task is not None else None
        if (
            task is not None
            and robot is not None
            and (fence.id, task.robot_id) not in watch.entered
        ):
            x, y = robot.get("x"), robot.get("y")
            if (
                robot.get("floor") == fence.floor
                and isinstance(x, int | float)
                and isinstance(y, int | float)
                and fence.contains((float(x), float(y)))
            ):
                entry = float(robot.get("ts", now))
                watch.entered[(fence.id, task.robot_id)] = entry
                out.append((fence_event(fence, task.robot_id, "region_entry", entry), fence))
        for key in [k for k in watch.entered if k[0] == fence.id]:
            entry = watch.entered.pop(key)
            watch.leaving.pop(key, None)
            watch.near.pop(key, None)
            out.append((fence_event(fence, key[1], "region_exit", entry, exit_s=now), fence))
        return out

    def _move_area(self, task: TaskArea, pose: dict[str, Any]) -> None:
        x, y, floor = pose.get("x"), pose.get("y"), pose.get("floor")
        if isinstance(x, int | float) and isinstance(y, int | float) and isinstance(floor, str):
            self.task_fences[task.task_id] = task_area(task, floor, float(x), float(y))

    def _follow_target(self, pose: dict[str, Any]) -> None:
        """Move the areas of the tasks whose target this pose is."""
        agent_id = pose["agent_id"]
        moved = False
        for task in self.tasks.values():
            if task.target_id == agent_id:
                self._move_area(task, pose)
                moved = True
        if moved:
            self._fences = None

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        self._reader = HubReader(self.hub)  # now: nothing published from here on is missed
        self._tasks = [asyncio.create_task(self._run(), name="omlox-live")]
        if self.state is not None:
            self._tasks.append(asyncio.create_task(self._store_loop(), name="omlox-store"))

    async def stop(self) -> None:
        for task in [*self._tasks, *self._reloads]:
            task.cancel()
        for task in [*self._tasks, *self._reloads]:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        if self._reader is not None:
            self._reader.close()
        if self.state is not None and self._to_store:
            await asyncio.to_thread(self._flush)

    async def wait_ready(self, timeout: float = 10.0) -> None:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self.ready.wait(), timeout)

    async def _run(self) -> None:
        assert self._reader is not None
        reader = self._reader
        if self.state is not None:
            try:
                self._apply_loaded(await asyncio.to_thread(self._load))
            except Exception:  # the tables missing (not migrated): live state only
                log.exception("omlox: stored state not loaded")
        self.ready.set()
        while True:
            pending = self.watch.pending or any(c.pending for c in self.connections)
            messages = await reader.get(0.05 if pending else 1.0)
            if messages or pending:
                self.dispatch(messages, time.time())

    # ------------------------------------------------------------------ the stream

    def dispatch(self, messages: list[dict[str, Any]], now: float) -> Burst:
        """One burst: the hub's state and fence events, then every connection fed."""
        burst = Burst(self, now)
        for message in messages:
            kind = message.get("type")
            data: Any = message.get("data")
            if kind == "pose":
                pose = data
                burst.poses.append(pose)
                if self.tasks:
                    self._follow_target(pose)
                burst.locations.append(
                    model.location(pose, self.stream_current.get(pose["agent_id"]))
                )
                for event in self.watch.update(pose, self.fences, now):
                    burst.fence_events.append((event, self._fence(event["fence_id"])))
            elif kind == "event" and isinstance(data, dict) and data.get("kind") == "proximity":
                burst.collisions.append(model.collision_event(data, self._latest()))
            elif kind == PROVIDER_MESSAGE:
                provider = provider_of_message(data or {})
                if provider is not None:
                    self.registry.bind(provider)
                    self.stream_current[provider.agent_id] = provider
            elif kind == "agent_removed":
                agent_id = int(data["agent_id"])
                self._lookups = None
                self._lookup_generation += 1
                self.registry.forget_agent(agent_id)
                self.stream_current.pop(agent_id, None)
                self.watch.forget_agent(agent_id)
            elif kind == "task" and isinstance(data, dict) and "task_id" in data:
                burst.fence_events += self._on_task(data, now)
            elif kind in ("zones_changed", FENCES_MESSAGE):
                self._reload("fences")
            elif kind == "tasks_changed":
                self._reload("tasks")
            elif kind == GEOREF_MESSAGE:
                self._reload("georefs")
        if not messages or burst.poses:
            for event in self.watch.tick(self.fences, now):
                burst.fence_events.append((event, self._fence(event["fence_id"])))
        if burst.fence_events:
            self.stats["fence_events"] += len(burst.fence_events)
            if self.state is not None:
                self._to_store += [(e, f) for e, f in burst.fence_events if f.zone_id]
        self.stats["bursts"] += 1
        for conn in list(self.connections):
            conn.feed(burst)
        return burst

    def _fence(self, fence_id: str) -> FenceShape:
        return next(f for f in self.fences if f.id == fence_id)

    def find_fence(self, fence_id: str) -> FenceShape | None:
        return next((f for f in self.fences if f.id == fence_id), None)

    def _latest(self) -> dict[int, dict[str, Any]]:
        return self.state.latest if self.state is not None else {}

    # ------------------------------------------------------------------ ingest lookups

    async def lookups(self, refresh: bool = False) -> tuple[dict[str, int], dict[str, str]]:
        """(trackable id -> agent id, zone id -> floor name): the hot path of ``PUT
        /providers/locations`` does not query per request. Maps older than ``LOOKUP_TTL_S``
        are answered as they are while one read of the database renews them in the
        background: a read waited on in the request took 20-45 ms beside the busy event loop
        (the worker thread takes the GIL back at every step), and every fix behind it waited
        too (bench.omlox's slowest 1 % came every 2 s). With ``refresh`` (the caller missed a
        name: a new agent or floor, maybe) the read is waited for, at most every
        ``LOOKUP_REFRESH_S``. One read at a time; a removed agent may linger that long here,
        the pipeline then answers 404 for it."""
        cached = self._lookups
        now = time.monotonic()
        if cached is not None:
            age = now - cached[0]
            if not refresh or age < LOOKUP_REFRESH_S:
                if age >= LOOKUP_TTL_S:
                    self._start_lookup_read()
                return cached[1], cached[2]
        return await asyncio.shield(self._start_lookup_read())

    def _start_lookup_read(self) -> asyncio.Future[tuple[dict[str, int], dict[str, str]]]:
        if self._lookup_read is None:
            read = asyncio.ensure_future(self._read_lookups())
            # (a read nobody waits for may fail: said in the log, the maps kept)
            read.add_done_callback(_log_failed_read)
            self._lookup_read = read
        return self._lookup_read

    async def _read_lookups(self) -> tuple[dict[str, int], dict[str, str]]:
        assert self.state is not None
        state = self.state

        def read() -> tuple[dict[str, int], dict[str, str]]:
            with state.session_factory() as session:
                agents = {model.trackable_id(a): a for a in session.scalars(select(Agent.id))}
                floors = {model.zone_id(f): f for f in session.scalars(select(Floor.name))}
                return agents, floors

        try:
            started, generation = time.monotonic(), self._lookup_generation
            agents, floors = await asyncio.to_thread(read)
            if generation == self._lookup_generation:  # (no agent removed meanwhile)
                self._lookups = (started, agents, floors)
            return agents, floors
        finally:
            self._lookup_read = None

    # ------------------------------------------------------------------ WGS84

    def to_wgs84(self, loc: dict[str, Any]) -> dict[str, Any] | None:
        """A local Location in WGS84 (``crs`` EPSG:4326), or None when its floor has no
        georeference."""
        return self.to_wgs84_many([loc])[0]

    def to_wgs84_many(self, locs: list[dict[str, Any]]) -> list[dict[str, Any] | None]:
        out: list[dict[str, Any] | None] = [None] * len(locs)
        by_floor: dict[str, list[int]] = {}
        zones = {model.zone_id(f): f for f in self.georefs}
        for i, loc in enumerate(locs):
            floor = (loc.get("properties") or {}).get("vlp_floor")
            if floor is None:
                floor = zones.get(loc.get("source", ""))
            if floor in self.georefs:
                by_floor.setdefault(floor, []).append(i)
        for floor, idx in by_floor.items():
            pts = np.array([locs[i]["position"]["coordinates"][:3] for i in idx], dtype=float)
            lonlat = self.georefs[floor].to_wgs84(pts)
            for i, p in zip(idx, lonlat.tolist(), strict=True):
                out[i] = locs[i] | {
                    "position": {"type": "Point", "coordinates": p},
                    "crs": WGS84,
                }
        return out

    # ------------------------------------------------------------------ stored state

    def _load(self) -> dict[str, Any]:
        assert self.state is not None
        with self.state.session_factory() as session:
            return {
                "bindings": load_bindings(session),
                "georefs": load_georefs(session),
                "fences": load_fences(session),
                "tasks": load_tasks(session),
                "inside": load_inside(session),
            }

    def _apply_loaded(self, loaded: dict[str, Any]) -> None:
        for provider in loaded["bindings"]:
            self.registry.bind(provider)
            self.stream_current[provider.agent_id] = provider
        self.georefs = loaded["georefs"]
        self.fences = loaded["fences"]
        self.set_tasks(loaded["tasks"])
        now = time.time()
        by_zone = {f.zone_id: f.id for f in self.zone_fences}
        for zone_id, agent_id, entry in loaded["inside"]:
            fid = by_zone.get(zone_id)
            if fid is not None:
                self.watch.entered[(fid, agent_id)] = entry
                self.watch.seen.setdefault(agent_id, now)
                self.watch._timeouts = True

    def _reload(self, what: str) -> None:
        """Read ``fences``, ``tasks`` or ``georefs`` again (another replica, or the API, changed
        them)."""
        if self.state is None:
            return
        state = self.state
        loader = {"fences": load_fences, "tasks": load_tasks, "georefs": load_georefs}[what]

        def work() -> Any:
            with state.session_factory() as session:
                return loader(session)

        async def run() -> None:
            try:
                got = await asyncio.to_thread(work)
            except Exception:  # the database away: the current ones stay
                log.exception("omlox: %s not read again", what)
                return
            if what == "fences":
                self.fences = got
            elif what == "tasks":
                self.set_tasks(got)
            else:
                self.georefs = got

        task = asyncio.create_task(run())
        self._reloads.add(task)
        task.add_done_callback(self._reloads.discard)

    async def _store_loop(self) -> None:
        """Store the fence events every ``STORE_PERIOD_S``; read the georeferences again every
        ``GEOREF_REFRESH_S`` (a floor renamed with ``/api/v1/floors`` keeps its row, under
        the new name)."""
        last_georef = time.monotonic()
        while True:
            await asyncio.sleep(STORE_PERIOD_S)
            if self._to_store:
                await asyncio.to_thread(self._flush)
            if time.monotonic() - last_georef >= GEOREF_REFRESH_S:
                last_georef = time.monotonic()
                self._reload("georefs")

    def _flush(self) -> None:
        """Write the pending fence events (once each: the same event judged by another replica
        has the same ``event_id``)."""
        assert self.state is not None
        while self._to_store:
            batch, self._to_store = self._to_store[:STORE_BATCH], self._to_store[STORE_BATCH:]
            rows = [event_row(e, f) for e, f in batch]
            try:
                with self.state.session_factory() as session:
                    dialect = session.get_bind().dialect.name
                    insert = pg_insert if dialect == "postgresql" else sqlite_insert
                    stmt = insert(OmloxFenceEvent).values(rows)
                    session.execute(stmt.on_conflict_do_nothing(index_elements=["event_id"]))
                    session.commit()
                self.stats["stored"] += len(rows)
            except Exception:  # a zone or agent deleted meanwhile (its foreign key), ...
                self.stats["store_failures"] += 1
                log.exception("omlox: %d fence events not stored", len(rows))


def _ts(text: str) -> datetime:
    return datetime.fromisoformat(text.replace("Z", "+00:00")).astimezone(UTC)


def event_row(event: dict[str, Any], fence: FenceShape) -> dict[str, Any]:
    return {
        "event_id": event["id"],
        "zone_id": fence.zone_id,
        "agent_id": int(model.agent_of_trackable(event["trackable_id"]) or 0),
        "event_type": event["event_type"],
        "entry_time": _ts(event["entry_time"]),
        "exit_time": _ts(event["exit_time"]) if "exit_time" in event else None,
        "created_at": datetime.now(UTC),
    }


def load_fences(session: Session) -> list[FenceShape]:
    rules = {r.zone_id: r for r in session.scalars(select(OmloxFenceRules))}
    return [shape_of(z, rules.get(z.id)) for z in session.scalars(select(Zone).order_by(Zone.id))]


def load_tasks(session: Session) -> list[TaskArea]:
    rows = session.execute(
        select(Task.id, Task.robot_id, Task.target_id, Task.arrive_tolerance_m)
        .where(Task.status == "active")
        .order_by(Task.id)
    )
    return [TaskArea(int(i), int(r), int(t), float(tol)) for i, r, t, tol in rows]


def load_georefs(session: Session) -> dict[str, geo.Georef]:
    out = {}
    for row in session.scalars(select(OmloxZoneGeoref)):
        fitted = geo.fit(row.ground_control_points)
        if fitted.georef is not None:
            out[row.floor] = fitted.georef
        else:
            log.warning("omlox: floor %r georeference unusable: %s", row.floor, fitted.reason)
    return out


def load_inside(session: Session) -> list[tuple[int, int, float]]:
    """(zone id, agent id, entry time) of every trackable whose last stored event of a fence is
    an entry: inside it, as the events say."""
    last = (
        select(func.max(OmloxFenceEvent.id))
        .group_by(OmloxFenceEvent.zone_id, OmloxFenceEvent.agent_id)
        .scalar_subquery()
    )
    rows = session.execute(
        select(OmloxFenceEvent.zone_id, OmloxFenceEvent.agent_id, OmloxFenceEvent.entry_time)
        .where(OmloxFenceEvent.id.in_(last))
        .where(OmloxFenceEvent.event_type == "region_entry")
    )
    return [(z, a, t.timestamp()) for z, a, t in rows]
