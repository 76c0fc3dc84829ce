"""Deterministic motion models for simulated agents.

Every model is a pure function of time once built from its parameters and seed: ``state(t)``
gives the same answer whatever order (or how often) it is queried in. Conventions follow
:mod:`app.positioning`: world x east / y north / z up in metres, yaw counter-clockwise from +x.

- :class:`WaypointPath`: a robot driving a polyline (closed loop, or ping-pong for an open one)
  at constant speed, stopping at waypoints (optional pause) and turning in place.
- :class:`CirclePath`: a robot driving a circle at constant speed.
- :class:`RandomWalk`: a person walking between random waypoints with smooth turns.
- :class:`RobotMotion` / :class:`PersonMotion` turn a planar path into a camera pose: a level
  upward camera (tiny vibration) on a robot, a swaying, tilted phone held by a walking person.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from app.positioning.geometry import Pose

TAU = 2.0 * math.pi


def wrap_angle(a: float) -> float:
    """Angle in radians wrapped to [-pi, pi)."""
    return (a + math.pi) % TAU - math.pi


@dataclass(frozen=True)
class PlanarState:
    """Ground-plane state: position (m), heading (rad), forward speed (m/s), yaw rate (rad/s)."""

    x: float
    y: float
    heading: float
    v: float
    omega: float


@dataclass(frozen=True)
class MotionState:
    """Camera state at time ``t``: position, orientation (deg) and odometry of the carrier."""

    t: float
    x: float
    y: float
    z: float
    yaw_deg: float
    pitch_deg: float
    roll_deg: float
    v: float
    omega: float

    @property
    def pose(self) -> Pose:
        return Pose.from_ypr(self.x, self.y, self.z, self.yaw_deg, self.pitch_deg, self.roll_deg)


class PlanarPath(Protocol):
    def at(self, t: float) -> PlanarState: ...


class Motion(Protocol):
    def state(self, t: float) -> MotionState: ...


# --------------------------------------------------------------------------- robot paths


@dataclass(frozen=True)
class _Phase:
    t0: float
    duration: float
    kind: str  # "move" | "turn" | "pause"
    x0: float
    y0: float
    x1: float
    y1: float
    h0: float
    h1: float  # unwrapped end heading (turns: h0 + signed delta)


class WaypointPath:
    """Drive through ``waypoints`` at ``speed`` (m/s), turning in place at ``turn_rate`` (rad/s).

    ``closed`` loops back to the first waypoint; an open polyline is driven forth and back.
    ``pause_s`` (one value or one per waypoint) is a stop at each waypoint before turning.
    ``t_offset`` shifts the start along the (periodic) timeline.
    """

    def __init__(
        self,
        waypoints: Sequence[tuple[float, float]],
        speed: float,
        *,
        closed: bool = True,
        pause_s: float | Sequence[float] = 0.0,
        turn_rate: float = math.radians(90.0),
        t_offset: float = 0.0,
    ) -> None:
        pts = [(float(x), float(y)) for x, y in waypoints]
        if len(pts) < 2:
            raise ValueError("a path needs at least two waypoints")
        if speed <= 0 or turn_rate <= 0:
            raise ValueError("speed and turn_rate must be positive")
        pauses = (
            [float(pause_s)] * len(pts)
            if isinstance(pause_s, int | float)
            else [float(p) for p in pause_s]
        )
        if len(pauses) != len(pts):
            raise ValueError("pause_s needs one value per waypoint")
        if closed:
            route = pts + [pts[0]]
            route_pauses = pauses[1:] + [pauses[0]]
        else:  # ping-pong: 0 1 .. n-1 .. 1 0
            route = pts + pts[-2::-1]
            route_pauses = pauses[1:] + pauses[-2::-1]
        self.speed = float(speed)
        self.turn_rate = float(turn_rate)
        self.t_offset = float(t_offset)
        self.waypoints = pts
        self.closed = closed
        self.pauses = pauses
        self._phases: list[_Phase] = []
        legs = [
            (route[i], route[i + 1], route_pauses[i])
            for i in range(len(route) - 1)
            if math.dist(route[i], route[i + 1]) > 1e-9
        ]
        if not legs:
            raise ValueError("waypoints must not all coincide")
        t = 0.0
        for i, ((xa, ya), (xb, yb), pause) in enumerate(legs):
            length = math.dist((xa, ya), (xb, yb))
            h = math.atan2(yb - ya, xb - xa)
            dur = length / self.speed
            self._phases.append(_Phase(t, dur, "move", xa, ya, xb, yb, h, h))
            t += dur
            if pause > 0:
                self._phases.append(_Phase(t, pause, "pause", xb, yb, xb, yb, h, h))
                t += pause
            nxt = legs[(i + 1) % len(legs)]
            h_next = math.atan2(nxt[1][1] - nxt[0][1], nxt[1][0] - nxt[0][0])
            delta = wrap_angle(h_next - h)
            if abs(delta) > 1e-9:
                dur = abs(delta) / self.turn_rate
                self._phases.append(_Phase(t, dur, "turn", xb, yb, xb, yb, h, h + delta))
                t += dur
        self.period = t
        self._starts = np.array([p.t0 for p in self._phases])

    def shifted(self, t_offset: float) -> WaypointPath:
        """The same path started ``t_offset`` seconds into its timeline."""
        return WaypointPath(
            self.waypoints,
            self.speed,
            closed=self.closed,
            pause_s=self.pauses,
            turn_rate=self.turn_rate,
            t_offset=t_offset,
        )

    def at(self, t: float) -> PlanarState:
        tt = (t + self.t_offset) % self.period
        i = int(np.searchsorted(self._starts, tt, side="right")) - 1
        p = self._phases[max(i, 0)]
        s = min(max((tt - p.t0) / p.duration, 0.0), 1.0) if p.duration > 0 else 1.0
        if p.kind == "move":
            x = p.x0 + s * (p.x1 - p.x0)
            y = p.y0 + s * (p.y1 - p.y0)
            return PlanarState(x, y, wrap_angle(p.h0), self.speed, 0.0)
        if p.kind == "turn":
            sign = 1.0 if p.h1 >= p.h0 else -1.0
            h = p.h0 + s * (p.h1 - p.h0)
            return PlanarState(p.x0, p.y0, wrap_angle(h), 0.0, sign * self.turn_rate)
        return PlanarState(p.x0, p.y0, wrap_angle(p.h0), 0.0, 0.0)


def rectangle(
    x0: float, y0: float, x1: float, y1: float, speed: float, **kwargs: Any
) -> WaypointPath:
    """Closed rectangular loop (counter-clockwise) with corners (x0, y0) and (x1, y1)."""
    return WaypointPath([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], speed, closed=True, **kwargs)


class CirclePath:
    """Constant-speed circle; ``ccw`` False drives clockwise; ``phase`` is the start angle."""

    def __init__(
        self,
        cx: float,
        cy: float,
        radius: float,
        speed: float,
        *,
        ccw: bool = True,
        phase: float = 0.0,
    ) -> None:
        if radius <= 0 or speed <= 0:
            raise ValueError("radius and speed must be positive")
        self.cx, self.cy = float(cx), float(cy)
        self.radius, self.speed = float(radius), float(speed)
        self.ccw = ccw
        self.phase = float(phase)
        self.period = TAU * self.radius / self.speed

    def at(self, t: float) -> PlanarState:
        sign = 1.0 if self.ccw else -1.0
        omega = sign * self.speed / self.radius
        a = self.phase + omega * t
        x = self.cx + self.radius * math.cos(a)
        y = self.cy + self.radius * math.sin(a)
        return PlanarState(x, y, wrap_angle(a + sign * math.pi / 2.0), self.speed, omega)


# --------------------------------------------------------------------------- people


@dataclass
class _WalkerState:
    x: float
    y: float
    heading: float
    v: float
    tx: float
    ty: float
    leg_speed: float
    pause_left: float


class RandomWalk:
    """A person walking between random waypoints inside ``bounds`` with smooth turns.

    Integrated at ``dt`` from ``seed``; the timeline is cut into ``chunk_s`` chunks whose start
    states (including the random generator's state) are kept, so any time can be recomputed
    deterministically while only a couple of chunks of samples stay in memory.
    """

    def __init__(
        self,
        bounds: tuple[float, float, float, float],
        seed: int,
        *,
        speed_range: tuple[float, float] = (1.0, 1.4),
        max_turn_rate: float = math.radians(120.0),
        turn_gain: float = 3.0,
        accel: float = 1.5,
        reach_m: float = 0.3,
        pause_prob: float = 0.25,
        pause_range_s: tuple[float, float] = (1.0, 4.0),
        dt: float = 0.02,
        chunk_s: float = 60.0,
    ) -> None:
        x0, y0, x1, y1 = (float(b) for b in bounds)
        if x1 <= x0 or y1 <= y0:
            raise ValueError("bounds must be (min_x, min_y, max_x, max_y)")
        self.bounds = (x0, y0, x1, y1)
        self.speed_range = speed_range
        self.max_turn_rate = max_turn_rate
        self.turn_gain = turn_gain
        self.accel = accel
        self.reach_m = reach_m
        self.pause_prob = pause_prob
        self.pause_range_s = pause_range_s
        self.dt = dt
        self.steps_per_chunk = max(1, round(chunk_s / dt))
        self._min_leg = min(1.0, 0.4 * min(x1 - x0, y1 - y0))
        rng = np.random.default_rng(seed)
        sx, sy = rng.uniform(x0, x1), rng.uniform(y0, y1)
        st = _WalkerState(sx, sy, float(rng.uniform(-math.pi, math.pi)), 0.0, sx, sy, 1.0, 0.0)
        self._new_target(st, rng)
        # chunk index -> (start state, rng state); chunk samples LRU
        self._checkpoints: list[tuple[_WalkerState, dict[str, Any]]] = [
            (_copy(st), rng.bit_generator.state)
        ]
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()

    def _new_target(self, st: _WalkerState, rng: np.random.Generator) -> None:
        x0, y0, x1, y1 = self.bounds
        for _ in range(20):
            tx, ty = rng.uniform(x0, x1), rng.uniform(y0, y1)
            if math.hypot(tx - st.x, ty - st.y) >= self._min_leg:
                break
        st.tx, st.ty = float(tx), float(ty)
        st.leg_speed = float(rng.uniform(*self.speed_range))

    def _run_chunk(self, k: int) -> np.ndarray:
        st0, rng_state = self._checkpoints[k]
        st = _copy(st0)
        rng = np.random.default_rng()
        rng.bit_generator.state = rng_state
        n = self.steps_per_chunk
        out = np.empty((n + 1, 5))  # x, y, heading (unwrapped), v, omega
        dt = self.dt
        heading_unwrapped = st.heading
        for i in range(n + 1):
            omega = 0.0
            if i > 0:
                if st.pause_left > 0:
                    st.pause_left -= dt
                    st.v = max(0.0, st.v - self.accel * dt)
                else:
                    dx, dy = st.tx - st.x, st.ty - st.y
                    if math.hypot(dx, dy) < self.reach_m:
                        if rng.random() < self.pause_prob:
                            st.pause_left = float(rng.uniform(*self.pause_range_s))
                        self._new_target(st, rng)
                        dx, dy = st.tx - st.x, st.ty - st.y
                    err = wrap_angle(math.atan2(dy, dx) - st.heading)
                    omega = max(-self.max_turn_rate, min(self.max_turn_rate, self.turn_gain * err))
                    v_cmd = st.leg_speed * max(0.0, math.cos(err))
                    if st.pause_left > 0:
                        v_cmd = 0.0
                    dv = max(-self.accel * dt, min(self.accel * dt, v_cmd - st.v))
                    st.v += dv
                    st.heading = wrap_angle(st.heading + omega * dt)
                    heading_unwrapped += omega * dt
                st.x += st.v * dt * math.cos(st.heading)
                st.y += st.v * dt * math.sin(st.heading)
            out[i] = (st.x, st.y, heading_unwrapped, st.v, omega)
        if len(self._checkpoints) == k + 1:
            self._checkpoints.append((_copy(st), rng.bit_generator.state))
        return out

    def _chunk(self, k: int) -> np.ndarray:
        if k in self._cache:
            self._cache.move_to_end(k)
            return self._cache[k]
        while len(self._checkpoints) <= k:  # compute missing predecessors first
            self._store(len(self._checkpoints) - 1, self._run_chunk(len(self._checkpoints) - 1))
        data = self._run_chunk(k)
        self._store(k, data)
        return data

    def _store(self, k: int, data: np.ndarray) -> None:
        self._cache[k] = data
        self._cache.move_to_end(k)
        while len(self._cache) > 3:
            self._cache.popitem(last=False)

    def at(self, t: float) -> PlanarState:
        t = max(0.0, float(t))
        steps = t / self.dt
        k = int(steps // self.steps_per_chunk)
        data = self._chunk(k)
        f = steps - k * self.steps_per_chunk
        i = min(int(f), self.steps_per_chunk - 1)
        s = f - i
        a, b = data[i], data[i + 1]
        x = a[0] + s * (b[0] - a[0])
        y = a[1] + s * (b[1] - a[1])
        h = a[2] + s * (b[2] - a[2])
        return PlanarState(float(x), float(y), wrap_angle(float(h)), float(b[3]), float(b[4]))


def _copy(st: _WalkerState) -> _WalkerState:
    return _WalkerState(st.x, st.y, st.heading, st.v, st.tx, st.ty, st.leg_speed, st.pause_left)


# --------------------------------------------------------------------------- carriers


def _sines(rng: np.random.Generator, n: int, f_range: tuple[float, float]) -> np.ndarray:
    """(n, 2) rows of (frequency Hz, phase rad)."""
    return np.column_stack([rng.uniform(*f_range, n), rng.uniform(0.0, TAU, n)])


def _sum_sines(terms: np.ndarray, amps: np.ndarray, t: float) -> float:
    return float(np.sum(amps * np.sin(TAU * terms[:, 0] * t + terms[:, 1])))


class RobotMotion:
    """Level upward camera at ``camera_height_m`` on a robot following ``path``.

    The camera x axis points along the robot's heading (plus ``yaw_offset_deg``); chassis
    vibration adds a tilt of at most ``vibration_deg``.
    """

    def __init__(
        self,
        path: PlanarPath,
        camera_height_m: float,
        seed: int,
        *,
        yaw_offset_deg: float = 0.0,
        vibration_deg: float = 0.3,
    ) -> None:
        self.path = path
        self.camera_height_m = float(camera_height_m)
        self.yaw_offset_deg = float(yaw_offset_deg)
        rng = np.random.default_rng(seed)
        self._pitch = _sines(rng, 2, (3.0, 9.0))
        self._roll = _sines(rng, 2, (3.0, 9.0))
        self._amp = np.full(2, vibration_deg / 2.0 / math.sqrt(2.0))

    def state(self, t: float) -> MotionState:
        p = self.path.at(t)
        moving = 1.0 if p.v > 1e-6 or abs(p.omega) > 1e-6 else 0.2
        return MotionState(
            t=t,
            x=p.x,
            y=p.y,
            z=self.camera_height_m,
            yaw_deg=math.degrees(wrap_angle(p.heading + math.radians(self.yaw_offset_deg))),
            pitch_deg=moving * _sum_sines(self._pitch, self._amp, t),
            roll_deg=moving * _sum_sines(self._roll, self._amp, t),
            v=p.v,
            omega=p.omega,
        )


class PersonMotion:
    """A phone held roughly face-up (camera looking at the ceiling) by a walking person.

    Constant hold tilt of up to ``base_tilt_deg`` plus a wobble; the total tilt stays below
    ``base_tilt_deg + wobble_deg`` (default 3 + 5 = 8 degrees). The camera yaw follows the
    walking direction plus a hold offset and a slow sway; the height bobs with the steps.
    """

    def __init__(
        self,
        walk: PlanarPath,
        hold_height_m: float,
        seed: int,
        *,
        yaw_offset_deg: float = 0.0,
        base_tilt_deg: float = 3.0,
        wobble_deg: float = 5.0,
        yaw_sway_deg: float = 6.0,
        bob_m: float = 0.02,
    ) -> None:
        self.walk = walk
        self.hold_height_m = float(hold_height_m)
        rng = np.random.default_rng(seed)
        tilt_dir = rng.uniform(0.0, TAU)
        tilt = rng.uniform(0.3, 1.0) * base_tilt_deg
        self._base_pitch = tilt * math.cos(tilt_dir)
        self._base_roll = tilt * math.sin(tilt_dir)
        self.yaw_offset_deg = float(yaw_offset_deg)
        # each axis: 3 sines, amplitudes summing to wobble/sqrt(2) so |wobble| <= wobble_deg
        self._pitch = _sines(rng, 3, (0.15, 2.0))
        self._roll = _sines(rng, 3, (0.15, 2.0))
        w = rng.uniform(0.5, 1.0, 3)
        self._amp = w / w.sum() * wobble_deg / math.sqrt(2.0)
        self._yaw = _sines(rng, 2, (0.05, 0.4))
        self._yaw_amp = np.full(2, yaw_sway_deg / 2.0)
        self._step_hz = float(rng.uniform(1.6, 2.0))
        self._step_phase = float(rng.uniform(0.0, TAU))
        self.bob_m = bob_m
        self.max_tilt_deg = base_tilt_deg + wobble_deg

    def state(self, t: float) -> MotionState:
        p = self.walk.at(t)
        gait = min(1.0, p.v / 1.2)
        bob = math.sin(TAU * self._step_hz * t + self._step_phase)
        z = self.hold_height_m + self.bob_m * gait * bob
        sway = _sum_sines(self._yaw, self._yaw_amp, t)
        yaw = p.heading + math.radians(self.yaw_offset_deg + sway)
        return MotionState(
            t=t,
            x=p.x,
            y=p.y,
            z=z,
            yaw_deg=math.degrees(wrap_angle(yaw)),
            pitch_deg=self._base_pitch + _sum_sines(self._pitch, self._amp, t),
            roll_deg=self._base_roll + _sum_sines(self._roll, self._amp, t),
            v=p.v,
            omega=p.omega,
        )
