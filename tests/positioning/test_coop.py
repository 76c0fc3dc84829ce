"""Proximity monitoring and rendezvous tasks (app.positioning.coop)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from app.positioning.coop.proximity import (
    AgentSnapshot,
    ProximityMonitor,
    Zone,
    circle_outline,
    points_in_polygon,
)
from app.positioning.coop.rendezvous import RendezvousTask

S = AgentSnapshot.make


def robot(
    x: float, y: float = 0.0, vx: float = 0.0, floor: str | None = "1", id: int = 1
) -> AgentSnapshot:
    return S(id, "robot", floor, (x, y), (vx, 0.0))


def person(
    x: float, y: float = 0.0, vx: float = 0.0, floor: str | None = "1", id: int = 100
) -> AgentSnapshot:
    return S(id, "phone", floor, (x, y), (vx, 0.0))


def test_hysteresis_raise_once_stay_quiet_clear_once() -> None:
    mon = ProximityMonitor(1.0, 1.5)
    p = person(0.0)
    seq = [5.0, 3.0, 1.2, 0.9, 0.8, 1.1, 1.4, 0.95, 1.45, 1.6, 1.4, 1.2, 0.9]
    events = []
    for k, x in enumerate(seq):
        events += [(k, e) for e in mon.update([robot(x, vx=-1.0), p], float(k))]
    kinds = [(k, e.type) for k, e in events]
    assert kinds == [(3, "proximity"), (9, "proximity_cleared"), (12, "proximity")]
    first = events[0][1]
    assert first.robot_id == 1 and first.person_id == 100
    assert first.distance_m == pytest.approx(0.9)
    assert first.zone is None and first.ts == 3.0 and first.reason == "entered"
    assert mon.active_pairs == [(1, 100)]


def test_closing_speed_sign() -> None:
    mon = ProximityMonitor(1.0, 1.5)
    (e,) = mon.update([robot(0.5, vx=-1.0), person(0.0, vx=0.5)], 0.0)
    assert e.closing_speed_mps == pytest.approx(1.5)  # robot approaching from +x, person too
    (e,) = mon.update([robot(2.0, vx=2.0), person(0.0, vx=-0.5)], 1.0)
    assert e.type == "proximity_cleared"
    assert e.closing_speed_mps == pytest.approx(-2.5)  # separating


def test_zone_distance_applies_for_either_agent() -> None:
    zone = Zone(
        "loading dock",
        np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]),
        safety_distance_m=3.0,
    )
    mon = ProximityMonitor(1.0, 1.5, [zone])
    # Person inside the zone, robot outside at 2.5 m: the zone's 3 m applies.
    (e,) = mon.update([robot(2.5), person(0.0)], 0.0)
    assert e.type == "proximity" and e.zone == "loading dock" and e.threshold_m == 3.0
    # Clear distance defaults to zone safety + the monitor's band (0.5): 3.5 m.
    assert mon.update([robot(3.4), person(0.0)], 1.0) == []
    (e,) = mon.update([robot(3.6), person(0.0)], 2.0)
    assert e.type == "proximity_cleared" and e.threshold_m == pytest.approx(3.5)
    # Robot inside, person outside: applies too.
    (e,) = mon.update([robot(0.5), person(3.0)], 3.0)
    assert e.type == "proximity" and e.zone == "loading dock"
    # Neither inside: the default 1 m.
    mon2 = ProximityMonitor(1.0, 1.5, [zone])
    assert mon2.update([robot(5.0), person(7.5)], 0.0) == []
    assert len(mon2.update([robot(5.0), person(5.9)], 1.0)) == 1


def test_circular_zone_uses_the_exact_circle() -> None:
    zone = Zone("bay", np.array([[0.0, 0.0]]), safety_distance_m=3.0, radius_m=1.0)
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [0.70, 0.70], [0.71, 0.71], [0.0, -1.01]])
    assert zone.contains(pts).tolist() == [True, True, True, False, False]
    # The outline drawn for it has its vertices on the circle.
    ring = circle_outline([2.0, -1.0], 0.5, 64)
    assert ring.shape == (64, 2)
    assert np.allclose(np.hypot(ring[:, 0] - 2.0, ring[:, 1] + 1.0), 0.5)
    # A person inside the circle: its 3 m applies to a robot 2.5 m away.
    mon = ProximityMonitor(1.0, 1.5, [zone])
    (e,) = mon.update([robot(2.5), person(0.0)], 0.0)
    assert e.zone == "bay" and e.threshold_m == 3.0


def test_zone_on_another_floor_does_not_apply() -> None:
    zone = Zone("dock", np.array([[-1.0, -1.0], [1.0, -1.0], [0.0, 1.0]]), 3.0, floor="2")
    mon = ProximityMonitor(1.0, 1.5, [zone])
    assert mon.update([robot(2.0), person(0.0)], 0.0) == []


def test_different_floors_ignored_and_floor_change_clears() -> None:
    mon = ProximityMonitor(1.0, 1.5)
    assert mon.update([robot(0.2, floor="1"), person(0.0, floor="2")], 0.0) == []
    (e,) = mon.update([robot(0.2, floor="2"), person(0.0, floor="2")], 1.0)
    assert e.type == "proximity"
    (e,) = mon.update([robot(0.2, floor="1"), person(0.0, floor="2")], 2.0)
    assert e.type == "proximity_cleared" and e.reason == "floor_changed"
    mon.update([robot(0.2, floor="2"), person(0.0, floor="2")], 3.0)
    (e,) = mon.update([person(0.0, floor="2")], 4.0)
    assert e.type == "proximity_cleared" and e.reason == "agent_missing"


def test_only_robot_person_pairs() -> None:
    mon = ProximityMonitor(1.0, 1.5)
    agents = [
        robot(0.0, id=1),
        robot(0.1, id=2),
        person(5.0, id=3),
        person(5.1, id=4),
        S(5, "event_camera", "1", (0.0, 0.05)),
    ]
    assert mon.update(agents, 0.0) == []


def test_accuracy_margin() -> None:
    mon = ProximityMonitor(1.0, 1.5, accuracy_k=1.0)
    r = S(1, "robot", "1", (1.2, 0.0), accuracy_m=0.15)
    p = S(2, "phone", "1", (0.0, 0.0), accuracy_m=0.1)
    (e,) = mon.update([r, p], 0.0)
    assert e.type == "proximity" and e.distance_m == pytest.approx(1.2)


def test_many_agents_fast_and_matches_brute_force() -> None:
    rng = np.random.default_rng(0)
    zone = Zone("z", np.array([[0, 0], [10, 0], [10, 10], [0, 10]], dtype=float), 2.0)
    mon = ProximityMonitor(1.0, 1.5, [zone], chunk=64)
    robots = [S(i, "robot", "1", rng.uniform(0, 50, 2)) for i in range(200)]
    persons = [S(1000 + j, "phone", "1", rng.uniform(0, 50, 2)) for j in range(500)]
    t0 = time.perf_counter()
    events = mon.update([*robots, *persons], 0.0)
    elapsed = time.perf_counter() - t0
    assert elapsed < 0.5
    got = {(e.robot_id, e.person_id) for e in events}
    want = set()
    inside = {
        a.id: bool(np.all((a.position >= 0) & (a.position <= 10))) for a in [*robots, *persons]
    }
    for r in robots:
        for p in persons:
            d = float(np.linalg.norm(r.position - p.position))
            if d < (2.0 if inside[r.id] or inside[p.id] else 1.0):
                want.add((r.id, p.id))
    assert got == want and len(want) > 0


def test_points_in_polygon_concave() -> None:
    ell = np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], dtype=float)
    pts = np.array([[0.5, 0.5], [1.5, 0.5], [0.5, 1.5], [1.5, 1.5], [3.0, 0.5], [-0.1, 1.0]])
    assert points_in_polygon(pts, ell).tolist() == [True, True, True, False, False, False]
    assert points_in_polygon(pts, ell[::-1]).tolist() == [True, True, True, False, False, False]


def test_zone_validation() -> None:
    with pytest.raises(ValueError):
        Zone("bad", np.array([[0.0, 0.0], [1.0, 0.0]]), 1.0)
    with pytest.raises(ValueError):
        Zone("bad", np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), 1.0, clear_distance_m=0.5)
    with pytest.raises(ValueError):
        ProximityMonitor(1.5, 1.0)
    with pytest.raises(ValueError):
        Zone("bad", np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), 1.0, radius_m=1.0)
    with pytest.raises(ValueError):
        Zone("bad", np.array([[0.0, 0.0]]), 1.0, radius_m=0.0)


def test_rendezvous_moving_target_eta_and_done() -> None:
    task = RendezvousTask(robot_id=1, target_id=2, arrive_tolerance_m=0.5)
    dt = 0.1
    statuses = []
    rx = 0.0
    for k in range(200):
        t = k * dt
        tx = 10.0 + 0.2 * t  # the worker walks away at 0.2 m/s
        rb = S(1, "robot", "1", (rx, 0.0), (1.0, 0.0))
        tg = S(2, "phone", "1", (tx, 0.0), (0.2, 0.0))
        st = task.update(rb, tg, t)
        statuses.append(st)
        if st.state == "done":
            break
        rx += 1.0 * dt  # robot drives at 1 m/s toward the worker
    first = statuses[0]
    assert first.changed and first.eta_s is None  # no speed history yet
    assert first.goal.tolist() == [10.0, 0.0]
    mid = statuses[30]
    assert mid.speed_toward_goal_mps == pytest.approx(1.0, abs=0.01)
    assert mid.eta_s == pytest.approx((mid.distance_m - 0.5) / 1.0, rel=0.02)
    # Goal re-reported only when the worker moved more than 0.25 m from the last goal.
    changes = [s for s in statuses if s.changed]
    assert 1 < len(changes) < len(statuses) / 5
    goals = [s.goal[0] for s in changes]
    assert np.all(np.diff(goals) > 0.25)
    last = statuses[-1]
    assert last.state == "done" and last.distance_m <= 0.5 and last.eta_s == 0.0
    # Truth: meet when 10 + 0.2 t - t = 0.5 -> t = 11.875 s.
    assert last.ts == pytest.approx(11.9, abs=0.11)
    # Done is latched.
    st = task.update(S(1, "robot", "1", (0.0, 0.0)), S(2, "phone", "1", (30.0, 0.0)), 100.0)
    assert st.state == "done" and not st.changed


def test_rendezvous_not_moving_and_target_missing() -> None:
    task = RendezvousTask(1, 2, target_timeout_s=5.0)
    for k in range(20):
        st = task.update(S(1, "robot", "1", (0.0, 0.0)), S(2, "phone", "1", (5.0, 0.0)), k * 0.1)
    assert st.eta_s is None and st.reason == "not_moving_toward_goal" and st.state == "active"
    st = task.update(S(1, "robot", "1", (0.0, 0.0)), None, 4.0)
    assert st.state == "active" and st.reason == "target_missing"
    assert st.goal.tolist() == [5.0, 0.0]
    st = task.update(S(1, "robot", "1", (0.0, 0.0)), None, 7.5)
    assert st.state == "failed"


def test_rendezvous_driving_away_has_no_eta() -> None:
    task = RendezvousTask(1, 2)
    for k in range(40):
        st = task.update(
            S(1, "robot", "1", (-0.1 * k, 0.0)), S(2, "phone", "1", (5.0, 0.0)), k * 0.1
        )
    assert st.speed_toward_goal_mps < 0 and st.eta_s is None
