"""Back to the robot: every answer written as a JSON line (a file or stdout), a UDP datagram
(the same JSON), or ``geometry_msgs/PoseWithCovarianceStamped`` on ``/vlp/pose`` (frame
``map``) through a rosbridge v2 server.

A record (one per frame of the source): ``frame`` (index from 0), ``source`` (file name, when
there is one), ``ts`` (capture time, unix s), ``status`` (``ok``: answered; ``no_fix``: answered
without a pose; ``no_lamps``: nothing decoded to send; ``superseded`` / ``dropped`` / ``lost``
/ ``skipped`` / ``error``), ``pose`` (the API's ``{x, y, z, yaw_deg, pitch_deg, roll_deg}``),
``accuracy_m``, ``covariance`` (6 x 6 row-major over x, y, z, roll, pitch, yaw: m^2, rad^2),
``track`` (the fused track, as the API answers it), ``method``, ``lamps_used``, ``lamps_seen``,
``latency_ms`` (capture to answer), ``edge_ms`` (CPU ms the robot spent decoding the frame),
``bytes_sent``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import socket
import sys
from pathlib import Path
from typing import Any, TextIO

log = logging.getLogger("vlp.agent")

ROS_TOPIC = "/vlp/pose"
ROS_TYPE = "geometry_msgs/PoseWithCovarianceStamped"
ORIENTATION_VAR_RAD2 = math.radians(2.0) ** 2


def covariance(record: dict[str, Any]) -> list[float] | None:
    """6 x 6 row-major (x, y, z, roll, pitch, yaw): the track's xy covariance where there is
    one, else the fix's accuracy, isotropic; orientation 2 degrees."""
    acc = record.get("accuracy_m")
    if acc is None:
        return None
    cov = [0.0] * 36
    track = record.get("track") or {}
    cxy = track.get("cov_xy")
    if cxy:
        cov[0], cov[1], cov[6], cov[7] = cxy[0][0], cxy[0][1], cxy[1][0], cxy[1][1]
    else:
        cov[0] = cov[7] = acc * acc
    cov[14] = acc * acc
    cov[21] = cov[28] = cov[35] = ORIENTATION_VAR_RAD2
    return [round(c, 9) for c in cov]


def quaternion(yaw_deg: float, pitch_deg: float, roll_deg: float) -> dict[str, float]:
    """ZYX (yaw, pitch, roll) to a unit quaternion."""
    y, p, r = (math.radians(a) / 2.0 for a in (yaw_deg, pitch_deg, roll_deg))
    cy, sy, cp, sp, cr, sr = (
        math.cos(y),
        math.sin(y),
        math.cos(p),
        math.sin(p),
        math.cos(r),
        math.sin(r),
    )
    return {
        "x": sr * cp * cy - cr * sp * sy,
        "y": cr * sp * cy + sr * cp * sy,
        "z": cr * cp * sy - sr * sp * cy,
        "w": cr * cp * cy + sr * sp * sy,
    }


def ros_message(record: dict[str, Any], frame_id: str = "map") -> dict[str, Any] | None:
    """The ``PoseWithCovarianceStamped`` of a record: the fused track's x, y, yaw where there
    is one, the fix's otherwise."""
    pose = record.get("pose")
    track = record.get("track") or {}
    if pose is None and track.get("x") is None:
        return None
    pose = pose or {}
    x = track.get("x") if track.get("x") is not None else pose.get("x")
    y = track.get("y") if track.get("y") is not None else pose.get("y")
    z = pose.get("z") if pose.get("z") is not None else (track.get("z") or 0.0)
    yaw = track.get("yaw_deg") if track.get("yaw_deg") is not None else pose.get("yaw_deg", 0.0)
    ts = float(record["ts"])
    sec = int(ts)
    return {
        "header": {
            "stamp": {"sec": sec, "nanosec": int(round((ts - sec) * 1e9)) % 1_000_000_000},
            "frame_id": frame_id,
        },
        "pose": {
            "pose": {
                "position": {"x": x, "y": y, "z": z},
                "orientation": quaternion(
                    yaw or 0.0, pose.get("pitch_deg", 0.0), pose.get("roll_deg", 0.0)
                ),
            },
            "covariance": covariance(record) or [0.0 if i % 7 else 1e6 for i in range(36)],
        },
    }


class Output:
    async def start(self) -> None:
        return None

    def write(self, record: dict[str, Any]) -> None:
        raise NotImplementedError

    async def close(self) -> None:
        return None


class JsonlOutput(Output):
    """``jsonl`` (stdout) or ``jsonl:PATH``."""

    def __init__(self, path: str | None) -> None:
        self.path = path
        self.fh: TextIO = sys.stdout
        if path and path != "-":
            Path(path).expanduser().parent.mkdir(parents=True, exist_ok=True)
            self.fh = Path(path).expanduser().open("a", encoding="utf-8", buffering=1)

    def write(self, record: dict[str, Any]) -> None:
        self.fh.write(json.dumps(record, separators=(",", ":")) + "\n")
        self.fh.flush()

    async def close(self) -> None:
        if self.fh is not sys.stdout:
            self.fh.close()


class UdpOutput(Output):
    """``udp://HOST:PORT``: one JSON record a datagram."""

    def __init__(self, host: str, port: int) -> None:
        self.addr = (host, port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def write(self, record: dict[str, Any]) -> None:
        with contextlib.suppress(OSError):
            self.sock.sendto(json.dumps(record, separators=(",", ":")).encode(), self.addr)

    async def close(self) -> None:
        self.sock.close()


class RosbridgeOutput(Output):
    """``rosbridge://HOST:PORT[/TOPIC]``: advertise, then publish each pose (reconnecting)."""

    def __init__(self, host: str, port: int, topic: str = ROS_TOPIC) -> None:
        self.url = f"ws://{host}:{port}"
        self.topic = topic
        self.queue: asyncio.Queue[dict[str, Any] | None] = asyncio.Queue(256)
        self.task: asyncio.Task[None] | None = None
        self.published = 0

    async def start(self) -> None:
        self.task = asyncio.create_task(self._run())

    def write(self, record: dict[str, Any]) -> None:
        msg = ros_message(record)
        if msg is None:
            return
        with contextlib.suppress(asyncio.QueueFull):
            self.queue.put_nowait(msg)

    async def _run(self) -> None:
        from websockets.asyncio.client import connect
        from websockets.exceptions import WebSocketException

        advertise = {"op": "advertise", "topic": self.topic, "type": ROS_TYPE, "id": "vlp-agent"}
        msg: dict[str, Any] | None = None
        while True:
            try:
                async with connect(self.url, open_timeout=5) as ws:
                    await ws.send(json.dumps(advertise))
                    while True:
                        if msg is None:
                            msg = await self.queue.get()
                        if msg is None:
                            await ws.send(json.dumps({"op": "unadvertise", "topic": self.topic}))
                            return
                        await ws.send(
                            json.dumps({"op": "publish", "topic": self.topic, "msg": msg})
                        )
                        self.published += 1
                        msg = None
            except (OSError, WebSocketException, TimeoutError) as exc:
                log.warning("rosbridge %s: %s", self.url, exc)
                await asyncio.sleep(1.0)

    async def close(self) -> None:
        if self.task is None:
            return
        with contextlib.suppress(asyncio.QueueFull):
            self.queue.put_nowait(None)
        try:
            await asyncio.wait_for(self.task, 5.0)
        except TimeoutError:
            self.task.cancel()


def open_output(spec: str) -> Output:
    if spec == "jsonl" or spec.startswith("jsonl:"):
        return JsonlOutput(spec[len("jsonl:") :] or None if ":" in spec else None)
    for scheme, cls in (("udp://", UdpOutput), ("rosbridge://", RosbridgeOutput)):
        if spec.startswith(scheme):
            rest = spec[len(scheme) :]
            hostport, _, topic = rest.partition("/")
            host, _, port = hostport.rpartition(":")
            if not port.isdigit():
                raise ValueError(f"{spec}: needs HOST:PORT")
            if cls is RosbridgeOutput:
                return RosbridgeOutput(
                    host or "127.0.0.1", int(port), "/" + topic if topic else ROS_TOPIC
                )
            return UdpOutput(host or "127.0.0.1", int(port))
    raise ValueError(
        f"unknown output {spec!r}: jsonl[:PATH], udp://HOST:PORT, rosbridge://HOST:PORT"
    )
