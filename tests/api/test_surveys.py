"""Surveys end to end: samples in, proposed map, atomic audited apply with anchors."""

from __future__ import annotations

import time
import tracemalloc
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.db.models import Survey
from app.positioning.calibration.survey import CalibrationConfig
from app.positioning.synth.survey import (
    SurveyNoise,
    paper_fdma_lamps,
    rpi_bed_lamps,
    rpi_camera,
    simulate_survey,
    stop_and_go_route,
    stops_route,
    warehouse_itf_lamps,
)
from app.services import surveys as surveys_service
from tests.conftest import ADMIN_HEADERS, create_agent, create_lamps

H = ADMIN_HEADERS
CAM = rpi_camera()
CAMERA = {
    "width": CAM.width,
    "height": CAM.height,
    "fx": CAM.fx,
    "fy": CAM.fy,
    "cx": CAM.cx,
    "cy": CAM.cy,
    "dist": list(CAM.dist),
}


def _sample_json(sample: Any) -> dict[str, Any]:
    x, y, z, yaw = sample.pose
    pose: dict[str, Any] = {"x": x, "y": y, "z": z, "yaw_deg": yaw}
    if sample.pose_cov is not None:
        pose["cov"] = np.asarray(sample.pose_cov).tolist()
    return {
        "ts": sample.ts,
        "pose": pose,
        "detections": [
            {
                k: v
                for k, v in (
                    ("uid", d.uid),
                    ("frequency_hz", d.frequency_hz),
                    ("u", d.u),
                    ("v", d.v),
                )
                if v is not None
            }
            for d in sample.detections
        ],
    }


def _drive(
    client: TestClient, lamps: list[Any], bounds: tuple[float, ...], floor: str, **create: Any
) -> tuple[int, Any, dict[str, str]]:
    agent_id, headers = create_agent(client, "surveyor", camera=CAMERA)
    sim = simulate_survey(lamps, CAM, stop_and_go_route(bounds), rng=1)
    r = client.post(
        "/api/v1/surveys", json={"agent_id": agent_id, "floor": floor, **create}, headers=H
    )
    assert r.status_code == 201, r.text
    survey_id = r.json()["id"]
    body = [_sample_json(s) for s in sim.samples]
    for i in range(0, len(body), 400):
        r = client.post(
            f"/api/v1/surveys/{survey_id}/samples",
            json={"samples": body[i : i + 400]},
            headers=headers,
        )
        assert r.status_code == 200, r.text
    return survey_id, sim, headers


def test_fdma_survey_recovers_the_lamps_and_applies(client: TestClient) -> None:
    survey_id, sim, _ = _drive(
        client, paper_fdma_lamps(), (-0.3, -0.3, 1.9, 1.8), "B", lamp_height_m=1.5
    )
    r = client.post(f"/api/v1/surveys/{survey_id}/solve", headers=H)
    assert r.status_code == 200, r.text
    proposed = r.json()
    assert proposed["status"] == "solved" and len(proposed["lamps"]) == 4
    truth = {round(lp.frequency_hz): lp.position for lp in sim.lamps_map}
    for lamp in proposed["lamps"]:
        f = min(truth, key=lambda t: abs(t - lamp["frequency_hz"]))
        assert abs(f - lamp["frequency_hz"]) < 30
        assert np.hypot(lamp["x"] - truth[f][0], lamp["y"] - truth[f][1]) < 0.05
    r = client.post(f"/api/v1/surveys/{survey_id}/apply", json={}, headers=H)
    assert r.status_code == 200, r.text
    assert {a["action"] for a in r.json()["applied"]} == {"created"}
    lamps = client.get("/api/v1/lamps?floor=B", headers=H).json()
    assert len(lamps) == 4 and all(lp["frequency_hz"] for lp in lamps)
    audit = client.get("/api/v1/audit?action=survey.apply", headers=H).json()
    assert len(audit) == 4 and all(e["before"] is None for e in audit)
    assert client.post(f"/api/v1/surveys/{survey_id}/apply", json={}, headers=H).status_code == 409


def test_itf_survey_aligned_to_anchor_lamps(client: TestClient) -> None:
    lamps = warehouse_itf_lamps(nx=3, ny=2, spacing_m=1.5, height_m=2.5)
    registry = [
        {
            "uid": lp.uid,
            "x": float(lp.position[0]) + 10.0,
            "y": float(lp.position[1]) + 5.0,
            "z": 2.5,
            "floor": "W",
        }
        for lp in lamps
    ]
    create_lamps(client, registry[:2])  # only the anchors are known
    survey_id, _, _ = _drive(client, lamps, (-0.5, -0.5, 3.5, 2.0), "W", lamp_height_m=2.5)
    solved = client.post(f"/api/v1/surveys/{survey_id}/solve", headers=H).json()
    assert len(solved["lamps"]) == 6
    assert {lp["registry_uid"] for lp in solved["lamps"]} >= {"1001", "1002"}
    r = client.post(
        f"/api/v1/surveys/{survey_id}/apply", json={"anchors": ["1001", "1002"]}, headers=H
    )
    assert r.status_code == 200, r.text
    assert r.json()["alignment"]["rms_m"] < 0.05
    got = {lp["uid"]: lp for lp in client.get("/api/v1/lamps?floor=W", headers=H).json()}
    assert len(got) == 6
    for want in registry:
        assert np.hypot(got[want["uid"]]["x"] - want["x"], got[want["uid"]]["y"] - want["y"]) < 0.05


def test_apply_is_atomic_when_a_lamp_would_collide(client: TestClient) -> None:
    lamps = warehouse_itf_lamps(nx=2, ny=1, spacing_m=1.5, height_m=2.5)
    survey_id, _, _ = _drive(client, lamps, (-0.5, -0.5, 2.0, 0.5), "W", lamp_height_m=2.5)
    client.post(f"/api/v1/surveys/{survey_id}/solve", headers=H)
    proposed = client.get(f"/api/v1/surveys/{survey_id}", headers=H).json()["lamps"]
    second = next(lp for lp in proposed if lp["uid"] == "1002")
    create_lamps(
        client,
        [
            {
                "uid": "0500",
                "x": second["x"] + 0.01,
                "y": second["y"],
                "z": second["z"],
                "floor": "W",
            }
        ],
    )
    before = client.get("/api/v1/lamps/export?format=json", headers=H).json()
    r = client.post(f"/api/v1/surveys/{survey_id}/apply", json={}, headers=H)
    assert r.status_code == 409 and "nothing changed" in r.text
    assert client.get("/api/v1/lamps/export?format=json", headers=H).json() == before
    assert client.get("/api/v1/audit?action=survey.apply", headers=H).json() == []


@pytest.mark.parametrize(
    "sample",
    [
        {"ts": 1, "pose": {"x": 0, "y": 0, "z": 0.2}, "detections": []},
        {
            "ts": 1,
            "pose": {"x": 0, "y": 0, "z": 0.2, "yaw_deg": 0},
            "detections": [{"u": 1, "v": 2}],
        },
        {"ts": 1, "pose": {"x": "NaN", "y": 0, "z": 0.2, "yaw_deg": 0}, "detections": []},
        {"ts": 1, "pose": {"x": 0, "y": 0, "z": 0.2, "yaw_deg": 0, "cov": [[1]]}, "detections": []},
        {"samples": []},
    ],
)
def test_bad_samples_are_422(client: TestClient, sample: dict[str, Any]) -> None:
    agent_id, headers = create_agent(client, "r", camera=CAMERA)
    survey_id = client.post("/api/v1/surveys", json={"agent_id": agent_id}, headers=H).json()["id"]
    r = client.post(f"/api/v1/surveys/{survey_id}/samples", json=sample, headers=headers)
    assert r.status_code == 422


def test_survey_rules(client: TestClient) -> None:
    phone_id, _ = create_agent(client, "p", kind="phone", camera=CAMERA)
    assert client.post("/api/v1/surveys", json={"agent_id": phone_id}, headers=H).status_code == 422
    assert client.post("/api/v1/surveys", json={"agent_id": 999}, headers=H).status_code == 404
    robot_id, robot = create_agent(client, "r", camera=CAMERA)
    _, other = create_agent(client, "r2", camera=CAMERA)
    survey_id = client.post("/api/v1/surveys", json={"agent_id": robot_id}, headers=H).json()["id"]
    sample = {"ts": 1, "pose": {"x": 0, "y": 0, "z": 0.2, "yaw_deg": 0}, "detections": []}
    assert (
        client.post(f"/api/v1/surveys/{survey_id}/samples", json=sample, headers=other).status_code
        == 403
    )
    assert client.post(f"/api/v1/surveys/{survey_id}/solve", headers=robot).status_code == 403
    assert client.post(f"/api/v1/surveys/{survey_id}/solve", headers=H).status_code == 422
    assert client.post(f"/api/v1/surveys/{survey_id}/apply", json={}, headers=H).status_code == 409


HOSTILE_UID = "<iframe onload=import('//a.bc')>"  # 32 characters: the payload


@pytest.mark.parametrize("uid", [HOSTILE_UID, "<b>1</b>", "01 01", "a/b", "l\u00e4mp", "x" * 33])
def test_detection_uids_are_registry_uids(client: TestClient, uid: str) -> None:
    """A detection's uid is refused unless the registry could store it as a lamp uid."""
    agent_id, headers = create_agent(client, "r", camera=CAMERA)
    survey_id = client.post("/api/v1/surveys", json={"agent_id": agent_id}, headers=H).json()["id"]

    def post(uid: str) -> int:
        sample = {
            "ts": 1,
            "pose": {"x": 0, "y": 0, "z": 0.2, "yaw_deg": 0},
            "detections": [{"uid": uid, "u": 1, "v": 2}],
        }
        url = f"/api/v1/surveys/{survey_id}/samples"
        return client.post(url, json=sample, headers=headers).status_code

    assert post(uid) == 422
    assert post("0101") == 200 and post("F-1_a") == 200


def _proposed(
    uid: str | None, x: float, y: float, z: float = 3.0, frequency_hz: float | None = None
) -> dict[str, Any]:
    return {
        "key": uid if uid is not None else f"f{round(frequency_hz or 0)}",
        "uid": uid,
        "frequency_hz": frequency_hz,
        "x": x,
        "y": y,
        "z": z,
        "observations": 5,
        "spread_m": 0.01,
    }


def _solved_survey(client: TestClient, floor: str, lamps: list[dict[str, Any]]) -> int:
    """A survey of ``floor`` stored as solved with these proposed lamps, as a survey solved
    before a rule existed would be (the pipeline itself is tested above)."""
    agent_id, _ = create_agent(client, "r-solved", camera=CAMERA)
    r = client.post("/api/v1/surveys", json={"agent_id": agent_id, "floor": floor}, headers=H)
    survey_id = int(r.json()["id"])
    state = client.app.state.vlp  # type: ignore[attr-defined]
    with state.session_factory() as session:
        survey = session.get(Survey, survey_id)
        survey.result = {"lamps": lamps, "dropped": [], "stats": {}, "warnings": []}
        survey.status = "solved"
        session.commit()
    return survey_id


@pytest.mark.parametrize(
    "bad",
    [
        _proposed(HOSTILE_UID, 1.0, 1.0, frequency_hz=2000.0),  # not a registry uid
        _proposed("ABC", 1.0, 1.0),  # an ITF lamp (no frequency) needs a 4-digit uid
        _proposed("0043", 2e5, 1.0),  # outside the registry's bounds
        _proposed("0042", 2e5, 1.0),  # would move registry lamp 0042 outside the bounds
    ],
    ids=["hostile-uid", "itf-uid", "new-out-of-bounds", "moved-out-of-bounds"],
)
def test_apply_with_an_invalid_proposed_lamp_is_422_and_changes_nothing(
    client: TestClient, bad: dict[str, Any]
) -> None:
    create_lamps(client, [{"uid": "0042", "x": 5.0, "y": 5.0, "z": 3.0, "floor": "V"}])
    survey_id = _solved_survey(client, "V", [_proposed("0041", 0.0, 0.0), bad])
    before = client.get("/api/v1/lamps/export?format=json", headers=H).json()
    r = client.post(f"/api/v1/surveys/{survey_id}/apply", json={}, headers=H)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert bad["key"] in detail["message"] and "nothing changed" in detail["message"]
    assert [e["key"] for e in detail["lamps"]] == [bad["key"]]
    assert client.get("/api/v1/lamps/export?format=json", headers=H).json() == before
    assert client.get("/api/v1/audit?action=survey.apply", headers=H).json() == []
    assert client.get(f"/api/v1/surveys/{survey_id}", headers=H).json()["status"] == "solved"
    # Rejecting the invalid lamp applies the rest.
    r = client.post(f"/api/v1/surveys/{survey_id}/apply", json={"accept": ["0041"]}, headers=H)
    assert r.status_code == 200, r.text


def test_apply_refuses_a_lamp_at_the_very_place_of_another(client: TestClient) -> None:
    create_lamps(
        client,
        [
            {"uid": "0042", "x": 5.0, "y": 5.0, "z": 3.0, "floor": "V"},
            {"uid": "0044", "x": 9.0, "y": 5.0, "z": 3.0, "floor": "V"},
        ],
    )
    survey_id = _solved_survey(client, "V", [_proposed("0043", 5.0, 5.0)])
    r = client.post(f"/api/v1/surveys/{survey_id}/apply", json={}, headers=H)
    assert r.status_code == 409 and "'0042' and '0043' would be 0.0 cm apart" in r.text


def test_apply_on_a_floor_of_6000_lamps_has_bounded_memory(client: TestClient) -> None:
    """The spacing check of every lamp of the floor was a pairwise distance matrix: 6,009
    lamps took +2.2 GB. Now a k-d tree; the whole apply stays under 100 MB traced."""
    n = 6000
    side = 80  # 80 x 75 grid, 0.5 m apart
    registry = [
        {"uid": f"{i:04d}", "x": 0.5 * (i % side), "y": 0.5 * (i // side), "z": 3.0, "floor": "big"}
        for i in range(n)
    ]
    create_lamps(client, registry)
    moved = [_proposed(f"{i:04d}", 0.5 * (i % side) + 0.01, 0.5 * (i // side)) for i in range(6)]
    new = [_proposed(f"{6000 + i}", 0.5 * i + 0.25, -1.0) for i in range(9)]
    survey_id = _solved_survey(client, "big", moved + new)
    tracemalloc.start()
    try:
        start = time.perf_counter()
        r = client.post(f"/api/v1/surveys/{survey_id}/apply", json={}, headers=H)
        elapsed = time.perf_counter() - start
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert r.status_code == 200, r.text
    assert sorted(a["action"] for a in r.json()["applied"]) == ["created"] * 9 + ["updated"] * 6
    assert len(client.get("/api/v1/lamps?floor=big", headers=H).json()) == n + 9
    assert peak < 100 * 2**20, f"peak {peak / 2**20:.0f} MiB"
    assert elapsed < 10, f"{elapsed:.1f} s"


def _post_samples(client: TestClient, sim: Any, headers: dict[str, str], **create: Any) -> int:
    agent_id = create.pop("agent_id")
    r = client.post("/api/v1/surveys", json={"agent_id": agent_id, **create}, headers=H)
    assert r.status_code == 201, r.text
    survey_id = int(r.json()["id"])
    body = [_sample_json(s) for s in sim.samples]
    for i in range(0, len(body), 400):
        r = client.post(
            f"/api/v1/surveys/{survey_id}/samples",
            json={"samples": body[i : i + 400]},
            headers=headers,
        )
        assert r.status_code == 200, r.text
    return survey_id


def _bed(stops: np.ndarray | None = None, seed: int = 1) -> Any:
    bed = rpi_bed_lamps()
    where = np.array([lp.position[:2] for lp in bed]) if stops is None else stops
    noise = SurveyNoise(pose_sigma_m=0.02, yaw_sigma_deg=1.0, pixel_sigma=0.5)
    return simulate_survey(
        bed, CAM, stops_route(where), camera_height_m=0.15, noise=noise, rng=seed
    )


def test_rpi_bed_with_only_the_agent_finds_nine_lamps(client: TestClient) -> None:
    """The issue's case: `POST /surveys {"agent_id"}` with its defaults on the Raspberry Pi
    paper's bed gave 3 of 9 lamps at 3.90 m."""
    agent_id, headers = create_agent(client, "bed-robot", camera=CAMERA)
    sim = _bed()
    survey_id = _post_samples(client, sim, headers, agent_id=agent_id)
    r = client.post(f"/api/v1/surveys/{survey_id}/solve", headers=H)
    assert r.status_code == 200, r.text
    out = r.json()
    truth = {lp.uid: lp.position for lp in sim.lamps_map}
    assert sorted(lp["uid"] for lp in out["lamps"]) == sorted(truth)
    for lamp in out["lamps"]:
        assert abs(lamp["z"] - 2.04) < 0.02
        assert np.hypot(lamp["x"] - truth[lamp["uid"]][0], lamp["y"] - truth[lamp["uid"]][1]) < 0.03
        assert lamp["observations"] > 0 and lamp["spread_m"] < 0.05
        assert len(lamp["sigma_m"]) == 3 and np.array(lamp["cov"]).shape == (3, 3)
        assert lamp["height_from"] == "parallax"
    assert out["warnings"] == []


def test_single_stop_survey_is_warned(client: TestClient) -> None:
    agent_id, headers = create_agent(client, "one-stop", camera=CAMERA)
    sim = _bed(np.zeros((1, 2)))
    survey_id = _post_samples(client, sim, headers, agent_id=agent_id)
    r = client.post(f"/api/v1/surveys/{survey_id}/solve", headers=H)
    assert r.status_code == 422 and "lamp_height_m" in r.text
    survey_id = _post_samples(client, sim, headers, agent_id=agent_id, lamp_height_m=2.04)
    out = client.post(f"/api/v1/surveys/{survey_id}/solve", headers=H).json()
    assert len(out["lamps"]) == 9
    assert len([w for w in out["warnings"] if "single place" in w]) == 9


SOLVE_SETTINGS: dict[str, Any] = {
    "pose_correlation_s": 30.0,
    "pose_jitter_share": 0.25,
    "pose_sync_s": 0.0,
    "pose_model": "random_walk",
    "pixel_sigma": 0.8,
    "estimate_pixel_sigma": False,
    "default_pose_sigma": [0.03, 0.03, 0.01, 2.0],
    "tilt_sigma_deg": 0.3,
    "min_detect_ratio": 0.3,
    "min_ray_spread_deg": 4.0,
    "frequency_bandwidth_hz": 50.0,
    "max_iterations": 40,
}


def test_solve_settings_reach_the_solver_and_are_kept(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The solve request's settings go into the pipeline's CalibrationConfig, are stored in the
    survey's config (a later solve without a body keeps them), and null puts back a default."""
    seen: list[CalibrationConfig] = []
    real = surveys_service.calibrate_survey

    def spy(samples: Any, camera: Any, config: CalibrationConfig) -> Any:
        seen.append(config)
        return real(samples, camera, config)

    monkeypatch.setattr(surveys_service, "calibrate_survey", spy)
    agent_id, headers = create_agent(client, "bed-settings", camera=CAMERA)
    survey_id = _post_samples(client, _bed(), headers, agent_id=agent_id)
    url = f"/api/v1/surveys/{survey_id}/solve"
    r = client.post(url, headers=H)
    assert r.status_code == 200, r.text
    assert seen[-1] == CalibrationConfig(min_observations=2, min_frequency_spacing_hz=100.0)
    r = client.post(url, json=SOLVE_SETTINGS, headers=H)
    assert r.status_code == 200, r.text
    out = r.json()
    cfg = seen[-1]
    for key, value in SOLVE_SETTINGS.items():
        got = getattr(cfg, key)
        assert (list(got) if isinstance(got, tuple) else got) == value, key
        assert out["config"][key] == value, key
    assert out["stats"]["pixel_sigma"] == 0.8 and out["stats"]["pixel_sigma_estimated"] is False
    assert out["stats"]["pose_model"] == "random_walk"
    assert len(out["lamps"]) == 9
    # a solve without a body keeps them; one setting changed, the rest kept; null: default
    r = client.post(url, json={"pose_sync_s": 0.05, "pose_correlation_s": None}, headers=H)
    assert r.status_code == 200, r.text
    assert seen[-1].pose_sync_s == 0.05 and seen[-1].pose_jitter_share == 0.25
    assert seen[-1].pose_correlation_s == CalibrationConfig().pose_correlation_s
    assert client.post(url, headers=H).status_code == 200
    assert seen[-1] == seen[-2]


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"pose_correlation_s": 0}, "pose_correlation_s"),
        ({"pose_correlation_s": -5}, "pose_correlation_s"),
        ({"pose_correlation_s": "NaN"}, "pose_correlation_s"),
        ({"pose_jitter_share": 0}, "pose_jitter_share"),
        ({"pose_jitter_share": 1.5}, "pose_jitter_share"),
        ({"pose_sync_s": -0.01}, "pose_sync_s"),
        ({"pose_sync_s": 5}, "pose_sync_s"),
        ({"pose_model": "kalman"}, "pose_model"),
        ({"pixel_sigma": 0}, "pixel_sigma"),
        ({"default_pose_sigma": [0.02, 0.02, 0.01]}, "default_pose_sigma"),
        ({"default_pose_sigma": [0.02, -0.02, 0.01, 1.0]}, "default_pose_sigma"),
        ({"min_detect_ratio": 2}, "min_detect_ratio"),
        ({"max_iterations": 0}, "max_iterations"),
        ({"pose_corelation_s": 10}, "pose_corelation_s"),  # a typo is not ignored
    ],
)
def test_bad_solve_settings_are_422_and_change_nothing(
    client: TestClient, body: dict[str, Any], field: str
) -> None:
    agent_id, headers = create_agent(client, "bed-bad", camera=CAMERA)
    survey_id = _post_samples(client, _bed(np.zeros((2, 2))), headers, agent_id=agent_id)
    r = client.post(f"/api/v1/surveys/{survey_id}/solve", json=body, headers=H)
    assert r.status_code == 422, r.text
    assert field in r.text
    survey = client.get(f"/api/v1/surveys/{survey_id}", headers=H).json()
    assert survey["status"] == "open" and field not in survey["config"]


def test_solve_settings_the_pipeline_refuses_are_422(client: TestClient) -> None:
    """Valid on their own, refused by the pipeline: a lamp height below the cameras."""
    agent_id, headers = create_agent(client, "bed-low", camera=CAMERA)
    survey_id = _post_samples(client, _bed(), headers, agent_id=agent_id)
    r = client.post(f"/api/v1/surveys/{survey_id}/solve", json={"lamp_height_m": 0.1}, headers=H)
    assert r.status_code == 422 and "lamp_height_m" in r.text
    survey = client.get(f"/api/v1/surveys/{survey_id}", headers=H).json()
    assert survey["status"] == "open" and survey["config"]["lamp_height_m"] is None


def test_dead_reckoned_survey_is_solved_as_a_random_walk(client: TestClient) -> None:
    """Poses from odometry only, their covariance growing as an odometry node reports it: the
    defaults take the random walk (stats.pose_model), every lamp within 2 cm; asked for, the
    Gauss-Markov drift is used instead."""
    bed = rpi_bed_lamps()
    noise = SurveyNoise(pixel_sigma=0.5, odometry_m_per_sqrt_m=0.01)
    route = stops_route(np.array([lp.position[:2] for lp in bed]))
    sim = simulate_survey(bed, CAM, route, camera_height_m=0.15, noise=noise, rng=301)
    agent_id, headers = create_agent(client, "odometry-robot", camera=CAMERA)
    survey_id = _post_samples(client, sim, headers, agent_id=agent_id)
    r = client.post(f"/api/v1/surveys/{survey_id}/solve", headers=H)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["stats"]["pose_model"] == "random_walk" and len(out["lamps"]) == 9
    truth = {lp.uid: lp.position for lp in sim.lamps_map}
    for lamp in out["lamps"]:
        assert abs(lamp["z"] - truth[lamp["uid"]][2]) < 0.02
    r = client.post(
        f"/api/v1/surveys/{survey_id}/solve", json={"pose_model": "gauss_markov"}, headers=H
    )
    assert r.status_code == 200 and r.json()["stats"]["pose_model"] == "gauss_markov"
