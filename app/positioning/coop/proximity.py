"""Cooperative rules on fused tracks: robot-person proximity, with zones.

Pure: no I/O, no clocks; the caller passes snapshots and timestamps.

Conventions: see :mod:`app.positioning`. World x east / y north, metres, on the floor plane
(2-D); velocities in m/s; times are float unix seconds. Zones are polygons ``(K, 2)`` of floor
coordinates (either winding, not self-intersecting) or circles (a centre and a radius). A
*robot* is an agent whose ``kind`` is in ``robot_kinds`` (default ``{"robot"}``), a *person* one
whose kind is in ``person_kinds`` (default ``{"phone"}``: a worker carrying a phone). Closing
speed is positive when the two are getting closer (``-d(distance)/dt`` from their velocities).
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
AgentId = Hashable

__all__ = [
    "AgentSnapshot",
    "ProximityEvent",
    "ProximityMonitor",
    "Zone",
    "circle_outline",
    "points_in_polygon",
]


@dataclass(frozen=True)
class AgentSnapshot:
    """One agent now: ``position`` (2,) m, ``velocity`` (2,) m/s, ``accuracy_m`` (1-sigma-ish
    horizontal accuracy, e.g. the track's DRMS). ``floor`` None is a floor of its own."""

    id: AgentId
    kind: str
    floor: str | None
    position: FloatArray
    velocity: FloatArray
    accuracy_m: float = 0.0

    @classmethod
    def make(
        cls,
        id: AgentId,  # noqa: A002 - mirrors the API field
        kind: str,
        floor: str | None,
        position: ArrayLike,
        velocity: ArrayLike = (0.0, 0.0),
        accuracy_m: float = 0.0,
    ) -> AgentSnapshot:
        return cls(
            id,
            kind,
            floor,
            np.asarray(position, dtype=np.float64).reshape(2),
            np.asarray(velocity, dtype=np.float64).reshape(2),
            float(accuracy_m),
        )


def points_in_polygon(points: ArrayLike, polygon: ArrayLike) -> NDArray[np.bool_]:
    """Even-odd rule: which of ``points`` (N, 2) lie inside ``polygon`` (K, 2) -> (N,) bool.

    Points exactly on an edge may fall either way.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    poly = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
    x, y = pts[:, 0:1], pts[:, 1:2]  # (N, 1)
    x0, y0 = poly[:, 0], poly[:, 1]  # (K,)
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    straddle = (y0 > y) != (y1 > y)  # (N, K)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    hits = straddle & (x < x_cross)
    return np.asarray(np.count_nonzero(hits, axis=1) % 2 == 1)


def circle_outline(center: ArrayLike, radius_m: float, vertices: int = 64) -> FloatArray:
    """The polygon (``vertices``, 2) drawn for a circle (its vertices on the circle), for
    clients that only draw polygons; the rules themselves use the exact circle."""
    c = np.asarray(center, dtype=np.float64).reshape(2)
    t = np.linspace(0.0, 2.0 * np.pi, vertices, endpoint=False)
    return np.asarray(c + radius_m * np.stack([np.cos(t), np.sin(t)], axis=1))


@dataclass(frozen=True)
class Zone:
    """A floor area with its own safety distance: ``polygon`` (K, 2), K >= 3, or, with
    ``radius_m``, the circle of that radius around ``polygon``'s one point (1, 2).

    ``clear_distance_m`` defaults to ``safety_distance_m`` plus the monitor's hysteresis band
    (``clear - safety`` of the monitor). ``floor`` None applies to every floor.
    """

    name: str
    polygon: FloatArray
    safety_distance_m: float
    clear_distance_m: float | None = None
    floor: str | None = None
    radius_m: float | None = None

    def __post_init__(self) -> None:
        poly = np.asarray(self.polygon, dtype=np.float64).reshape(-1, 2)
        if not np.all(np.isfinite(poly)):
            raise ValueError("zone coordinates must be finite")
        if self.radius_m is not None:
            if len(poly) != 1:
                raise ValueError("a circular zone has one centre point")
            if not (np.isfinite(self.radius_m) and self.radius_m > 0.0):
                raise ValueError("zone radius must be > 0")
        elif len(poly) < 3:
            raise ValueError("zone polygon needs >= 3 finite vertices")
        if self.safety_distance_m <= 0.0:
            raise ValueError("zone safety distance must be > 0")
        if self.clear_distance_m is not None and self.clear_distance_m <= self.safety_distance_m:
            raise ValueError("zone clear distance must exceed its safety distance")
        object.__setattr__(self, "polygon", poly)

    def contains(self, points: ArrayLike) -> NDArray[np.bool_]:
        """Which of ``points`` (N, 2) lie inside -> (N,) bool (a circle's rim counts as in)."""
        if self.radius_m is None:
            return points_in_polygon(points, self.polygon)
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        d2 = np.sum((pts - self.polygon[0]) ** 2, axis=1)
        return np.asarray(d2 <= self.radius_m**2)


@dataclass(frozen=True)
class ProximityEvent:
    """``proximity`` (a robot came within the safety distance of a person) or
    ``proximity_cleared`` (they separated beyond the clear distance, or one of them left:
    ``reason`` ``separated`` / ``agent_missing`` / ``floor_changed``; ``entered`` for a raise).
    ``zone`` is the zone whose distance applied (None: the default distance)."""

    type: Literal["proximity", "proximity_cleared"]
    robot_id: AgentId
    person_id: AgentId
    distance_m: float
    closing_speed_mps: float
    zone: str | None
    ts: float
    threshold_m: float
    reason: str


@dataclass
class _Active:
    clear_m: float
    zone: str | None
    distance_m: float
    floor: str | None


class ProximityMonitor:
    """Robot-person proximity with hysteresis, per-zone distances and floors.

    A pair raises ``proximity`` once when its distance drops below the applicable safety
    distance, and ``proximity_cleared`` once when it grows beyond the clear distance (> the
    safety distance: no flapping in between). The applicable distance is the largest safety
    distance among the zones containing either agent (default ``safety_distance_m`` when
    none); while active, a pair clears beyond the larger of the clear distance at raise time and
    the current one (moving out of a zone does not clear it by itself). With ``accuracy_k`` > 0,
    the distance compared is ``d - accuracy_k * (acc_robot + acc_person)`` (a conservative
    margin from the tracks' accuracy); events report the plain distance.

    Cost: per floor, an (R, P) distance matrix in chunks of ``chunk`` robots (vectorised numpy;
    200 x 500 pairs take ~1 ms), plus one point-in-polygon pass per zone.
    """

    def __init__(
        self,
        safety_distance_m: float,
        clear_distance_m: float,
        zones: Iterable[Zone] = (),
        *,
        robot_kinds: Iterable[str] = ("robot",),
        person_kinds: Iterable[str] = ("phone",),
        accuracy_k: float = 0.0,
        chunk: int = 256,
    ) -> None:
        if not 0.0 < safety_distance_m < clear_distance_m:
            raise ValueError("need 0 < safety_distance_m < clear_distance_m")
        self.safety_distance_m = float(safety_distance_m)
        self.clear_distance_m = float(clear_distance_m)
        self.zones = list(zones)
        self.robot_kinds = frozenset(robot_kinds)
        self.person_kinds = frozenset(person_kinds)
        self.accuracy_k = float(accuracy_k)
        self.chunk = max(1, int(chunk))
        self._active: dict[tuple[AgentId, AgentId], _Active] = {}

    @property
    def active_pairs(self) -> list[tuple[AgentId, AgentId]]:
        """(robot_id, person_id) pairs currently in proximity."""
        return list(self._active)

    def _zone_clear(self, z: Zone) -> float:
        if z.clear_distance_m is not None:
            return z.clear_distance_m
        return z.safety_distance_m + (self.clear_distance_m - self.safety_distance_m)

    def _zone_thresholds(
        self, floor: str | None, pts: FloatArray
    ) -> tuple[FloatArray, FloatArray, NDArray[np.int64]]:
        """Per point (N,): safety and clear distance from zones (0 where none), zone index."""
        n = len(pts)
        safe = np.zeros(n)
        clear = np.zeros(n)
        idx = np.full(n, -1, dtype=np.int64)
        for k, z in enumerate(self.zones):
            if z.floor is not None and z.floor != floor:
                continue
            inside = z.contains(pts)
            better = inside & (z.safety_distance_m > safe)
            safe[better] = z.safety_distance_m
            clear[better] = self._zone_clear(z)
            idx[better] = k
        return safe, clear, idx

    def update(self, agents: Sequence[AgentSnapshot], ts: float) -> list[ProximityEvent]:
        """Check all robot-person pairs on each floor; events in a deterministic order."""
        events: list[ProximityEvent] = []
        by_floor: dict[str | None, tuple[list[AgentSnapshot], list[AgentSnapshot]]] = {}
        floor_of: dict[AgentId, str | None] = {}
        for a in agents:
            if a.kind in self.robot_kinds:
                by_floor.setdefault(a.floor, ([], []))[0].append(a)
            elif a.kind in self.person_kinds:
                by_floor.setdefault(a.floor, ([], []))[1].append(a)
            else:
                continue
            floor_of[a.id] = a.floor
        seen: set[tuple[AgentId, AgentId]] = set()
        for floor, (robots, persons) in by_floor.items():
            if robots and persons:
                events += self._floor(floor, robots, persons, ts, seen)
        # Pairs no longer evaluated: an agent vanished or changed floor.
        for key in [k for k in self._active if k not in seen]:
            act = self._active.pop(key)
            r_id, p_id = key
            gone = r_id not in floor_of or p_id not in floor_of
            events.append(
                ProximityEvent(
                    "proximity_cleared",
                    r_id,
                    p_id,
                    act.distance_m,
                    0.0,
                    act.zone,
                    ts,
                    act.clear_m,
                    "agent_missing" if gone else "floor_changed",
                )
            )
        return events

    def _floor(
        self,
        floor: str | None,
        robots: list[AgentSnapshot],
        persons: list[AgentSnapshot],
        ts: float,
        seen: set[tuple[AgentId, AgentId]],
    ) -> list[ProximityEvent]:
        rp = np.array([r.position for r in robots], dtype=np.float64).reshape(-1, 2)
        rv = np.array([r.velocity for r in robots], dtype=np.float64).reshape(-1, 2)
        ra = np.array([r.accuracy_m for r in robots], dtype=np.float64)
        pp = np.array([p.position for p in persons], dtype=np.float64).reshape(-1, 2)
        pv = np.array([p.velocity for p in persons], dtype=np.float64).reshape(-1, 2)
        pa = np.array([p.accuracy_m for p in persons], dtype=np.float64)
        r_safe, r_clear, r_zone = self._zone_thresholds(floor, rp)
        p_safe, p_clear, p_zone = self._zone_thresholds(floor, pp)
        max_clear = max([self.clear_distance_m, *(self._zone_clear(z) for z in self.zones)])
        events: list[ProximityEvent] = []
        for c0 in range(0, len(robots), self.chunk):
            sl = slice(c0, c0 + self.chunk)
            diff = pp[None, :, :] - rp[sl, None, :]  # (r, P, 2), robot -> person
            dist = np.hypot(diff[..., 0], diff[..., 1])
            eff = dist - self.accuracy_k * (ra[sl, None] + pa[None, :])
            # Applicable thresholds: the larger of the two agents' zones, else the default.
            use_p = p_safe[None, :] > r_safe[sl, None]
            safe = np.where(use_p, p_safe[None, :], r_safe[sl, None])
            clear = np.where(use_p, p_clear[None, :], r_clear[sl, None])
            zone_idx = np.where(use_p, p_zone[None, :], r_zone[sl, None])
            safe = np.where(zone_idx >= 0, safe, self.safety_distance_m)
            clear = np.where(zone_idx >= 0, clear, self.clear_distance_m)
            # Only pairs that could matter: close enough to raise or to still be active.
            cand_i, cand_j = np.nonzero(eff <= max_clear)
            for i, j in zip(cand_i.tolist(), cand_j.tolist(), strict=True):
                robot, person = robots[c0 + i], persons[j]
                key = (robot.id, person.id)
                d = float(dist[i, j])
                e = float(eff[i, j])
                zi = int(zone_idx[i, j])
                zname = self.zones[zi].name if zi >= 0 else None
                rel_v = pv[j] - rv[c0 + i]
                closing = -float(diff[i, j] @ rel_v) / d if d > 1e-9 else 0.0
                act = self._active.get(key)
                if act is None:
                    if e < float(safe[i, j]):
                        self._active[key] = _Active(float(clear[i, j]), zname, d, floor)
                        seen.add(key)
                        events.append(
                            ProximityEvent(
                                "proximity",
                                robot.id,
                                person.id,
                                d,
                                closing,
                                zname,
                                ts,
                                float(safe[i, j]),
                                "entered",
                            )
                        )
                    continue
                seen.add(key)
                act.clear_m = max(act.clear_m, float(clear[i, j]))
                act.distance_m = d
                if e > act.clear_m:
                    del self._active[key]
                    events.append(
                        ProximityEvent(
                            "proximity_cleared",
                            robot.id,
                            person.id,
                            d,
                            closing,
                            act.zone,
                            ts,
                            act.clear_m,
                            "separated",
                        )
                    )
        # Active pairs on this floor beyond every candidate distance: separated.
        ids_r = {r.id for r in robots}
        ids_p = {p.id for p in persons}
        for key, act in list(self._active.items()):
            if key in seen or key[0] not in ids_r or key[1] not in ids_p:
                continue
            seen.add(key)
            del self._active[key]
            ri = next(i for i, r in enumerate(robots) if r.id == key[0])
            pj = next(j for j, p in enumerate(persons) if p.id == key[1])
            dvec = pp[pj] - rp[ri]
            d = float(np.hypot(dvec[0], dvec[1]))
            closing = -float(dvec @ (pv[pj] - rv[ri])) / d if d > 1e-9 else 0.0
            events.append(
                ProximityEvent(
                    "proximity_cleared",
                    key[0],
                    key[1],
                    d,
                    closing,
                    act.zone,
                    ts,
                    act.clear_m,
                    "separated",
                )
            )
        return events
