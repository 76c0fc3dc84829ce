"""VLP Hub's model seen as omlox objects (omlox Hub API 2.0.0, ``app/omlox/spec/``).

- zone = a floor (``Floor``): local coordinates in metres (``crs`` ``local``); a floor given
  ``ground_control_points`` (``PUT /zones/{id}``, table ``omlox_zone_georef``) is
  georeferenced too (WGS84, ``EPSG:4326``), else ``incomplete_configuration`` is true;
- location provider = an agent's camera (``vlp-<agent id>``, type ``vlp``) or an external
  provider (UWB, BLE, ...) that posted locations for an agent (its own id and type);
- trackable = an agent (a person's phone, a robot, an event camera), type ``omlox``, with its
  camera and its external providers as ``location_providers``;
- location = a fused pose of the live stream (``PoseMessage.stream_data``);
- collision event = a robot-person proximity event of the coordinator.

Ids: omlox wants UUIDs; a floor's and an agent's are derived (UUID v5 of a fixed namespace),
so they are stable and need no store. ``vlp`` is the one value added to the definition's
``type`` enums (zones, providers, ``Location.provider_type``).
"""

from __future__ import annotations

import math
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime
from functools import lru_cache
from http import HTTPStatus
from typing import Any

#: The one extension value of the ``type`` enums: a visible-light (VLP Hub) provider or zone.
VLP_TYPE = "vlp"
#: The definition's provider types (``LocationProvider.type``, ``Location.provider_type``).
PROVIDER_TYPES = ("uwb", "gps", "wifi", "rfid", "ibeacon", "virtual", "unknown")
NAMESPACE = uuid.UUID("6f1d3a52-8c1e-5b7a-9d43-0e9a1c2b7f10")
CAMERA_PREFIX = "vlp-"


@lru_cache(maxsize=4096)
def zone_id(floor: str) -> str:
    return str(uuid.uuid5(NAMESPACE, f"floor:{floor}"))


#: trackable id -> agent id, of every trackable id made here (UUID v5 is not invertible)
_AGENTS: dict[str, int] = {}


@lru_cache(maxsize=65536)
def trackable_id(agent_id: int) -> str:
    tid = str(uuid.uuid5(NAMESPACE, f"agent:{agent_id}"))
    if len(_AGENTS) < 1_000_000:
        _AGENTS.setdefault(tid, agent_id)
    return tid


def agent_of_trackable(tid: str) -> int | None:
    """The agent of a trackable id made by :func:`trackable_id` in this process, or None."""
    return _AGENTS.get(tid)


@lru_cache(maxsize=4096)
def fence_id(zone_id: int) -> str:
    return str(uuid.uuid5(NAMESPACE, f"fence:{zone_id}"))


def task_fence_id(task_id: int) -> str:
    """The fence of a rendezvous task's area (around its target, moving with it)."""
    return str(uuid.uuid5(NAMESPACE, f"task:{task_id}"))


def camera_provider_id(agent_id: int) -> str:
    return f"{CAMERA_PREFIX}{agent_id}"


def camera_agent(provider_id: str) -> int | None:
    """The agent of a camera provider id (``vlp-<id>``), or None."""
    rest = provider_id.removeprefix(CAMERA_PREFIX)
    if rest == provider_id or not rest.isdigit() or len(rest) > 12:
        return None
    return int(rest)


def floor_number(floor: str | None) -> float | None:
    """omlox's numeric floor of a VLP floor name (``"0"``, ``"-1"``, ``"2.5"``), or None."""
    if floor is None:
        return None
    try:
        value = float(floor)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def iso(ts: float | datetime) -> str:
    """ISO 8601, UTC, milliseconds, ``Z``."""
    dt = ts if isinstance(ts, datetime) else datetime.fromtimestamp(ts, UTC)
    return dt.astimezone(UTC).strftime("%Y-%m-%dT%H:%M:%S.") + f"{dt.microsecond // 1000:03d}Z"


def error_body(code: int, message: str) -> dict[str, Any]:
    """omlox's ``Error``."""
    try:
        kind = HTTPStatus(code).phrase.lower()
    except ValueError:
        kind = "error"
    return {"type": kind, "code": code, "message": message}


@dataclass(frozen=True)
class ExternalProvider:
    """An external location provider that posted locations for an agent."""

    id: str
    type: str
    agent_id: int
    name: str | None = None


def zone(
    name: str, site: str | None, has_plan: bool, georef: Any = None, fitted: Any = None
) -> dict[str, Any]:
    """The omlox ``Zone`` of a floor; ``georef`` its ``omlox_zone_georef`` row, ``fitted`` the
    fit of its points (``app.omlox.geo.Georef``): a georeferenced floor is a complete
    configuration (``ground_control_points``, ``position`` the points' centre)."""
    out: dict[str, Any] = {
        "id": zone_id(name),
        "type": VLP_TYPE,
        "name": name,
        "foreign_id": name,
        "incomplete_configuration": fitted is None,
        "description": "VLP Hub floor: local coordinates in metres (crs 'local')",
        "properties": {"vlp_floor": name, "crs": "local", "plan": has_plan},
    }
    if georef is not None and fitted is not None:
        out["ground_control_points"] = georef.ground_control_points
        out["position"] = {"type": "Point", "coordinates": [fitted.lon0, fitted.lat0]}
        if georef.measurement_timestamp is not None:
            out["measurement_timestamp"] = iso(georef.measurement_timestamp)
        out["properties"] |= {"georef_fit": fitted.kind, "georef_rms_m": fitted.rms_m}
        out["description"] = "VLP Hub floor: local metres, georeferenced (crs 'local', EPSG:4326)"
    number = floor_number(name)
    if number is not None:
        out["floor"] = number
    if site:
        out["site"] = site
    return out


def camera_provider(agent_id: int, name: str, kind: str) -> dict[str, Any]:
    return {
        "id": camera_provider_id(agent_id),
        "type": VLP_TYPE,
        "name": f"{name} camera",
        "properties": {"agent_id": agent_id, "kind": kind},
    }


def external_provider(provider: ExternalProvider) -> dict[str, Any]:
    out: dict[str, Any] = {
        "id": provider.id,
        "type": provider.type,
        "properties": {"agent_id": provider.agent_id, "trackable": trackable_id(provider.agent_id)},
    }
    if provider.name:
        out["name"] = provider.name
    return out


def trackable(agent_id: int, name: str, kind: str, providers: list[str]) -> dict[str, Any]:
    return {
        "id": trackable_id(agent_id),
        "type": "omlox",
        "name": name,
        "location_providers": [camera_provider_id(agent_id), *providers],
        "properties": {"agent_id": agent_id, "kind": kind},
    }


def location(pose: dict[str, Any], provider: ExternalProvider | None = None) -> dict[str, Any]:
    """The omlox ``Location`` of a live ``pose`` message's data: from the external provider
    when its fix came from one (``method`` ``omlox_<type>``), else from the agent's camera."""
    agent_id = int(pose["agent_id"])
    floor = pose.get("floor")
    external = provider is not None and str(pose.get("method", "")).startswith("omlox_")
    out: dict[str, Any] = {
        "position": {"type": "Point", "coordinates": [pose["x"], pose["y"], pose["z"]]},
        "source": zone_id(floor) if floor is not None else camera_provider_id(agent_id),
        "provider_type": provider.type if external and provider else VLP_TYPE,
        "provider_id": provider.id if external and provider else camera_provider_id(agent_id),
        "timestamp_generated": iso(float(pose["ts"])),
        "crs": "local",
        "accuracy": pose["accuracy_m"],
        "trackables": [trackable_id(agent_id)],
        "properties": {
            "agent_id": agent_id,
            "name": pose.get("name"),
            "kind": pose.get("kind"),
            "vlp_floor": floor,
            "method": pose.get("method"),
            "status": pose.get("status"),
        },
    }
    number = floor_number(floor)
    if number is not None:
        out["floor"] = number
    yaw = pose.get("yaw_deg")
    if isinstance(yaw, int | float) and math.isfinite(yaw):
        # VLP yaw: counter-clockwise from +x (east on a north-up plan); omlox: clockwise
        # from north.
        out["true_heading"] = (90.0 - yaw) % 360.0
    speed = pose.get("speed_mps")
    if isinstance(speed, int | float) and math.isfinite(speed):
        out["speed"] = speed
        velocity = pose.get("velocity")
        if velocity and speed > 0.05:
            out["course"] = math.degrees(math.atan2(velocity[0], velocity[1])) % 360.0
    return out


def motion(pose: dict[str, Any], loc: dict[str, Any]) -> dict[str, Any]:
    """The omlox ``TrackableMotion`` of a fused pose: its trackable, name and properties (as
    :func:`trackable` gives them), and its Location ``loc`` (local or WGS84). VLP Hub's
    trackables have no shape: no ``geometry``."""
    agent_id = int(pose["agent_id"])
    out: dict[str, Any] = {
        "id": trackable_id(agent_id),
        "location": loc,
        "properties": {"agent_id": agent_id, "kind": pose.get("kind")},
    }
    if pose.get("name"):
        out["name"] = pose["name"]
    return out


def fence_feature(event: dict[str, Any], fence: dict[str, Any]) -> dict[str, Any]:
    """A FenceEvent as a GeoJSON Feature (``fence_events:geojson``): the fence's region, the
    event as properties."""
    return {"type": "Feature", "geometry": fence["region"], "properties": event}


def geojson_location(loc: dict[str, Any]) -> dict[str, Any]:
    """A ``Location`` as a GeoJSON Feature (the ``:geojson`` topics)."""
    props = {k: v for k, v in loc.items() if k != "position"}
    return {"type": "Feature", "geometry": loc["position"], "properties": props}


def collision_event(data: dict[str, Any], poses: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """The omlox ``CollisionEvent`` of a coordinator proximity event (robot-person)."""
    start = data.get("type") == "proximity"
    ts = float(data.get("ts") or 0.0)
    ids = [data.get("robot_id"), data.get("person_id")]
    collisions = []
    for agent_id in ids:
        entry: dict[str, Any] = {"id": trackable_id(int(agent_id or 0)), "object_type": "trackable"}
        pose = poses.get(int(agent_id or 0))
        if pose is not None:
            entry["position"] = {"type": "Point", "coordinates": [pose["x"], pose["y"]]}
            number = floor_number(pose.get("floor"))
            if number is not None:
                entry["floor"] = number
        collisions.append(entry)
    key = f"collision:{ids[0]}:{ids[1]}:{data.get('id')}"
    out: dict[str, Any] = {
        "id": str(uuid.uuid5(NAMESPACE, key)),
        "collision_type": "collision_start" if start else "collision_end",
        "collisions": collisions,
        "center_distance": data.get("distance_m"),
    }
    out["start_time" if start else "end_time"] = iso(ts)
    return out
