"""Gravity and odometry for each frame, interpolated to its capture time.

Robots without ROS feed the agent JSON lines (``--sensors udp://:PORT`` or ``--sensors -`` for
stdin), one sample a line, ``t`` in unix seconds on the robot's clock (the camera's):

- ``{"t": 1718000000.12, "gravity_cam": [gx, gy, gz]}``: gravity in the camera frame (the API's
  ``gravity_cam``: x right, y down, z forward; any scale, it is normalised);
- ``{"t": ..., "accel": [ax, ay, az]}``: a raw accelerometer in the camera frame (specific force,
  pointing up at rest); gravity is taken as ``-accel`` low-passed;
- ``{"t": ..., "v": 0.3, "omega": 0.1}`` (or ``{"t", "odometry": {"v", "omega"}}``): the base's
  linear (m/s) and angular (rad/s) velocity;
- ``{"t": ..., "heading_deg": 87.0}``: a compass heading;
- ``{"t": ..., "pose": {"x", "y", "z"?, "yaw_deg", "cov"?}}``: the robot's own pose in its map
  frame (from its SLAM or odometry), for ``--survey``; ``cov`` 4 x 4 over (x, y, z, yaw_deg).

Samples are interpolated linearly to each frame's ``ts``; one farther than ``max_gap_s`` from
the frame on both sides is not used.
"""

from __future__ import annotations

import asyncio
import bisect
import json
import logging
import math
import sys
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

log = logging.getLogger("vlp.agent")


@dataclass
class _Series:
    """Time-ordered samples of a vector quantity (bounded)."""

    maxlen: int = 2000
    ts: deque[float] = field(default_factory=deque)
    values: deque[np.ndarray] = field(default_factory=deque)

    def add(self, t: float, value: np.ndarray) -> None:
        if self.ts and t < self.ts[-1]:  # out of order: insert (rare)
            i = bisect.bisect(list(self.ts), t)
            self.ts.insert(i, t)
            self.values.insert(i, value)
        else:
            self.ts.append(t)
            self.values.append(value)
        while len(self.ts) > self.maxlen:
            self.ts.popleft()
            self.values.popleft()

    def at(self, t: float, max_gap_s: float) -> np.ndarray | None:
        if not self.ts:
            return None
        ts = list(self.ts)
        i = bisect.bisect_left(ts, t)
        if i < len(ts) and ts[i] == t:
            return self.values[i]
        if 0 < i < len(ts):
            t0, t1 = ts[i - 1], ts[i]
            if t1 - t0 > 2 * max_gap_s and min(t - t0, t1 - t) > max_gap_s:
                return None
            w = (t - t0) / (t1 - t0)
            return (1 - w) * self.values[i - 1] + w * self.values[i]
        j = 0 if i == 0 else len(ts) - 1
        return self.values[j] if abs(ts[j] - t) <= max_gap_s else None


#: Dead reckoning's growth of uncertainty: 1-sigma position error per square root of metre
#: travelled, and heading error per square root of radian turned (wheel odometry on a warehouse
#: floor is of this order; a robot that knows better gives its own pose lines).
DR_SIGMA_M_PER_SQRT_M = 0.02
DR_SIGMA_DEG_PER_SQRT_RAD = 1.0


class SensorBuffer:
    """Thread-safe store of IMU and odometry samples; :meth:`at` gives the frame's fields.

    Dead reckoning (:meth:`start_dead_reckoning`): a robot that reports only ``v`` / ``omega``
    gets its pose integrated from a known start (unicycle model, midpoint heading), with a
    covariance that grows with the distance driven and the angle turned; a pose sample from the
    robot itself replaces the integrated one and restarts the integration from it."""

    def __init__(self, max_gap_s: float = 0.25, accel_alpha: float = 0.2) -> None:
        self.max_gap_s = max_gap_s
        self.accel_alpha = accel_alpha
        self._lock = threading.Lock()
        self._gravity = _Series()
        self._odom = _Series()
        self._heading = _Series()
        self._pose = _Series()  # x, y, z, yaw_deg (unwrapped)
        self._pose_cov: np.ndarray | None = None
        self._accel_lp: np.ndarray | None = None
        self.samples = 0
        self.rejected = 0
        # dead reckoning: [t, x, y, z, yaw_deg, var_xy, var_yaw] (None: off)
        self._dr: list[float] | None = None
        self._dr_t: float | None = None

    def start_dead_reckoning(
        self, x: float, y: float, yaw_deg: float, z: float = 0.0, t: float | None = None
    ) -> None:
        """Integrate ``v`` / ``omega`` into the robot's pose from this start (map frame)."""
        vals = [float(x), float(y), float(z), float(yaw_deg)]
        if not all(np.isfinite(vals)):
            raise ValueError("the dead-reckoning start must be finite")
        with self._lock:
            self._dr = [*vals, 0.0, 0.0]
            self._dr_t = t

    def _reckon(self, t: float, v: float, omega: float) -> None:
        """Advance the integrated pose to ``t`` with the last (v, omega); under the lock."""
        assert self._dr is not None
        if self._dr_t is not None and t < self._dr_t:
            return  # a late sample: the integration does not go back in time
        x, y, z, yaw, var_xy, var_yaw = self._dr
        if self._dr_t is not None and t > self._dr_t:
            last = self._odom.values[-2] if len(self._odom.values) >= 2 else np.array([v, omega])
            dt = t - self._dr_t
            lv, lw = float(last[0]), float(last[1])
            mid = math.radians(yaw) + 0.5 * lw * dt
            x += lv * dt * math.cos(mid)
            y += lv * dt * math.sin(mid)
            yaw += math.degrees(lw * dt)
            var_xy += DR_SIGMA_M_PER_SQRT_M**2 * abs(lv) * dt
            var_yaw += DR_SIGMA_DEG_PER_SQRT_RAD**2 * abs(lw) * dt
        self._dr = [x, y, z, yaw, var_xy, var_yaw]
        self._dr_t = t
        self._pose.add(t, np.array([x, y, z, yaw]))
        self._pose_cov = np.diag([var_xy, var_xy, 0.0, var_yaw])

    def add_gravity(self, t: float, g: Any) -> None:
        vec = np.asarray(g, dtype=np.float64).reshape(3)
        n = float(np.linalg.norm(vec))
        if not np.isfinite(n) or n < 1e-6:
            raise ValueError("gravity must be a finite non-zero 3-vector")
        with self._lock:
            self._gravity.add(t, vec / n)

    def add_accel(self, t: float, a: Any) -> None:
        vec = -np.asarray(a, dtype=np.float64).reshape(3)
        with self._lock:
            lp = self._accel_lp
            self._accel_lp = vec if lp is None else lp + self.accel_alpha * (vec - lp)
            value = self._accel_lp
        self.add_gravity(t, value)

    def add_odometry(self, t: float, v: float, omega: float) -> None:
        with self._lock:
            self._odom.add(t, np.array([float(v), float(omega)]))
            if self._dr is not None:
                self._reckon(t, float(v), float(omega))

    def add_heading(self, t: float, heading_deg: float) -> None:
        with self._lock:  # unwrapped against the last sample so interpolation stays sane
            if self._heading.values:
                last = float(self._heading.values[-1][0])
                heading_deg = last + ((heading_deg - last + 180.0) % 360.0 - 180.0)
            self._heading.add(t, np.array([float(heading_deg)]))

    def add_pose(
        self, t: float, x: float, y: float, z: float, yaw_deg: float, cov: Any = None
    ) -> None:
        """The robot's own pose (map frame, metres, yaw counter-clockwise from +x, degrees);
        ``cov`` (4, 4) over (x, y, z, yaw_deg), the latest kept."""
        vals = [float(x), float(y), float(z), float(yaw_deg)]
        if not all(np.isfinite(vals)):
            raise ValueError("pose must be finite")
        with self._lock:
            if self._pose.values:
                last = float(self._pose.values[-1][3])
                vals[3] = last + ((vals[3] - last + 180.0) % 360.0 - 180.0)
            self._pose.add(t, np.array(vals))
            if cov is not None:
                c = np.asarray(cov, dtype=np.float64).reshape(4, 4)
                self._pose_cov = c if np.all(np.isfinite(c)) else None
            if self._dr is not None:  # the robot's own pose: integrate on from it
                c = self._pose_cov
                var_xy = float(max(c[0, 0], c[1, 1])) if c is not None else 0.0
                var_yaw = float(c[3, 3]) if c is not None else 0.0
                self._dr = [*vals, var_xy, var_yaw]
                self._dr_t = t

    def latest_t(self) -> float | None:
        """The newest sample's time over every series (None before any)."""
        with self._lock:
            ends = [
                s.ts[-1] for s in (self._gravity, self._odom, self._heading, self._pose) if s.ts
            ]
        return max(ends) if ends else None

    def add_message(self, msg: dict[str, Any]) -> None:
        """One JSON-lines sample (see the module docstring)."""
        t = float(msg["t"])
        used = False
        if "gravity_cam" in msg:
            self.add_gravity(t, msg["gravity_cam"])
            used = True
        if "accel" in msg:
            self.add_accel(t, msg["accel"])
            used = True
        odo = msg.get("odometry") if isinstance(msg.get("odometry"), dict) else msg
        if "v" in odo or "omega" in odo:
            self.add_odometry(t, float(odo.get("v", 0.0)), float(odo.get("omega", 0.0)))
            used = True
        if "heading_deg" in msg:
            self.add_heading(t, float(msg["heading_deg"]))
            used = True
        pose = msg.get("pose")
        if isinstance(pose, dict):
            self.add_pose(
                t,
                pose["x"],
                pose["y"],
                pose.get("z", 0.0),
                pose.get("yaw_deg", 0.0),
                pose.get("cov"),
            )
            used = True
        if not used:
            raise ValueError("no gravity_cam, accel, v/omega, heading_deg or pose in the sample")
        self.samples += 1

    def add_line(self, line: str | bytes) -> None:
        try:
            msg = json.loads(line)
            if not isinstance(msg, dict):
                raise ValueError("a sample is a JSON object")
            self.add_message(msg)
        except (ValueError, KeyError, TypeError) as exc:
            self.rejected += 1
            if self.rejected <= 5:
                log.warning("sensor sample refused (%s): %.120r", exc, line)

    def at(self, t: float) -> dict[str, Any]:
        """The observation fields for capture time ``t``: ``gravity_cam``, ``odometry``,
        ``heading_deg`` (each only when a sample is near enough), and ``robot_pose`` (``{x, y,
        z, yaw_deg, cov?}``: not an observation field; survey mode takes it)."""
        out: dict[str, Any] = {}
        with self._lock:
            g = self._gravity.at(t, self.max_gap_s)
            o = self._odom.at(t, self.max_gap_s)
            h = self._heading.at(t, self.max_gap_s)
            p = self._pose.at(t, self.max_gap_s)
            pcov = self._pose_cov
        if g is not None:
            g = g / max(float(np.linalg.norm(g)), 1e-12)
            out["gravity_cam"] = [round(float(c), 6) for c in g]
        if o is not None:
            out["odometry"] = {"v": round(float(o[0]), 5), "omega": round(float(o[1]), 5)}
        if h is not None:
            out["heading_deg"] = round((float(h[0]) + 180.0) % 360.0 - 180.0, 3)
        if p is not None:
            rp: dict[str, Any] = {
                "x": round(float(p[0]), 5),
                "y": round(float(p[1]), 5),
                "z": round(float(p[2]), 5),
                "yaw_deg": round((float(p[3]) + 180.0) % 360.0 - 180.0, 4),
            }
            if pcov is not None:
                rp["cov"] = [[round(float(c), 9) for c in row] for row in pcov]
            out["robot_pose"] = rp
        return out


class _StdinLines:
    """Sensor lines read from stdin on a daemon thread; ``close`` stops taking them (the thread
    itself ends with stdin, or with the process)."""

    def __init__(self, buffer: SensorBuffer) -> None:
        self.buffer = buffer
        self.closed = False
        threading.Thread(target=self._read, name="vlp-sensors", daemon=True).start()

    def _read(self) -> None:
        for line in sys.stdin:
            if self.closed:
                return
            if line.strip():
                self.buffer.add_line(line)

    def close(self) -> None:
        self.closed = True


class _UdpLines(asyncio.DatagramProtocol):
    def __init__(self, buffer: SensorBuffer) -> None:
        self.buffer = buffer

    def datagram_received(self, data: bytes, addr: Any) -> None:
        for line in data.splitlines():
            if line.strip():
                self.buffer.add_line(line)


async def start_sensor_input(spec: str, buffer: SensorBuffer) -> Any:
    """``udp://HOST:PORT`` (``udp://:PORT`` for all interfaces) or ``-`` (stdin): feed
    ``buffer``; returns something with ``close()``."""
    if spec == "-":
        return _StdinLines(buffer)
    if spec.startswith("udp://"):
        host, _, port = spec[len("udp://") :].rpartition(":")
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _UdpLines(buffer), local_addr=(host or "0.0.0.0", int(port))
        )
        return transport
    raise ValueError(f"sensors must be udp://HOST:PORT or - (stdin): {spec!r}")
