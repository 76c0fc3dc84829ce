"""Scenario floors, cameras and what the agents see."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from app.sim.observe import FloorLamps, NoiseModel, make_observation, visible_lamps
from app.sim.scenarios import (
    PHONE_CAMERA,
    ROBOT_CAMERA_TESTBED,
    TESTBED,
    WAREHOUSE,
    all_lamps,
    camera_dict,
    fleet_specs,
    floor_lamps,
    warehouse_lamps,
)
from app.sim.scenarios import testbed_lamps as make_testbed_lamps

LAMP_KEYS = {"uid", "x", "y", "z", "diameter_m", "unit_us", "frequency_hz", "floor"}


def _min_spacing(lamps: list[dict]) -> float:
    pts = [(lamp["x"], lamp["y"]) for lamp in lamps]
    return min(math.dist(a, b) for a, b in itertools.combinations(pts, 2))


def test_testbed_matches_paper_a() -> None:
    lamps = make_testbed_lamps()
    assert [lamp["uid"] for lamp in lamps] == [f"01{i:02d}" for i in range(1, 10)]
    assert all(set(lamp) == LAMP_KEYS for lamp in lamps)
    assert all(lamp["z"] == 2.04 and lamp["diameter_m"] == 0.175 for lamp in lamps)
    assert all(lamp["floor"] == TESTBED for lamp in lamps)
    assert _min_spacing(lamps) == pytest.approx(0.62)
    xs = sorted({lamp["x"] for lamp in lamps})
    assert xs == pytest.approx([0.285, 0.905, 1.525])
    # centred in the 1.81 m square
    assert np.mean([lamp["x"] for lamp in lamps]) == pytest.approx(1.81 / 2)
    assert np.mean([lamp["y"] for lamp in lamps]) == pytest.approx(1.81 / 2)


def test_warehouse_grid() -> None:
    lamps = warehouse_lamps()
    assert len(lamps) >= 40
    uids = [lamp["uid"] for lamp in lamps]
    assert uids[0] == "1001" and len(set(uids)) == len(uids)
    assert all(len(u) == 4 and u.isdigit() for u in uids)
    assert _min_spacing(lamps) == pytest.approx(2.5)
    assert {lamp["z"] for lamp in lamps} == {4.0}
    assert not set(uids) & {lamp["uid"] for lamp in make_testbed_lamps()}
    assert len(all_lamps()) == len(lamps) + 9
    with pytest.raises(ValueError):
        floor_lamps("nowhere")


def test_camera_dicts() -> None:
    d = camera_dict(ROBOT_CAMERA_TESTBED)
    assert (d["width"], d["height"]) == (1600, 1200)
    assert d["cx"] == pytest.approx(799.5)
    assert camera_dict(PHONE_CAMERA)["width"] == 1920


def test_fleet_line_up() -> None:
    specs = fleet_specs(3, 2, include_testbed=True)
    by = {(s.kind, s.floor) for s in specs}
    assert sum(s.floor == WAREHOUSE and s.kind == "robot" for s in specs) >= 2
    assert ("phone", WAREHOUSE) in by and ("robot", TESTBED) in by and ("phone", TESTBED) in by
    assert len({s.name for s in specs}) == len(specs)
    assert all(s.floor == WAREHOUSE for s in fleet_specs(3, 2, include_testbed=False))
    reg = specs[0].registration()
    assert set(reg) == {"name", "kind", "camera", "height_m", "floor"}


def _counts(spec, seconds: float = 120.0, dt: float = 0.5) -> np.ndarray:
    lamps = FloorLamps(floor_lamps(spec.floor))
    return np.array(
        [
            len(visible_lamps(spec, lamps, spec.motion.state(float(t)))[0])
            for t in np.arange(0.0, seconds, dt)
        ]
    )


def test_robots_see_at_least_three_lamps() -> None:
    for spec in fleet_specs(12, 0, seed=5):
        n = _counts(spec)
        assert (n >= 3).mean() >= 0.95, spec.name


def test_phones_see_lamps_most_of_the_time() -> None:
    for spec in fleet_specs(0, 6, seed=6):
        n = _counts(spec)
        # One lamp with gravity and heading gives a fix, two lamps with gravity a better one.
        # The warehouse's 0.45 m high-bay lamps (big enough for a phone to decode their stripes
        # from 2.7 m) must be wholly in view to count, so fewer are than with small lamps.
        assert (n >= 1).mean() >= 0.95, spec.name
        assert (n >= 2).mean() >= 0.8, spec.name
        assert (n >= 3).mean() >= 0.2, spec.name


def test_observation_body_and_noise() -> None:
    robot, phone = fleet_specs(1, 1, include_testbed=False, seed=9)
    lamps = FloorLamps(floor_lamps(WAREHOUSE))
    rng = np.random.default_rng(0)
    exact = make_observation(robot, lamps, 5.0, 1.7e9, rng, NoiseModel(0.0, 0.0, 0.0, 0.0))
    noisy = make_observation(robot, lamps, 5.0, 1.7e9, rng, NoiseModel(pixel_noise_px=0.5))
    assert (
        exact.body["ts"] == 1.7e9 and "odometry" in exact.body and "heading_deg" not in exact.body
    )
    assert [lamp["uid"] for lamp in exact.body["lamps"]] == [
        lamp["uid"] for lamp in noisy.body["lamps"]
    ]
    du = [a["u"] - b["u"] for a, b in zip(exact.body["lamps"], noisy.body["lamps"], strict=True)]
    assert 0.05 < float(np.std(du)) < 1.5
    g = np.array(exact.body["gravity_cam"])
    assert np.linalg.norm(g) == pytest.approx(1.0, abs=1e-5) and g[2] < -0.99
    cam = robot.camera
    for lamp in exact.body["lamps"]:
        assert 0 <= lamp["u"] <= cam.width and 0 <= lamp["v"] <= cam.height
    ph = make_observation(phone, lamps, 5.0, 1.7e9, rng, include_pose=True)
    assert "heading_deg" in ph.body and "odometry" not in ph.body
    assert abs(ph.body["heading_deg"] - ph.truth.yaw_deg + 180) % 360 - 180 < 15
    assert set(ph.body["pose"]) == {"x", "y", "z", "yaw_deg"}


def test_exact_pixels_reproject_through_a_pnp_solve() -> None:
    """The projected pixels are consistent with the truth pose (cv2 PnP recovers it)."""
    import cv2

    spec = fleet_specs(1, 0, include_testbed=False, seed=11)[0]
    lamps = FloorLamps(floor_lamps(WAREHOUSE))
    state = spec.motion.state(17.0)
    idx, uv = visible_lamps(spec, lamps, state)
    assert len(idx) >= 4
    ok, rvec, tvec = cv2.solvePnP(
        lamps.xyz[idx], uv, spec.camera.matrix, None, flags=cv2.SOLVEPNP_SQPNP
    )
    assert ok
    r, _ = cv2.Rodrigues(rvec)
    centre = -r.T @ tvec.ravel()
    assert centre == pytest.approx([state.x, state.y, state.z], abs=1e-6)
