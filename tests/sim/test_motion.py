"""Motion models: determinism, speeds, headings, tilt bounds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.sim.motion import (
    CirclePath,
    PersonMotion,
    RandomWalk,
    RobotMotion,
    WaypointPath,
    rectangle,
    wrap_angle,
)
from app.sim.scenarios import fleet_specs


def _track(path, t_end: float, dt: float = 0.05) -> np.ndarray:
    return np.array(
        [
            [p.x, p.y, p.heading, p.v, p.omega]
            for p in (path.at(t) for t in np.arange(0.0, t_end, dt))
        ]
    )


def test_specs_are_deterministic_for_a_seed() -> None:
    a = fleet_specs(4, 3, seed=7)
    b = fleet_specs(4, 3, seed=7)
    c = fleet_specs(4, 3, seed=8)
    times = [0.0, 3.3, 61.7, 200.0, 12.5]
    for sa, sb in zip(a, b, strict=True):
        assert sa.name == sb.name
        for t in times:
            assert sa.motion.state(t) == sb.motion.state(t)
    assert any(sa.motion.state(10.0) != sc.motion.state(10.0) for sa, sc in zip(a, c, strict=True))


def test_random_walk_is_a_pure_function_of_time() -> None:
    w1 = RandomWalk((0, 0, 10, 10), seed=3, chunk_s=5.0)
    w2 = RandomWalk((0, 0, 10, 10), seed=3, chunk_s=5.0)
    forward = [w1.at(t) for t in np.arange(0, 40, 0.37)]
    # query the second in a scrambled order, with cache evictions in between
    order = np.random.default_rng(0).permutation(len(forward))
    ts = np.arange(0, 40, 0.37)
    for i in order:
        assert w2.at(float(ts[i])) == forward[i]


def test_waypoint_path_speed_pauses_and_turns() -> None:
    path = rectangle(0, 0, 4, 2, 1.0, pause_s=1.0, turn_rate=math.radians(90))
    # 12 m at 1 m/s, 4 pauses of 1 s, 4 quarter turns at 90 deg/s
    assert path.period == pytest.approx(12 + 4 + 4)
    tr = _track(path, path.period, 0.01)
    moving = tr[:, 3] > 0
    assert np.all(tr[moving, 3] == pytest.approx(1.0))
    step = np.hypot(np.diff(tr[:, 0]), np.diff(tr[:, 1])) / 0.01
    assert step.max() <= 1.0 + 1e-6
    # heading points along the motion while moving
    for i in np.flatnonzero(moving[:-1] & moving[1:])[::50]:
        d = tr[i + 1, :2] - tr[i, :2]
        if np.linalg.norm(d) > 1e-6:
            assert abs(wrap_angle(math.atan2(d[1], d[0]) - tr[i, 2])) < 1e-6
    # stationary turning phases report omega, pauses do not
    assert np.any(~moving & (np.abs(tr[:, 4]) > 1))
    assert np.any(~moving & (tr[:, 4] == 0))
    assert path.at(0.0) == path.at(path.period)


def test_open_polyline_goes_back_and_forth() -> None:
    path = WaypointPath([(0, 0), (3, 0), (3, 4)], 0.5, closed=False)
    assert path.at(0.0).x == pytest.approx(0.0)
    half = (3 + 4) / 0.5 + math.pi / 2 / path.turn_rate
    p = path.at(half + 1e-6)
    assert (p.x, p.y) == pytest.approx((3.0, 4.0), abs=1e-3)


def test_circle_path() -> None:
    c = CirclePath(5, 5, 2, 1.0)
    for t in np.arange(0, 20, 0.7):
        p = c.at(float(t))
        assert math.hypot(p.x - 5, p.y - 5) == pytest.approx(2.0)
        assert p.omega == pytest.approx(0.5)
        # heading tangent to the circle, counter-clockwise
        radial = math.atan2(p.y - 5, p.x - 5)
        assert abs(wrap_angle(p.heading - radial - math.pi / 2)) < 1e-9


def test_scenario_robot_speeds_are_in_range() -> None:
    for spec in fleet_specs(30, 0, seed=1):
        assert isinstance(spec.motion, RobotMotion)
        tr = _track(spec.motion.path, 120.0, 0.1)
        v = tr[tr[:, 3] > 0, 3]
        assert v.size > 0
        assert v.min() >= 0.5 - 1e-9 and v.max() <= 1.5 + 1e-9
        step = np.hypot(np.diff(tr[:, 0]), np.diff(tr[:, 1])) / 0.1
        assert step.max() <= 1.5 + 1e-6


def test_people_walk_1_to_1_4_m_s_and_stay_near_their_area() -> None:
    for spec in fleet_specs(0, 6, include_testbed=False, seed=2):
        motion = spec.motion
        assert isinstance(motion, PersonMotion)
        walk = motion.walk
        assert isinstance(walk, RandomWalk)
        dt = 0.1
        tr = _track(walk, 300.0, dt)
        speed = np.hypot(np.diff(tr[:, 0]), np.diff(tr[:, 1])) / dt
        assert speed.max() <= 1.4 + 1e-6
        cruising = speed[speed > 0.3]
        assert 0.95 <= np.median(cruising) <= 1.4
        x0, y0, x1, y1 = walk.bounds
        assert tr[:, 0].min() > x0 - 1.0 and tr[:, 0].max() < x1 + 1.0
        assert tr[:, 1].min() > y0 - 1.0 and tr[:, 1].max() < y1 + 1.0
        # smooth turns: bounded yaw rate
        dh = np.abs([wrap_angle(a) for a in np.diff(tr[:, 2])]) / dt
        assert dh.max() <= walk.max_turn_rate + 1e-6


def test_phone_tilt_bounded_and_wobbling() -> None:
    for spec in fleet_specs(0, 4, seed=3):
        motion = spec.motion
        assert isinstance(motion, PersonMotion)
        tilts = []
        for t in np.arange(0.0, 60.0, 0.05):
            s = motion.state(float(t))
            up = s.pose.r_wc[:, 2]  # optical axis in world
            tilts.append(math.degrees(math.acos(min(1.0, up[2]))))
            assert 1.1 < s.z < 1.5
        tilts_a = np.array(tilts)
        assert tilts_a.max() <= 8.0 + 1e-6
        assert tilts_a.max() - tilts_a.min() > 1.0  # it sways


def test_robot_camera_is_nearly_level_and_faces_heading() -> None:
    spec = fleet_specs(1, 0, include_testbed=False, seed=4)[0]
    assert isinstance(spec.motion, RobotMotion)
    for t in np.arange(0.0, 30.0, 0.5):
        s = spec.motion.state(float(t))
        p = spec.motion.path.at(float(t))
        assert abs(s.pitch_deg) <= 0.3 and abs(s.roll_deg) <= 0.3
        assert abs(wrap_angle(math.radians(s.yaw_deg) - p.heading)) < 1e-9
        assert s.z == pytest.approx(0.3)
