"""Fences as points and radii, created and deleted through omlox, and the moving fence of a
rendezvous task's area: ``POST /fences`` (a polygon or a point with its radius, local metres or
WGS84, an id of the creator's), ``DELETE``, the circles' ``fence_events``, and a task's area
around its target that follows the target and raises ``region_entry`` when the robot arrives."""

from __future__ import annotations

import time
import uuid
from typing import Any

import pytest

from app.omlox import model
from tests.conftest import ADMIN, ADMIN_HEADERS
from tests.omlox.conftest import validate
from tests.omlox.test_rest import uwb_location

POINT = {"type": "Point", "coordinates": [5.0, 5.0]}


def _put(client: Any, agent: int, x: float, y: float, ts: float, **extra: Any) -> None:
    r = client.put(
        "/omlox/v2/providers/locations",
        json=[uwb_location(agent, x, y, ts, **extra)],
        headers=ADMIN_HEADERS,
    )
    assert r.status_code == 204, r.text


def _fence_events(ws: Any, count: int) -> list[dict[str, Any]]:
    events: list[dict[str, Any]] = []
    while len(events) < count:
        frame = ws.receive_json()
        events += frame["payload"]
    return events


def test_create_point_and_polygon_fences(omlox_scene: dict[str, Any]) -> None:
    client = omlox_scene["client"]
    given = str(uuid.uuid4())
    r = client.post(
        "/omlox/v2/fences",
        json={
            "id": given,
            "region": POINT,
            "radius": 2.0,
            "floor": 0,
            "name": "dock",
            "exit_delay": 500,
        },
        headers=ADMIN_HEADERS,
    )
    assert r.status_code == 201, r.text
    validate("Fence", r.json())
    assert r.json()["id"] == given
    assert r.headers["location"] == f"/omlox/v2/fences/{given}"
    assert r.json()["region"] == POINT and r.json()["radius"] == 2.0
    assert r.json()["exit_delay"] == 500
    ring = [[0, 0], [2, 0], [2, 2], [0, 2], [0, 0]]
    r = client.post(
        "/omlox/v2/fences",
        json={"region": {"type": "Polygon", "coordinates": [ring]}, "zone_id": model.zone_id("0")},
        headers=ADMIN_HEADERS,
    )
    assert r.status_code == 201, r.text
    polygon_id = r.json()["id"]
    assert uuid.UUID(polygon_id)
    fences = client.get("/omlox/v2/fences", headers=ADMIN_HEADERS).json()
    validate("Fence", fences, array=True)
    assert {f["id"] for f in fences} == {given, polygon_id}
    validate("Fence", client.get(f"/omlox/v2/fences/{given}", headers=ADMIN_HEADERS).json())
    # The VLP model's view of the same fence: a circular safety zone with its outline.
    zones = {z["name"]: z for z in client.get("/api/v1/zones", headers=ADMIN_HEADERS).json()}
    dock = zones["dock"]
    assert dock["center"] == [5.0, 5.0] and dock["radius_m"] == 2.0
    assert len(dock["polygon"]) == 64
    assert dock["safety_distance_m"] == 1.5  # the server's default distance
    # Rules written back keep the creator's id; a different radius is refused.
    r = client.put(
        f"/omlox/v2/fences/{given}", json={"id": given, "exit_delay": 100}, headers=ADMIN_HEADERS
    )
    assert r.status_code == 204, r.text
    assert (
        client.get(f"/omlox/v2/fences/{given}", headers=ADMIN_HEADERS).json()["exit_delay"] == 100
    )
    r = client.put(f"/omlox/v2/fences/{given}", json={"radius": 3.0}, headers=ADMIN_HEADERS)
    assert r.status_code == 400
    validate("Error", r.json())
    # Delete one, then all.
    assert client.delete(f"/omlox/v2/fences/{given}", headers=ADMIN_HEADERS).status_code == 204
    assert client.get(f"/omlox/v2/fences/{given}", headers=ADMIN_HEADERS).status_code == 404
    assert client.delete(f"/omlox/v2/fences/{given}", headers=ADMIN_HEADERS).status_code == 404
    assert client.delete("/omlox/v2/fences", headers=ADMIN_HEADERS).status_code == 204
    assert client.get("/omlox/v2/fences", headers=ADMIN_HEADERS).json() == []
    assert client.get("/api/v1/zones", headers=ADMIN_HEADERS).json() == []


@pytest.mark.parametrize(
    ("body", "says"),
    [
        ({"region": POINT, "floor": 0}, "radius"),
        ({"region": POINT, "radius": 1.0}, "zone_id or floor"),
        ({"region": POINT, "radius": 1.0, "floor": 7}, "floor 7"),
        ({"region": POINT, "radius": 1.0, "zone_id": "nowhere"}, "zone_id"),
        ({"region": POINT, "radius": -1.0, "floor": 0}, "radius"),
        ({"region": POINT, "radius": 1.0, "floor": 0, "crs": "EPSG:4326"}, "georeferenced"),
        ({"region": {"type": "Polygon", "coordinates": [[[0, 0], [1, 0]]]}, "floor": 0}, "3"),
        (
            {
                "region": {
                    "type": "Polygon",
                    "coordinates": [
                        [[0, 0], [4, 0], [4, 4], [0, 0]],
                        [[1, 1], [2, 1], [2, 2], [1, 1]],
                    ],
                },
                "floor": 0,
            },
            "holes",
        ),
        (
            {"region": {"type": "Point", "coordinates": ["a", 1]}, "radius": 1.0, "floor": 0},
            "coordinates",
        ),
        ({"region": {"type": "LineString", "coordinates": [[0, 0], [1, 1]]}, "floor": 0}, "region"),
        ({"region": POINT, "radius": 1.0, "floor": 0, "id": "not-a-uuid"}, "id"),
        (
            {"region": POINT, "radius": 1.0, "floor": 0, "properties": {"safety_distance_m": 0}},
            "safety",
        ),
    ],
)
def test_create_fence_refusals(
    omlox_scene: dict[str, Any], body: dict[str, Any], says: str
) -> None:
    r = omlox_scene["client"].post("/omlox/v2/fences", json=body, headers=ADMIN_HEADERS)
    assert r.status_code == 400, r.text
    validate("Error", r.json())
    assert says in r.json()["message"], r.json()


def test_create_fence_needs_admin_and_a_free_id_and_name(omlox_scene: dict[str, Any]) -> None:
    client = omlox_scene["client"]
    body = {"region": POINT, "radius": 1.0, "floor": 0, "name": "dock", "id": str(uuid.uuid4())}
    r = client.post("/omlox/v2/fences", json=body, headers=omlox_scene["robot_headers"])
    assert r.status_code == 403
    assert client.post("/omlox/v2/fences", json=body).status_code == 401
    assert client.post("/omlox/v2/fences", json=body, headers=ADMIN_HEADERS).status_code == 201
    again = client.post("/omlox/v2/fences", json=body, headers=ADMIN_HEADERS)
    assert again.status_code == 400 and "id" in again.json()["message"]
    renamed = body | {"id": str(uuid.uuid4())}
    same_name = client.post("/omlox/v2/fences", json=renamed, headers=ADMIN_HEADERS)
    assert same_name.status_code == 400 and "name" in same_name.json()["message"]


def test_fence_in_wgs84_on_a_georeferenced_floor(omlox_scene: dict[str, Any]) -> None:
    client = omlox_scene["client"]
    zid = model.zone_id("0")
    gcps = [[8.0, 48.0], [0.0, 0.0], [8.001, 48.0], [74.4, 0.0], [8.0, 48.001], [0.0, 111.2]]
    r = client.put(
        f"/omlox/v2/zones/{zid}",
        json={"id": zid, "type": "vlp", "ground_control_points": gcps},
        headers=ADMIN_HEADERS,
    )
    assert r.status_code == 204, r.text
    r = client.post(
        "/omlox/v2/fences",
        json={
            "region": {"type": "Point", "coordinates": [8.0, 48.0]},
            "radius": 1.0,
            "zone_id": zid,
            "crs": "EPSG:4326",
        },
        headers=ADMIN_HEADERS,
    )
    assert r.status_code == 201, r.text
    x, y = r.json()["region"]["coordinates"]
    assert abs(x) < 0.05 and abs(y) < 0.05  # the ground control point at the local origin
    fid = r.json()["id"]
    # Served back in WGS84, and as a GeoJSON Feature.
    got = client.get(f"/omlox/v2/fences/{fid}?crs=EPSG:4326", headers=ADMIN_HEADERS).json()
    validate("Fence", got)
    assert got["crs"] == "EPSG:4326" and got["radius"] == 1.0
    assert got["region"]["coordinates"] == pytest.approx([8.0, 48.0], abs=1e-6)
    listed = client.get("/omlox/v2/fences?crs=EPSG:4326", headers=ADMIN_HEADERS).json()
    assert [f["id"] for f in listed] == [fid]
    feature = client.get(f"/omlox/v2/fences/{fid}?geojson=true", headers=ADMIN_HEADERS).json()
    assert feature["type"] == "Feature" and feature["geometry"]["type"] == "Point"
    assert feature["properties"]["id"] == fid


def test_fence_in_wgs84_needs_a_georeferenced_floor(omlox_scene: dict[str, Any]) -> None:
    client = omlox_scene["client"]
    r = client.post(
        "/omlox/v2/fences",
        json={"region": POINT, "radius": 1.0, "floor": 0},
        headers=ADMIN_HEADERS,
    )
    fid = r.json()["id"]
    one = client.get(f"/omlox/v2/fences/{fid}?crs=EPSG:4326", headers=ADMIN_HEADERS)
    assert one.status_code == 400 and "georeferenced" in one.json()["message"]
    assert client.get("/omlox/v2/fences?crs=EPSG:4326", headers=ADMIN_HEADERS).json() == []


def test_circle_fence_events(omlox_scene: dict[str, Any]) -> None:
    client, robot = omlox_scene["client"], omlox_scene["robot"]
    r = client.post(
        "/omlox/v2/fences",
        json={"region": POINT, "radius": 1.0, "floor": 0},
        headers=ADMIN_HEADERS,
    )
    fid = r.json()["id"]
    t0 = time.time() - 10.0
    with client.websocket_connect(f"/omlox/v2/ws/socket?token={ADMIN}") as ws:
        ws.send_json({"event": "subscribe", "topic": "fence_events"})
        validate("WebsocketSubscriptionResponse", ws.receive_json())
        # Along y = 5 from x = 3: inside from x = 4.0 (1 m from the centre), out past x = 6.
        for i, x in enumerate([3.0, 3.5, 3.9, 4.1, 5.0, 5.9, 6.1, 7.0]):
            _put(client, robot, x, 5.0, t0 + 0.2 * i)
        events = _fence_events(ws, 2)
    validate("FenceEvent", events, array=True)
    assert [(e["event_type"], e["fence_id"]) for e in events] == [
        ("region_entry", fid),
        ("region_exit", fid),
    ]
    stored = client.get(f"/omlox/v2/fences/{fid}/events", headers=ADMIN_HEADERS)
    assert stored.status_code == 200


def test_task_area_follows_its_target(omlox_scene: dict[str, Any]) -> None:
    client, robot, person = omlox_scene["client"], omlox_scene["robot"], omlox_scene["person"]
    t0 = time.time() - 10.0
    _put(client, person, 8.0, 2.0, t0, provider_id="ble-tag-9")
    _put(client, robot, 1.0, 2.0, t0)
    r = client.post(
        "/api/v1/tasks",
        json={"robot": robot, "target_agent": person, "arrive_tolerance_m": 0.6},
        headers=ADMIN_HEADERS,
    )
    assert r.status_code == 201, r.text
    task_id = r.json()["id"]
    fid = model.task_fence_id(task_id)

    def area() -> dict[str, Any] | None:
        fences = client.get("/omlox/v2/fences", headers=ADMIN_HEADERS).json()
        return next((f for f in fences if f["id"] == fid), None)

    deadline = time.monotonic() + 5.0
    while area() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    fence = area()
    assert fence is not None, "the task's area never appeared"
    validate("Fence", fence)
    assert fence["region"]["coordinates"] == [8.0, 2.0] and fence["radius"] == 0.6
    assert fence["properties"]["vlp_task_id"] == task_id
    assert fence["properties"]["vlp_target"] == model.trackable_id(person)
    r = client.put(f"/omlox/v2/fences/{fid}", json={"exit_delay": 1}, headers=ADMIN_HEADERS)
    assert r.status_code == 400 and "task" in r.json()["message"]
    assert client.delete(f"/omlox/v2/fences/{fid}", headers=ADMIN_HEADERS).status_code == 400

    with client.websocket_connect(f"/omlox/v2/ws/socket?token={ADMIN}") as ws:
        ws.send_json({"event": "subscribe", "topic": "fence_events"})
        validate("WebsocketSubscriptionResponse", ws.receive_json())
        # The person walks west to x = 6; the area moves with her (she is never "in" it).
        for i in range(1, 5):
            _put(client, person, 8.0 - 0.5 * i, 2.0, t0 + 0.2 * i, provider_id="ble-tag-9")
        moved = area()
        assert moved is not None
        cx, cy = moved["region"]["coordinates"]
        assert cx == pytest.approx(6.0, abs=0.3) and cy == pytest.approx(2.0, abs=0.05)
        # The robot drives to 0.3 m short of where she is now, and stays.
        for i, x in enumerate([3.0, 4.5, cx - 0.3, cx - 0.3, cx - 0.3], start=5):
            _put(client, robot, x, 2.0, t0 + 0.2 * i)
        events = _fence_events(ws, 1)
        validate("FenceEvent", events, array=True)
        entry = events[0]
        assert (entry["event_type"], entry["fence_id"]) == ("region_entry", fid)
        assert entry["trackable_id"] == model.trackable_id(robot)
        # Arrived: the task is done, and its area closes with the robot's exit.
        events += _fence_events(ws, 2 - len(events)) if len(events) < 2 else []
    assert [(e["event_type"], e["trackable_id"]) for e in events[:2]] == [
        ("region_entry", model.trackable_id(robot)),
        ("region_exit", model.trackable_id(robot)),
    ]
    assert area() is None
    assert client.get(f"/api/v1/tasks/{task_id}", headers=ADMIN_HEADERS).json()["status"] == "done"
