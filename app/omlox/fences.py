"""Fences (the coordinator's safety zones, ``Zone`` rows: polygons or circles, with their omlox
rules from ``omlox_fence_rules``; and the areas of active rendezvous tasks, a circle of the
task's arrival tolerance around its target that moves with the target) and the omlox fence
events of a stream of fused poses: ``region_entry`` when a trackable's position comes inside a
fence of its floor (and below its ``extrusion``), ``region_exit`` once it has been farther than
``exit_tolerance`` outside for ``exit_delay``, within ``exit_tolerance`` but outside for
``tolerance_timeout``, or when no position came for ``timeout``.
"""

from __future__ import annotations

import math
import uuid
from dataclasses import dataclass
from typing import Any

from app.omlox import model


@dataclass(frozen=True)
class Rules:
    """omlox's fence rules: ``timeout``, ``tolerance_timeout`` and ``exit_delay`` in seconds
    here (ms in omlox), ``exit_tolerance`` and ``extrusion`` in metres; ``inf`` timeouts and
    extrusion: none."""

    exit_delay_s: float = 0.0
    exit_tolerance_m: float = 0.0
    timeout_s: float = math.inf
    tolerance_timeout_s: float = math.inf
    extrusion_m: float = math.inf

    @classmethod
    def of_omlox(
        cls,
        exit_delay: float | None = None,
        exit_tolerance: float | None = None,
        timeout: float | None = None,
        tolerance_timeout: float | None = None,
        extrusion: float | None = None,
    ) -> Rules:
        """From omlox's values (ms, m; None or -1 for a timeout: the definition's default)."""

        def seconds(ms: float | None) -> float:
            return math.inf if ms is None or ms < 0 else ms / 1e3

        return cls(
            exit_delay_s=max(0.0, (exit_delay or 0.0) / 1e3),
            exit_tolerance_m=max(0.0, exit_tolerance or 0.0),
            timeout_s=seconds(timeout),
            tolerance_timeout_s=seconds(tolerance_timeout),
            extrusion_m=math.inf if extrusion is None else max(0.0, extrusion),
        )


@dataclass(frozen=True)
class FenceShape:
    """A fence: ``polygon`` (K, 2), or with ``radius`` the circle around ``polygon``'s one
    point. A task's area (``task_id``) moves with its target (``exclude``: the target itself is
    not judged against it) and its events are not stored (``zone_id`` 0)."""

    id: str
    name: str
    floor: str
    polygon: list[list[float]]
    body: dict[str, Any]  # the omlox Fence
    zone_id: int = 0  # the VLP zone (``zones.id``)
    rules: Rules = Rules()
    radius: float | None = None
    task_id: int = 0
    exclude: int | None = None

    def contains(self, point: tuple[float, float]) -> bool:
        if self.radius is None:
            return inside(point, self.polygon)
        cx, cy = self.polygon[0][0], self.polygon[0][1]
        return math.hypot(point[0] - cx, point[1] - cy) <= self.radius

    def distance_outside(self, point: tuple[float, float]) -> float:
        """0 inside, else the distance to the fence's border (m)."""
        if self.radius is None:
            return distance_outside(point, self.polygon)
        cx, cy = self.polygon[0][0], self.polygon[0][1]
        return max(0.0, math.hypot(point[0] - cx, point[1] - cy) - self.radius)


#: omlox's rule fields on a Fence, and the ``omlox_fence_rules`` column of each.
RULE_FIELDS = {
    "timeout": "timeout_ms",
    "exit_tolerance": "exit_tolerance_m",
    "tolerance_timeout": "tolerance_timeout_ms",
    "exit_delay": "exit_delay_ms",
    "extrusion": "extrusion_m",
    "foreign_id": "foreign_id",
}


def fence_uuid(row: Any, rules: Any = None) -> str:
    """A zone's fence id: the one its creator gave, else derived from the zone's."""
    chosen = getattr(rules, "fence_id", None)
    return chosen or model.fence_id(row.id)


def fence_of(row: Any, rules: Any = None) -> dict[str, Any]:
    """The omlox ``Fence`` of a ``Zone`` row (with its ``omlox_fence_rules`` row, if any): a
    ``Polygon`` region, or a ``Point`` and its ``radius`` for a circular zone."""
    ring = [[float(p[0]), float(p[1])] for p in row.polygon]
    radius = getattr(row, "radius_m", None)
    region: dict[str, Any]
    if radius is not None:
        region = {"type": "Point", "coordinates": ring[0]}
    else:
        if ring and ring[0] != ring[-1]:
            ring.append(ring[0])
        region = {"type": "Polygon", "coordinates": [ring]}
    out: dict[str, Any] = {
        "id": fence_uuid(row, rules),
        "region": region,
        "name": row.name,
        "crs": "local",
        "zone_id": model.zone_id(row.floor),
        "properties": {
            "vlp_zone_id": row.id,
            "vlp_floor": row.floor,
            "safety_distance_m": row.safety_distance_m,
        },
    }
    if radius is not None:
        out["radius"] = radius
    number = model.floor_number(row.floor)
    if number is not None:
        out["floor"] = number
    if rules is not None:
        for name, column in RULE_FIELDS.items():
            value = getattr(rules, column)
            if value is not None:
                out[name] = value
    return out


def rules_of(rules: Any) -> Rules:
    if rules is None:
        return Rules()
    return Rules.of_omlox(
        rules.exit_delay_ms,
        rules.exit_tolerance_m,
        rules.timeout_ms,
        rules.tolerance_timeout_ms,
        rules.extrusion_m,
    )


def shape_of(row: Any, rules: Any = None) -> FenceShape:
    return FenceShape(
        fence_uuid(row, rules),
        row.name,
        row.floor,
        [list(p) for p in row.polygon],
        fence_of(row, rules),
        row.id,
        rules_of(rules),
        getattr(row, "radius_m", None),
    )


@dataclass(frozen=True)
class TaskArea:
    """An active rendezvous task as the omlox hub sees it: robot, target and the arrival
    tolerance (the area's radius)."""

    task_id: int
    robot_id: int
    target_id: int
    radius_m: float


def task_area(task: TaskArea, floor: str, x: float, y: float) -> FenceShape:
    """The fence of a task's area with its target at (x, y) on ``floor``: ``region_entry`` when
    a trackable (the robot sent, or anyone else) comes within the arrival tolerance of the
    target."""
    fid = model.task_fence_id(task.task_id)
    name = f"task {task.task_id}"
    body: dict[str, Any] = {
        "id": fid,
        "region": {"type": "Point", "coordinates": [x, y]},
        "radius": task.radius_m,
        "name": name,
        "crs": "local",
        "zone_id": model.zone_id(floor),
        "properties": {
            "vlp_task_id": task.task_id,
            "vlp_floor": floor,
            "vlp_robot": model.trackable_id(task.robot_id),
            "vlp_target": model.trackable_id(task.target_id),
        },
    }
    number = model.floor_number(floor)
    if number is not None:
        body["floor"] = number
    return FenceShape(
        fid,
        name,
        floor,
        [[x, y]],
        body,
        radius=task.radius_m,
        task_id=task.task_id,
        exclude=task.target_id,
    )


def inside(point: tuple[float, float], polygon: list[list[float]]) -> bool:
    """Even-odd rule."""
    x, y = point
    result = False
    n = len(polygon)
    for i in range(n):
        x1, y1 = polygon[i][0], polygon[i][1]
        x2, y2 = polygon[(i + 1) % n][0], polygon[(i + 1) % n][1]
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            result = not result
    return result


def distance_outside(point: tuple[float, float], polygon: list[list[float]]) -> float:
    """0 inside, else the distance to the nearest edge (m)."""
    if inside(point, polygon):
        return 0.0
    x, y = point
    best = math.inf
    n = len(polygon)
    for i in range(n):
        x1, y1 = polygon[i][0], polygon[i][1]
        x2, y2 = polygon[(i + 1) % n][0], polygon[(i + 1) % n][1]
        dx, dy = x2 - x1, y2 - y1
        length2 = dx * dx + dy * dy
        t = 0.0 if length2 == 0 else max(0.0, min(1.0, ((x - x1) * dx + (y - y1) * dy) / length2))
        best = min(best, math.hypot(x - (x1 + t * dx), y - (y1 + t * dy)))
    return best


class FenceWatch:
    """Fence state of every trackable: its fences' own rules, or ``override`` for all (a
    WebSocket subscription that sets the rules in its params)."""

    def __init__(self, override: Rules | None = None) -> None:
        self.override = override
        self.entered: dict[tuple[str, int], float] = {}  # -> entry time (pose ts)
        self.leaving: dict[tuple[str, int], float] = {}  # -> server time it went beyond
        self.near: dict[tuple[str, int], float] = {}  # -> server time it went outside (tol.)
        self.seen: dict[int, float] = {}  # agent -> server time of its last pose
        self._timeouts = False

    def rules(self, fence: FenceShape) -> Rules:
        return self.override or fence.rules

    def update(
        self, pose: dict[str, Any], fences: list[FenceShape], now: float
    ) -> list[dict[str, Any]]:
        agent_id = int(pose["agent_id"])
        self.seen[agent_id] = now
        point = (float(pose["x"]), float(pose["y"]))
        z = pose.get("z")
        ts = float(pose["ts"])
        out = []
        for fence in fences:
            if fence.exclude == agent_id:
                continue
            key = (fence.id, agent_id)
            rules = self.rules(fence)
            on_floor = pose.get("floor") == fence.floor and (
                not isinstance(z, int | float) or z <= rules.extrusion_m
            )
            if key not in self.entered:
                if on_floor and fence.contains(point):
                    self.entered[key] = ts
                    self._timeouts |= math.isfinite(rules.timeout_s)
                    out.append(self._event(fence, agent_id, "region_entry", ts))
                continue
            distance = fence.distance_outside(point) if on_floor else math.inf
            if distance == 0.0:
                self.leaving.pop(key, None)
                self.near.pop(key, None)
            elif distance <= rules.exit_tolerance_m:
                self.leaving.pop(key, None)
                self.near.setdefault(key, now)
            else:
                self.near.pop(key, None)
                self.leaving.setdefault(key, now)
        out += self.tick(fences, now)
        return out

    def tick(self, fences: list[FenceShape], now: float) -> list[dict[str, Any]]:
        """Exits that are due: beyond the tolerance for ``exit_delay``, within it for
        ``tolerance_timeout``, or silent for ``timeout``."""
        out = []
        by_id = {f.id: f for f in fences}
        for key in list(self.entered):
            fence = by_id.get(key[0])
            if fence is not None:
                rules = self.rules(fence)
                since = self.leaving.get(key)
                near = self.near.get(key)
                due = (
                    now - self.seen.get(key[1], now) >= rules.timeout_s
                    or (since is not None and now - since >= rules.exit_delay_s)
                    or (near is not None and now - near >= rules.tolerance_timeout_s)
                )
                if not due:
                    continue
            entry = self.entered.pop(key)
            self.leaving.pop(key, None)
            self.near.pop(key, None)
            if fence is not None:
                out.append(self._event(fence, key[1], "region_exit", entry, exit_s=now))
        return out

    def forget_agent(self, agent_id: int) -> None:
        for store in (self.entered, self.leaving, self.near):
            for key in [k for k in store if k[1] == agent_id]:
                store.pop(key, None)
        self.seen.pop(agent_id, None)

    @property
    def pending(self) -> bool:
        return bool(self.leaving) or bool(self.near) or (bool(self.entered) and self._timeouts)

    def _event(
        self, fence: FenceShape, agent_id: int, kind: str, entry_s: float, exit_s: float = 0.0
    ) -> dict[str, Any]:
        return fence_event(fence, agent_id, kind, entry_s, exit_s)


def fence_event(
    fence: FenceShape, agent_id: int, kind: str, entry_s: float, exit_s: float = 0.0
) -> dict[str, Any]:
    """The omlox ``FenceEvent`` (its id is the same on every replica that judges it)."""
    tid = model.trackable_id(agent_id)
    event: dict[str, Any] = {
        "id": event_id(fence.id, agent_id, entry_s, kind),
        "fence_id": fence.id,
        "event_type": kind,
        "trackable_id": tid,
        "trackables": [tid],
        "entry_time": model.iso(entry_s),
        "properties": fence.body.get("properties", {}),
    }
    foreign = fence.body.get("foreign_id")
    if foreign:
        event["foreign_id"] = foreign
    if kind == "region_exit":
        event["exit_time"] = model.iso(exit_s)
    return event


def event_id(fence_id: str, agent_id: int, entry_s: float, kind: str) -> str:
    return str(uuid.uuid5(model.NAMESPACE, f"{fence_id}:{agent_id}:{entry_s}:{kind}"))
