"""Process-wide runtime state: engine, caches of the registry and agents, live hub, history,
tracks, and how a replica applies each live message to them. A plain container: the
composition root (``app.main``) builds it and binds the pipeline to it."""

from __future__ import annotations

import asyncio
import logging
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from anyio import CapacityLimiter, to_thread
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session, sessionmaker

from app.core.config import Settings
from app.db.models import Agent, Lamp
from app.live.bus import Bus
from app.live.guard import SocketGuard
from app.live.hub import StreamHub, encode
from app.positioning.camera import CameraModel
from app.positioning.decoding.image import RegistryLamp
from app.schemas.observation import ObservationIn, ObservationOut
from app.services.auth import Principal, TokenVerifier
from app.services.batcher import MicroBatcher
from app.services.cameras import camera_from_spec
from app.services.coop.coordinator import Coordinator
from app.services.errors import ServiceError
from app.services.frame_trackers import FrameTrackers
from app.services.history import HistoryWriter
from app.services.sightings import LampSightings
from app.services.tracking import TrackBook

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LampInfo:
    uid: str
    floor: str
    position: np.ndarray
    diameter_m: float
    unit_us: float
    frequency_hz: float | None


@dataclass(frozen=True)
class AgentInfo:
    id: int
    name: str
    kind: str
    camera: CameraModel
    height_m: float | None
    floor: str | None


class RegistryCache:
    """Lamps and agents as the hot path needs them; reloaded after any change."""

    def __init__(self, factory: sessionmaker[Session]) -> None:
        self._factory = factory
        self._lock = threading.Lock()
        self._lamps: dict[str, LampInfo] | None = None
        self._agents: dict[int, AgentInfo] = {}
        self._decode_registry: tuple[dict[str, LampInfo], list[RegistryLamp]] | None = None

    def lamps(self) -> dict[str, LampInfo]:
        lamps = self._lamps
        if lamps is None:
            with self._lock, self._factory() as session:
                lamps = {
                    lp.uid: LampInfo(
                        lp.uid,
                        lp.floor,
                        np.array([lp.x, lp.y, lp.z]),
                        lp.diameter_m,
                        lp.unit_us,
                        lp.frequency_hz,
                    )
                    for lp in session.scalars(select(Lamp))
                }
                self._lamps = lamps
        return lamps

    def cached_agent(self, agent_id: int) -> AgentInfo | None:
        return self._agents.get(agent_id)

    def lamps_loaded(self) -> bool:
        return self._lamps is not None

    def agent(self, agent_id: int) -> AgentInfo | None:
        info = self._agents.get(agent_id)
        if info is None:
            with self._factory() as session:
                row = session.get(Agent, agent_id)
                if row is None:
                    return None
                info = AgentInfo(
                    row.id,
                    row.name,
                    row.kind,
                    camera_from_spec(row.camera),
                    row.height_m,
                    row.floor,
                )
            self._agents[agent_id] = info
        return info

    def registry_lamps(self) -> list[RegistryLamp]:
        """The registry as the image decoders want it (ITF uid + unit, or FDMA frequency)."""
        lamps = self.lamps()
        cached = self._decode_registry
        if cached is None or cached[0] is not lamps:
            cached = (
                lamps,
                [
                    RegistryLamp(
                        lp.uid if lp.frequency_hz is None else None, lp.frequency_hz, lp.unit_us
                    )
                    for lp in lamps.values()
                ],
            )
            self._decode_registry = cached
        return cached[1]

    def lamp_by_frequency(self, frequency_hz: float, tolerance: float = 0.03) -> LampInfo | None:
        best = None
        for lamp in self.lamps().values():
            if lamp.frequency_hz:
                err = abs(lamp.frequency_hz - frequency_hz) / lamp.frequency_hz
                if err <= tolerance and (best is None or err < best[0]):
                    best = (err, lamp)
        return best[1] if best else None

    def invalidate_lamps(self) -> None:
        self._lamps = None

    def invalidate_agent(self, agent_id: int) -> None:
        self._agents.pop(agent_id, None)


@dataclass
class AppState:
    """What a replica's routes, sockets and pipeline share. Built by ``app.main``'s lifespan
    (the composition root), which also binds ``observations`` to the pipeline and gives the
    coordinator what it reads; this module imports no pipeline."""

    settings: Settings
    engine: Engine
    session_factory: sessionmaker[Session]
    verifier: TokenVerifier
    hub: StreamHub
    registry: RegistryCache
    history: HistoryWriter
    tracks: TrackBook
    #: The live bus; it hands every message to :meth:`apply_message`.
    bus: Bus = field(init=False)
    #: Every open WebSocket with its principal: caps, and closing them when tokens change.
    guard: SocketGuard = field(init=False)
    #: Observations from every socket and request of this replica, solved in batches.
    observations: MicroBatcher[tuple[int, ObservationIn], ObservationOut | ServiceError] = field(
        init=False
    )
    coordinator: Coordinator = field(init=False)
    loop: asyncio.AbstractEventLoop | None = None
    #: The latest pose message of each agent (the stream's ``pose`` data), by agent id.
    latest: dict[int, dict[str, Any]] = field(default_factory=dict)
    stats: dict[str, int] = field(default_factory=lambda: {"accepted": 0, "rejected": 0})
    # CPU-heavy work (image and event decoding) runs in worker threads, at most this many at once.
    cpu_limiter: CapacityLimiter = field(default_factory=lambda: CapacityLimiter(2))
    event_trackers: dict[int, Any] = field(default_factory=dict)
    task_status: dict[int, dict[str, Any]] = field(default_factory=dict)
    event_locks: dict[int, asyncio.Lock] = field(default_factory=dict)
    #: Which agents saw which lamps lately (the solver's matched lamps), for delete warnings.
    sightings: LampSightings = field(default_factory=LampSightings)
    #: Each agent's lamps followed from one whole frame to its next (``/frames``).
    frame_trackers: FrameTrackers = field(init=False)

    def __post_init__(self) -> None:
        self.frame_trackers = FrameTrackers(self.settings.frame_track_gap_s)

    async def resolve_tokens(self, tokens: list[str]) -> dict[str, Principal | None]:
        """Each token's principal now (None: invalid): cache hits on the event loop, the
        misses in one worker thread with one session (the socket guard's re-checks)."""
        out: dict[str, Principal | None] = {}
        misses = []
        for token in tokens:
            hit, principal = self.verifier.cached(token)
            if hit:
                out[token] = principal
            else:
                misses.append(token)
        if misses:
            out.update(await to_thread.run_sync(self._lookup_tokens, misses))
        return out

    def _lookup_tokens(self, tokens: list[str]) -> dict[str, Principal | None]:
        with self.session_factory() as session:
            return {token: self.verifier.lookup(session, token) for token in tokens}

    def start_at_seq(self, seq: int) -> None:
        """The bus's first seq (a replica that joins numbers its snapshot like the rest)."""
        self.hub.seq = seq

    def publish_from_thread(self, msg_type: str, data: Any = None) -> None:
        """Publish from a sync route (worker thread) and wait until it is on the bus."""
        if self.loop is None or self.loop.is_closed():
            return
        future = asyncio.run_coroutine_threadsafe(self.bus.publish(msg_type, data), self.loop)
        try:
            future.result(timeout=5)
        except Exception:
            log.warning("could not publish %s", msg_type, exc_info=True)

    def apply_message(self, message: dict[str, Any]) -> None:
        """Every replica applies every live message to its caches, then fans it out (and
        tells its own ingest sockets of a registry change)."""
        kind = message["type"]
        if self.hub.seq and int(message["seq"]) != self.hub.seq + 1:
            # Messages were lost (the bus restarted): a token change may have been among them,
            # so tokens are looked up again and open sockets re-checked now, not at the TTL;
            # a registry change too, so the lamps are reloaded and agents told to check theirs
            # (an If-None-Match that finds the list unchanged costs them a 304).
            self.verifier.invalidate()
            self.guard.recheck_soon()
            if kind != "lamps_changed":
                self.registry.invalidate_lamps()
                self._lamps_changed(int(message["seq"]))
        if kind == "pose":
            self.latest[message["data"]["agent_id"]] = message["data"]
        elif kind == "agent_removed":
            agent_id = message["data"]["agent_id"]
            self.latest.pop(agent_id, None)
            self.event_trackers.pop(agent_id, None)
            self.tracks.drop(agent_id)
            self.registry.invalidate_agent(agent_id)
            self.frame_trackers.forget(agent_id)
            self.verifier.invalidate()
            self.guard.recheck_soon()
        elif kind == "agent_changed":
            self.registry.invalidate_agent(message["data"]["agent_id"])
        elif kind == "lamps_changed":
            self.registry.invalidate_lamps()
            self._lamps_changed(int(message["seq"]))
        elif kind == "status":
            pose = self.latest.get(message["data"]["agent_id"])
            if pose is not None:
                pose["status"] = message["data"]["status"]
        elif kind == "task":
            self.task_status[message["data"]["task_id"]] = message["data"]
        elif kind == "tokens_changed":
            self.verifier.invalidate()
            self.guard.recheck_soon()  # open sockets whose token went are closed now
        elif kind == "zones_changed":
            self.coordinator.zones_changed()
        elif kind == "tasks_changed":
            self.coordinator.tasks_changed()
        self.hub.deliver(message)

    def _lamps_changed(self, seq: int) -> None:
        """Push ``lamps_changed`` on every ingest socket of this replica: the agents decoding
        on the robot refetch the registry now rather than at their next poll."""
        text = encode({"type": "lamps_changed", "seq": seq})
        self.guard.notify("ingest", "lamps_changed", text)
