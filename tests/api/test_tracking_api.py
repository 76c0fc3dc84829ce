"""Tracks, statuses, proximity, rendezvous and history through the API."""

from __future__ import annotations

import csv
import io
import json
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.core.config import Settings
from app.positioning.geometry import Pose, gravity_in_camera
from tests.api.test_observations import LAMPS, sightings
from tests.conftest import ADMIN, ADMIN_HEADERS, create_agent, create_lamps, make_client

H = ADMIN_HEADERS


@pytest.fixture
def live(settings: Settings) -> Iterator[TestClient]:
    fast = settings.model_copy(
        update={
            "coop_period_s": 0.05,
            "degraded_after_s": 0.4,
            "lost_after_s": 1.0,
            "safety_distance_m": 0.5,
            "clear_distance_m": 0.8,
        }
    )
    with make_client(fast) as client:
        create_lamps(client, LAMPS)
        yield client


def _post(
    client: TestClient,
    agent_id: int,
    headers: dict[str, str],
    x: float,
    y: float,
    ts: float,
    **extra: Any,
) -> Any:
    pose = Pose.from_ypr(x, y, 0.2)
    body = {"ts": ts, "lamps": sightings(pose, noise=0.3), **extra}
    return client.post(f"/api/v1/agents/{agent_id}/observations", json=body, headers=headers)


def _wait(predicate: Callable[[], Any], timeout: float = 5.0) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError("condition not met in time")


def test_track_fuses_fixes_and_coasts_on_odometry(live: TestClient) -> None:
    agent_id, headers = create_agent(live, height_m=0.2)
    t0 = time.time()
    for i in range(20):
        r = _post(
            live,
            agent_id,
            headers,
            0.3 + 0.05 * i,
            0.6,
            t0 + 0.1 * i,
            odometry={"v": 0.5, "omega": 0.0},
        )
        assert r.status_code == 200, r.text
    track = r.json()["track"]
    assert track["fix"]["accepted"] and track["status"] == "ok"
    assert track["speed_mps"] == pytest.approx(0.5, abs=0.15)
    got = live.get(f"/api/v1/agents/{agent_id}/track", headers=H).json()
    assert {"ellipse", "velocity", "accuracy_m", "status"} <= got.keys()
    acc_before = track["accuracy_m"]
    # Lamps out of sight: odometry alone moves the track on, with growing uncertainty.
    r = live.post(
        f"/api/v1/agents/{agent_id}/observations",
        headers=headers,
        json={"ts": t0 + 2.5, "lamps": [], "odometry": {"v": 0.5, "omega": 0.0}},
    )
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["method"] == "odometry" and out["pose"] is None
    assert out["fix_error"]["reason"] in ("too_few_lamps", "missing_gravity")
    assert out["track"]["accuracy_m"] > acc_before
    assert out["track"]["x"] == pytest.approx(0.3 + 0.05 * 19 + 0.5 * 0.6, abs=0.1)


def test_outlier_fixes_are_gated_and_reported(live: TestClient) -> None:
    agent_id, headers = create_agent(live, height_m=0.2)
    t0 = time.time()
    for i in range(15):
        _post(live, agent_id, headers, 0.6, 0.6, t0 + 0.1 * i, odometry={"v": 0.0, "omega": 0.0})
    r = _post(live, agent_id, headers, 1.2, 0.6, t0 + 1.55, odometry={"v": 0.0, "omega": 0.0})
    track = r.json()["track"]
    assert track["fix"]["accepted"] is False and track["fix"]["reason"] == "gated"
    assert track["x"] == pytest.approx(0.6, abs=0.05)  # the fused track did not jump
    assert r.json()["pose"]["x"] == pytest.approx(1.2, abs=0.05)  # the raw fix is reported


def test_status_changes_are_streamed(live: TestClient) -> None:
    agent_id, headers = create_agent(live, height_m=0.2)
    with live.websocket_connect(f"/ws/v1/positions?token={ADMIN}") as ws:
        ws.receive_json()
        _post(live, agent_id, headers, 0.6, 0.6, time.time())
        seen = []
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and "lost" not in seen:
            msg = ws.receive_json()
            if msg["type"] == "status":
                seen.append(msg["data"]["status"])
        assert seen[:2] == ["degraded", "lost"]


def _phone(client: TestClient, name: str = "worker") -> tuple[int, dict[str, str]]:
    return create_agent(client, name, kind="phone", height_m=0.2)


def test_proximity_raised_and_cleared_with_hysteresis(live: TestClient) -> None:
    robot_id, robot = create_agent(live, "robot-a", height_m=0.2)
    phone_id, phone = _phone(live)
    level = gravity_in_camera(np.eye(3)).tolist()
    t = time.time()
    _post(live, robot_id, robot, 0.3, 0.6, t)
    _post(live, phone_id, phone, 0.6, 0.6, t, gravity_cam=level)  # 0.3 m apart: too close
    raised = _wait(lambda: live.get("/api/v1/events?kind=proximity", headers=H).json())
    assert raised[0]["data"]["type"] == "proximity"
    assert raised[0]["data"]["robot_id"] == robot_id and raised[0]["data"]["person_id"] == phone_id
    _post(live, phone_id, phone, 0.95, 0.6, t + 5, gravity_cam=level)  # 0.65 m: in the band
    time.sleep(0.3)
    assert len(live.get("/api/v1/events?kind=proximity", headers=H).json()) == 1
    for i in range(5):  # walk away: the track follows and the alert clears
        _post(live, phone_id, phone, 1.3, 0.6, t + 10 + 0.2 * i, gravity_cam=level)
    events = _wait(
        lambda: (
            (e := live.get("/api/v1/events?kind=proximity", headers=H).json()) and len(e) == 2 and e
        )
    )
    assert events[0]["data"]["type"] == "proximity_cleared"


def test_zones_crud_and_validation(live: TestClient) -> None:
    body = {
        "name": "dock",
        "floor": "0",
        "polygon": [[0, 0], [1, 0], [1, 1]],
        "safety_distance_m": 2.0,
    }
    r = live.post("/api/v1/zones", json=body, headers=H)
    assert r.status_code == 201, r.text
    assert live.post("/api/v1/zones", json=body, headers=H).status_code == 409
    bad = body | {"name": "x", "polygon": [[0, 0], [1, 1]]}
    assert live.post("/api/v1/zones", json=bad, headers=H).status_code == 422
    assert [z["name"] for z in live.get("/api/v1/zones", headers=H).json()] == ["dock"]
    assert live.delete(f"/api/v1/zones/{r.json()['id']}", headers=H).status_code == 204


def test_circular_zone(live: TestClient) -> None:
    body = {"name": "bay", "floor": "0", "center": [2, 1], "radius_m": 1.5, "safety_distance_m": 2}
    r = live.post("/api/v1/zones", json=body, headers=H)
    assert r.status_code == 201, r.text
    got = r.json()
    assert got["center"] == [2, 1] and got["radius_m"] == 1.5
    assert len(got["polygon"]) == 64  # the outline a map draws
    assert live.get("/api/v1/zones", headers=H).json() == [got]
    for bad, says in (
        (body | {"name": "a", "radius_m": None}, "radius_m"),
        (body | {"name": "b", "radius_m": 0}, "radius_m"),
        (body | {"name": "c", "polygon": [[0, 0], [1, 0], [1, 1]]}, "not a polygon"),
        ({k: v for k, v in body.items() if k != "center"} | {"name": "d"}, "center"),
    ):
        r = live.post("/api/v1/zones", json=bad, headers=H)
        assert r.status_code == 422, (bad, r.text)
        assert says in r.text, r.text


def test_rendezvous_follows_the_person_and_finishes(live: TestClient) -> None:
    robot_id, robot = create_agent(live, "robot-b", height_m=0.2)
    phone_id, phone = _phone(live, "picker")
    level = gravity_in_camera(np.eye(3)).tolist()
    t = time.time()
    _post(live, robot_id, robot, 0.1, 0.1, t)
    _post(live, phone_id, phone, 1.2, 1.2, t, gravity_cam=level)
    r = live.post("/api/v1/tasks", json={"robot": robot_id, "target_agent": phone_id}, headers=H)
    assert r.status_code == 201, r.text
    task_id = r.json()["id"]
    assert (
        live.post(
            "/api/v1/tasks", json={"robot": robot_id, "target_agent": phone_id}, headers=H
        ).status_code
        == 409
    )
    goal = _wait(
        lambda: (
            (g := live.get(f"/api/v1/agents/{robot_id}/goal", headers=robot).json()).get("goal")
            and g
        )
    )
    assert goal["goal"]["x"] == pytest.approx(1.2, abs=0.1)
    for i in range(1, 11):  # the robot drives toward the person, who moves a little
        _post(live, phone_id, phone, 1.2, 1.1, t + 0.2 * i, gravity_cam=level)
        _post(live, robot_id, robot, 0.1 + 0.1 * i, 0.1 + 0.09 * i, t + 0.2 * i)
        time.sleep(0.06)
    done = _wait(lambda: live.get(f"/api/v1/tasks/{task_id}", headers=H).json()["status"] == "done")
    assert done
    assert live.get(f"/api/v1/agents/{robot_id}/goal", headers=robot).status_code == 404
    kinds = [e["data"]["type"] for e in live.get("/api/v1/events?kind=task", headers=H).json()]
    assert kinds == ["task_done"]


def test_history_formats_and_filters(live: TestClient) -> None:
    agent_id, headers = create_agent(live, height_m=0.2)
    t0 = 1_800_000_000.0
    for i in range(5):
        _post(live, agent_id, headers, 0.5 + 0.02 * i, 0.6, t0 + i)
    url = f"/api/v1/agents/{agent_id}/history"
    rows = _wait(lambda: (r := live.get(url, headers=H).json()) and len(r) == 5 and r)
    assert rows[0]["fix_x"] == pytest.approx(0.5, abs=0.02) and rows[0]["status"]
    part = live.get(url, params={"from": t0 + 1, "to": "2027-01-15T08:00:03Z"}, headers=H).json()
    assert [r["ts"] for r in part] == [t0 + 1, t0 + 2, t0 + 3]
    text = live.get(url, params={"format": "csv"}, headers=H).text
    assert len(list(csv.DictReader(io.StringIO(text)))) == 5
    geo = json.loads(live.get(url, params={"format": "geojson"}, headers=H).text)
    assert geo["features"][0]["geometry"]["type"] == "LineString"
    assert live.get(url, params={"from": t0 + 3, "to": t0}, headers=H).status_code == 422
    assert live.get(url, params={"format": "xml"}, headers=H).status_code == 422
    _, other = create_agent(live, "other")
    assert live.get(url, headers=other).status_code == 403
    assert live.get(url, headers=headers).status_code == 200


def test_track_route_reads_trackers_on_the_event_loop() -> None:
    # Trackers are updated on the event loop; a sync route would read them from a worker
    # thread, possibly between a filter's state and covariance updates.
    import inspect

    from app.api.routes.coop import get_track

    assert inspect.iscoroutinefunction(get_track)
