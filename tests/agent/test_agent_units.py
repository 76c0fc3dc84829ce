"""The agent's pieces without a server: ROS image encodings, the robot's pose from JSON lines
and from a bag's pose topic, the survey sample's camera pose, the tracker's motion prediction."""

from __future__ import annotations

import base64
import math
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from app.agent.frames import Frame
from app.agent.local import Seen
from app.agent.ros import image_to_grey, yaw_deg_of
from app.agent.runner import Agent
from app.agent.sensors import SensorBuffer
from app.positioning.geometry import Pose, gravity_in_camera


def _image_msg(data: bytes, h: int, w: int, enc: str, step: int, big: int = 0) -> dict:
    return {
        "height": h,
        "width": w,
        "encoding": enc,
        "is_bigendian": big,
        "step": step,
        "data": base64.b64encode(data).decode(),
    }


def test_image_encodings() -> None:
    rng = np.random.default_rng(0)
    grey = rng.integers(0, 256, (6, 8), dtype=np.uint8)
    bgr = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    # mono8 with padding at the end of each row
    padded = np.zeros((6, 12), np.uint8)
    padded[:, :8] = grey
    assert (image_to_grey(_image_msg(padded.tobytes(), 6, 8, "mono8", 12), False) == grey).all()
    mono16 = (grey.astype(np.uint16) << 8).astype(">u2")
    got = image_to_grey(_image_msg(mono16.tobytes(), 6, 8, "mono16", 16, big=1), False)
    assert (got == grey).all()
    for enc, img in (
        ("bgr8", bgr),
        ("rgb8", bgr[:, :, ::-1]),
        ("bgra8", cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA)),
    ):
        data = np.ascontiguousarray(img).tobytes()
        got = image_to_grey(_image_msg(data, 6, 8, enc, 8 * img.shape[2]), False)
        assert np.abs(got.astype(int) - grey).max() <= 1, enc
    yuyv = np.zeros((6, 8, 2), np.uint8)
    yuyv[:, :, 0] = grey  # Y in every other byte
    yuyv[:, :, 1] = 128
    got = image_to_grey(_image_msg(yuyv.tobytes(), 6, 8, "yuyv", 16), False)
    assert (got == grey).all()
    ok, png = cv2.imencode(".png", grey)
    assert (image_to_grey({"format": "png", "data": png.tobytes()}, True) == grey).all()
    with pytest.raises(ValueError, match="not supported"):
        image_to_grey(_image_msg(grey.tobytes(), 6, 8, "32FC1", 8), False)
    with pytest.raises(ValueError, match="rows"):
        image_to_grey(_image_msg(grey.tobytes()[:10], 6, 8, "mono8", 8), False)


def test_yaw_of_quaternion() -> None:
    for yaw in (-170.0, -30.0, 0.0, 45.0, 179.0):
        q = {
            "x": 0.0,
            "y": 0.0,
            "z": math.sin(math.radians(yaw) / 2),
            "w": math.cos(math.radians(yaw) / 2),
        }
        assert yaw_deg_of(q) == pytest.approx(yaw)


def test_pose_lines_interpolated_across_the_wrap() -> None:
    buf = SensorBuffer()
    buf.add_line('{"t": 10.0, "pose": {"x": 1.0, "y": 2.0, "yaw_deg": 170.0}}')
    buf.add_line('{"t": 10.2, "pose": {"x": 2.0, "y": 2.0, "z": 0.1, "yaw_deg": -170.0}}')
    rp = buf.at(10.1)["robot_pose"]
    assert rp["x"] == pytest.approx(1.5) and rp["z"] == pytest.approx(0.05)
    assert abs(rp["yaw_deg"]) == pytest.approx(180.0)  # through 180, not through 0
    assert "robot_pose" not in buf.at(20.0)  # too far from any sample
    buf.add_line('{"t": 11.0, "pose": {"x": "nan", "y": 0}}')
    assert buf.rejected == 1


def test_survey_sample_camera_pose() -> None:
    """The camera 0.1 m ahead and 0.3 m above the base, turned 90 degrees; pitch and roll from
    a tilted camera's gravity give back the tilt."""
    fake = SimpleNamespace(cfg=SimpleNamespace(camera_mount=[0.1, 0.0, 0.3, 90.0]))
    truth = Pose.from_ypr(0.0, 0.0, 0.0, 120.0, 3.0, -2.0)
    g = gravity_in_camera(truth.r_wc).tolist()
    sensors = {"robot_pose": {"x": 1.0, "y": 2.0, "z": 0.0, "yaw_deg": 30.0}, "gravity_cam": g}
    seen = [
        Seen("0101", (10.0, 20.0), (0, 0, 5, 5), "itf", True),
        Seen(None, (30.0, 40.0), (0, 0, 5, 5), "fdma", True, 2500.0),
        Seen("0102", (50.0, 60.0), (0, 0, 5, 5), "itf", False),  # at the border: left out
        Seen(None, (70.0, 80.0), (0, 0, 5, 5), "undecoded", True),
    ]
    frame = Frame(0, 100.0, np.zeros((2, 2), np.uint8), stamp=50.0)
    sample = Agent.survey_sample(fake, frame, seen, sensors)  # type: ignore[arg-type]
    assert sample is not None and sample["ts"] == 50.0
    p = sample["pose"]
    assert p["x"] == pytest.approx(1.0 + 0.1 * math.cos(math.radians(30)), abs=1e-5)
    assert p["y"] == pytest.approx(2.0 + 0.1 * math.sin(math.radians(30)), abs=1e-5)
    assert p["z"] == pytest.approx(0.3) and p["yaw_deg"] == pytest.approx(120.0)
    assert p["pitch_deg"] == pytest.approx(3.0, abs=1e-3)
    assert p["roll_deg"] == pytest.approx(-2.0, abs=1e-3)
    assert sample["detections"] == [
        {"u": 10.0, "v": 20.0, "uid": "0101"},
        {"u": 30.0, "v": 40.0, "frequency_hz": 2500.0},
    ]
    assert Agent.survey_sample(fake, frame, seen, {}) is None  # type: ignore[arg-type]


def test_bag_pose_topic_wins(tmp_path: Path) -> None:
    """A PoseStamped topic is the robot's pose over the odometry's."""
    pytest.importorskip("rosbags")
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from app.agent.ros import BagSource

    ts = get_typestore(Stores.LATEST)
    T = ts.types

    def header(t: float) -> object:
        return T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=int(t), nanosec=int((t % 1) * 1e9)),
            frame_id="map",
        )

    with Writer(tmp_path / "b", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        ci = w.add_connection("/cam/compressed", "sensor_msgs/msg/CompressedImage", typestore=ts)
        cp = w.add_connection("/slam/pose", "geometry_msgs/msg/PoseStamped", typestore=ts)
        ok, png = cv2.imencode(".png", np.full((8, 8), 7, np.uint8))
        for k in range(3):
            t = 100.0 + 0.1 * k
            pose = T["geometry_msgs/msg/PoseStamped"](
                header=header(t - 0.01),
                pose=T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=float(k), y=0.0, z=0.0),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                ),
            )
            w.write(cp, int((t - 0.01) * 1e9), ts.serialize_cdr(pose, cp.msgtype))
            img = T["sensor_msgs/msg/CompressedImage"](
                header=header(t), format="png", data=png.ravel()
            )
            w.write(ci, int(t * 1e9), ts.serialize_cdr(img, ci.msgtype))
        pose = T["geometry_msgs/msg/PoseStamped"](
            header=header(100.29),
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=3.0, y=0.0, z=0.0),
                orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            ),
        )
        w.write(cp, int(100.29 * 1e9), ts.serialize_cdr(pose, cp.msgtype))
    src = BagSource(f"bag:{tmp_path / 'b'}", rate=100.0, topics={})
    assert "pose /slam/pose" in src.describe()
    frames = list(src.frames())
    src.close()
    assert len(frames) == 3
    for k, f in enumerate(frames):
        assert f.sensors is not None and int(f.image[0, 0]) == 7
        assert f.sensors["robot_pose"]["x"] == pytest.approx(k + 0.1, abs=1e-6)  # 10 ms later


def test_dead_reckoning_integrates_v_and_omega_from_the_start_pose() -> None:
    """A robot reporting only v = 0.5 m/s and omega = 0.5 rad/s drives a circle of radius 1 m
    from (1, 2) heading +y: the integrated pose follows it, and its covariance grows."""
    buf = SensorBuffer()
    buf.start_dead_reckoning(1.0, 2.0, 90.0)
    dt = 0.01
    for k in range(int(round(math.pi / 0.5 / dt)) + 1):  # half a turn: pi rad at 0.5 rad/s
        buf.add_line(f'{{"t": {k * dt:.4f}, "v": 0.5, "omega": 0.5}}')
    t_end = math.pi / 0.5
    rp = buf.at(t_end)["robot_pose"]
    # centre of the circle at (0, 2): half a turn later the robot is at (-1, 2), heading -y
    assert rp["x"] == pytest.approx(-1.0, abs=0.01) and rp["y"] == pytest.approx(2.0, abs=0.01)
    assert (rp["yaw_deg"] + 90.0 + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=0.5)  # -y
    cov = np.array(rp["cov"])
    assert cov[0, 0] == pytest.approx(0.02**2 * 0.5 * t_end, rel=0.05)  # grows with distance
    assert cov[3, 3] == pytest.approx(1.0 * 0.5 * t_end, rel=0.05)  # and with the angle turned
    # the robot's own pose replaces the integration, which goes on from it
    buf.add_line(f'{{"t": {t_end + 0.01:.4f}, "pose": {{"x": 5.0, "y": 5.0, "yaw_deg": 0.0}}}}')
    buf.add_line(f'{{"t": {t_end + 0.01:.4f}, "v": 1.0, "omega": 0.0}}')  # from then on, straight
    buf.add_line(f'{{"t": {t_end + 1.01:.4f}, "v": 1.0, "omega": 0.0}}')
    buf.add_line(f'{{"t": {t_end + 2.01:.4f}, "v": 1.0, "omega": 0.0}}')
    rp = buf.at(t_end + 2.01)["robot_pose"]
    assert rp["y"] == pytest.approx(5.0, abs=1e-4) and rp["x"] == pytest.approx(7.0, abs=1e-4)
    buf.add_line(f'{{"t": {t_end + 1.5:.4f}, "v": 3.0, "omega": 1.0}}')  # late: not integrated
    assert buf.at(t_end + 2.01)["robot_pose"] == rp


def test_survey_start_needs_a_survey_and_three_or_four_numbers() -> None:
    from app.agent.config import ConfigError, build_config

    base = {"server": "http://127.0.0.1:1", "agent_id": 1, "token": "t", "camera": "c.json",
            "source": "folder"}  # fmt: skip
    with pytest.raises(ConfigError, match="survey_start needs survey"):
        build_config(None, base | {"survey_start": [0.0, 0.0, 0.0]})
    with pytest.raises(ConfigError, match="x, y, yaw_deg"):
        build_config(None, base | {"survey": 3, "survey_start": [0.0, 0.0]})
    cfg = build_config(None, base | {"survey": 3, "survey_start": [1.0, 2.0, 90.0]})
    assert cfg.survey_start == [1.0, 2.0, 90.0]


def test_peak_rss_is_the_agent_s_own_not_its_parent_s() -> None:
    """Linux's ``ru_maxrss`` carries the parent's resident memory at the fork across ``exec``:
    an agent started by a process holding 300 MB said 300 MB. ``peak_rss_mb`` reads the
    process's own high-water mark."""
    import subprocess
    import sys

    ballast = np.ones(300 * 2**20 // 8)  # 300 MB, every page touched
    code = "from app.agent.runner import peak_rss_mb; print(peak_rss_mb())"
    cp = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert float(ballast[-1]) == 1.0
    assert 10.0 < float(cp.stdout) < 200.0, cp.stdout


def test_the_agent_imports_no_server_code() -> None:
    """``vlp agent`` (``app.cli`` and the runner) loads none of the server's web, database or
    settings stack, nor prometheus_client without ``--metrics-port``: resident memory."""
    import json
    import subprocess
    import sys

    code = (
        "import json, sys; import app.cli, app.agent.runner; "
        "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules} | set(sys.modules))))"
    )
    cp = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    loaded = set(json.loads(cp.stdout))
    heavy = {"fastapi", "starlette", "sqlalchemy", "scipy", "pydantic", "pydantic_settings",
             "prometheus_client", "anyio", "app.core", "app.api", "app.db", "app.services",
             "app.positioning.synth"}  # fmt: skip
    assert not loaded & heavy, sorted(loaded & heavy)


class _FakeSocket:
    """What ``IngestLink._read`` reads: text messages, then a normal close."""

    close_code = 1000
    close_reason = ""

    def __init__(self, texts: list[str]) -> None:
        self.texts = texts

    async def __aiter__(self):  # type: ignore[no-untyped-def]
        for text in self.texts:
            yield text


def test_a_pushed_lamps_changed_is_no_answer_and_reaches_on_notice() -> None:
    """The server's ``lamps_changed`` on the ingest socket (no id) goes to ``on_notice``; the
    unanswered frames stay unanswered until their own replies come (flow control)."""
    import asyncio
    import json

    from app.agent.transport import Answer, IngestLink, Outgoing

    answers: list[Answer] = []
    notices: list[dict[str, object]] = []
    link = IngestLink("ws://unused", answers.append, on_notice=notices.append)
    for i in (1, 2):
        link.in_flight[i] = Outgoing(i, None, {})
    push = json.dumps({"type": "lamps_changed", "seq": 41})
    ws = _FakeSocket([push])
    asyncio.run(link._read(ws))  # type: ignore[arg-type]
    assert notices == [{"type": "lamps_changed", "seq": 41}] and answers == []
    assert sorted(link.in_flight) == [1, 2] and link.stats.notices == 1
    ack = json.dumps({"type": "ack", "id": 2, "seq": 42, "result": {"pose": None}})
    asyncio.run(link._read(_FakeSocket([ack, push])))  # type: ignore[arg-type]
    assert [(a.kind, a.out.id) for a in answers] == [("ack", 2)]
    assert sorted(link.in_flight) == [1] and len(notices) == 2


def test_the_agent_refreshes_its_registry_on_a_notice_and_a_reconnect() -> None:
    import asyncio

    agent = SimpleNamespace(_refresh_now=asyncio.Event())
    Agent.on_notice(agent, {"type": "something_else"})  # type: ignore[arg-type]
    assert not agent._refresh_now.is_set()
    Agent.on_notice(agent, {"type": "lamps_changed", "seq": 3})  # type: ignore[arg-type]
    assert agent._refresh_now.is_set()
    agent._refresh_now.clear()
    Agent.on_reconnect(agent)  # type: ignore[arg-type]
    assert agent._refresh_now.is_set()


def test_a_failed_registry_check_is_retried_soon() -> None:
    """A refresh that fails (the server restarting) is tried again after about 1 s, not a
    whole period (30 s) later; once it succeeds the period is back."""
    import asyncio
    import time

    import httpx

    calls: list[float] = []

    class FlakyRegistry:
        async def refresh(self, client: object) -> bool:
            calls.append(time.monotonic())
            if len(calls) < 3:
                raise httpx.ConnectError("refused")
            return False

    async def scenario() -> None:
        agent = SimpleNamespace(
            cfg=SimpleNamespace(registry_refresh_s=30.0),
            _refresh_now=asyncio.Event(),
            registry=FlakyRegistry(),
        )
        agent._refresh_now.set()  # a reconnect asks for a check
        task = asyncio.create_task(Agent._refresh_loop(agent, None))  # type: ignore[arg-type]
        await asyncio.sleep(3.6)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    asyncio.run(scenario())
    assert len(calls) == 3, calls  # at once, after 1 s, after 2 s; then the 30 s period
    gaps = [b - a for a, b in zip(calls, calls[1:], strict=False)]
    assert 0.9 < gaps[0] < 1.6 and 1.9 < gaps[1] < 2.8, gaps


def test_partial_views_are_off_unless_asked(tmp_path: Path) -> None:
    """``--partial-views`` (toml ``partial_views``) turns the tracker's accumulation on; the
    default keeps the robot's CPU a frame (bench.agent: 5 ms tracked, 21 with it)."""
    import json

    from typer.testing import CliRunner

    from app.agent.config import build_config
    from app.agent.local import LocalDecoder
    from app.cli import cli

    base = {"server": "http://127.0.0.1:1", "agent_id": 1, "token": "t", "camera": "c.json",
            "source": "folder"}  # fmt: skip
    assert build_config(None, base).partial_views is False
    assert build_config(None, base | {"partial_views": True}).partial_views is True
    toml = tmp_path / "agent.toml"
    toml.write_text("partial_views = true\n")
    assert build_config(toml, base).partial_views is True
    assert build_config(toml, base | {"partial_views": False}).partial_views is False  # flag wins
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 32,
                               "cy": 24}))  # fmt: skip
    from app.agent.config import load_camera

    assert LocalDecoder(load_camera(cam)).tracker.accumulate is False
    assert LocalDecoder(load_camera(cam), accumulate=True).tracker.accumulate is True
    help_text = CliRunner().invoke(cli, ["agent", "--help"], terminal_width=200).output
    assert "--partial-views" in help_text
