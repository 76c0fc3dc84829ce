"""``vlp agent`` with ROS sources, survey mode and metrics, end to end against a real
``vlp serve`` (SQLite in a tmp dir): a rosbag2 written here (MCAP with ``sensor_msgs/Image``,
sqlite3 with ``CompressedImage``; IMU and odometry on their own clocks), a live ROS graph
through a rosbridge v2 server stood up here, a survey driven from a bag, the agent's
Prometheus metrics scraped while it runs, and the registry refreshed by ETag and on
``lamps_changed``."""

from __future__ import annotations

import json
import math
import subprocess
import time
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from app.positioning.geometry import Pose, gravity_in_camera
from bench.faults.harness import ADMIN_HEADERS, server
from bench.loadgen.servers import free_port
from tests.agent.rosbag import T0, omega_at, v_at, write_bag
from tests.agent.rosbridge import Rosbridge
from tests.agent.scene import (
    HEIGHT_M,
    REPO,
    agent_cmd,
    drive_poses,
    errors_m,
    read_jsonl,
    render_drive,
    run_agent,
    setup_server,
)

pytest.importorskip("rosbags")

N_FRAMES = 10


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    folder = tmp_path_factory.mktemp("agent-ros-scene")
    sc = render_drive(folder, N_FRAMES)
    sc["folder"] = folder
    sc["poses"] = drive_poses(N_FRAMES)
    frames = sorted(sc["frames"].glob("*.png"))
    sc["mcap"] = write_bag(folder / "drive-mcap", frames, sc["poses"], storage="mcap")
    sc["db3"] = write_bag(
        folder / "drive-db3", frames, sc["poses"], storage="sqlite3", compressed=True
    )
    return sc


@pytest.fixture(scope="module")
def live(scene: dict[str, Any], tmp_path_factory: pytest.TempPathFactory) -> Any:
    work = tmp_path_factory.mktemp("agent-ros-server")
    with server(work) as srv:
        agent_id, token = setup_server(srv.base_url)
        yield srv, agent_id, token


def _check_bag_run(records: list[dict[str, Any]], scene: dict[str, Any]) -> None:
    records.sort(key=lambda r: r["frame"])
    assert [r["frame"] for r in records] == list(range(N_FRAMES))
    assert all(r["status"] == "ok" for r in records), [
        (r["status"], r.get("detail")) for r in records
    ]
    errs = errors_m(records, scene["truth"])
    assert sum(errs) / len(errs) < 0.03, errs
    for r in records:
        assert {"x", "y", "z", "yaw_deg", "pitch_deg", "roll_deg"} <= set(r["pose"])
        rel = r["stamp"] - T0  # the recorded clock, beside the replayed one
        assert abs(rel - 0.1 * r["frame"]) < 1e-5
        assert abs(r["ts"] - time.time()) < 120  # restamped: a live robot to the server
        # odometry at 50 Hz and the IMU at 100 Hz on their own clocks, interpolated to the stamp
        assert r["odometry"]["v"] == pytest.approx(v_at(rel), abs=2e-4)
        assert r["odometry"]["omega"] == pytest.approx(omega_at(rel), abs=2e-4)
        np.testing.assert_allclose(r["gravity_cam"], scene["gravity"], atol=1e-4)


@pytest.mark.parametrize("kind", ["mcap", "db3"])
def test_bag_source(scene: dict[str, Any], live: Any, kind: str, tmp_path: Path) -> None:
    """No --gravity: the IMU gives it; the poses match the truth; MCAP by its file, the
    sqlite3 bag (CompressedImage PNG) as bag:FOLDER."""
    srv, agent_id, token = live
    out = tmp_path / "out.jsonl"
    src = str(scene[kind]["file"]) if kind == "mcap" else f"bag:{scene['folder'] / 'drive-db3'}"
    cp = run_agent(
        agent_cmd(
            srv.base_url,
            agent_id,
            token,
            scene["folder"],
            src,
            "--rate",
            "10",
            "--output",
            f"jsonl:{out}",
            "-v",
        )
    )
    assert cp.returncode == 0, cp.stderr
    assert "imu /imu/data" in cp.stderr and "odometry /odom" in cp.stderr
    _check_bag_run(read_jsonl(out), scene)


def test_bag_imu_orientation_and_errors(tmp_path: Path) -> None:
    """A tilting camera whose IMU reports its orientation: gravity at each stamp is the true
    one; a bag without images and a missing topic are clear errors."""
    from app.agent.frames import NoFramesError
    from app.agent.ros import BagSource

    frames = []
    for i in range(4):
        p = tmp_path / f"f{i}.png"
        cv2.imwrite(str(p), np.full((48, 64), 10 * i, np.uint8))
        frames.append(p)
    poses = [Pose.from_ypr(0.1 * i, 0.0, 0.2, 10.0 * i, 4.0 + 2 * i, -3.0 + i) for i in range(4)]
    info = write_bag(tmp_path / "tilt", frames, poses, storage="sqlite3", imu_orientation=True)
    src = BagSource(str(info["file"]), rate=100.0, topics={})
    got = list(src.frames())
    src.close()
    assert [f.index for f in got] == [0, 1, 2, 3]
    for f in got:
        assert int(f.image[0, 0]) == 10 * f.index
        g = gravity_in_camera(poses[f.index].r_wc)
        np.testing.assert_allclose(f.sensors["gravity_cam"], g, atol=1e-5)
        rp = f.sensors["robot_pose"]
        assert rp["yaw_deg"] == pytest.approx(10.0 * f.index, abs=0.3)
    with pytest.raises(NoFramesError, match="no topic /nope"):
        BagSource(str(info["file"]), rate=None, topics={"image": "/nope"})
    with pytest.raises(NoFramesError, match="no such bag"):
        BagSource(str(tmp_path / "missing.mcap"), rate=None, topics={})


def test_rosbridge_source(scene: dict[str, Any], live: Any, tmp_path: Path) -> None:
    """Images, IMU and odometry subscribed over rosbridge v2; the poses go back to the same
    bridge on /vlp/pose."""
    srv, agent_id, token = live
    images = [
        cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted(scene["frames"].glob("*.png"))
    ]
    truth = [(float(p.position[0]), float(p.position[1]), p.ypr()[0]) for p in scene["poses"]]
    ros = Rosbridge(images, truth, rate=4.0, gravity=scene["gravity"])
    out = tmp_path / "out.jsonl"
    try:
        cp = run_agent(
            agent_cmd(
                srv.base_url,
                agent_id,
                token,
                scene["folder"],
                f"rosbridge://127.0.0.1:{ros.port}",
                "--max-frames",
                "8",
                "--output",
                f"jsonl:{out}",
                "--output",
                f"rosbridge://127.0.0.1:{ros.port}",
                "-v",
            )
        )
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not any(o["op"] == "publish" for o in ros.ops):
            time.sleep(0.05)
    finally:
        ros.close()
    assert cp.returncode == 0, cp.stderr
    subs = {o["topic"]: o for o in ros.ops if o["op"] == "subscribe"}
    assert subs["/camera/image_raw"]["type"] == "sensor_msgs/Image"
    assert subs["/imu/data"]["type"] == "sensor_msgs/Imu"
    assert subs["/odom"]["type"] == "nav_msgs/Odometry"
    records = read_jsonl(out)
    assert [r["frame"] for r in sorted(records, key=lambda r: r["frame"])] == list(range(8))
    ok = [r for r in records if r["status"] == "ok"]
    assert len(ok) >= 6, [r["status"] for r in records]
    errs = []
    for r in ok:
        i = ros.index_of(r["ts"])  # a live image's ts is its header stamp
        assert i is not None
        t = scene["truth"][i]
        errs.append(math.hypot(r["pose"]["x"] - t[0], r["pose"]["y"] - t[1]))
        assert r["odometry"]["v"] == pytest.approx(0.25)
        np.testing.assert_allclose(r["gravity_cam"], scene["gravity"], atol=1e-3)
    assert sum(errs) / len(errs) < 0.03, errs
    pubs = [o for o in ros.ops if o["op"] == "publish" and o["topic"] == "/vlp/pose"]
    assert len(pubs) == len(ok)


def test_rosbridge_source_unreachable(scene: dict[str, Any], live: Any) -> None:
    srv, agent_id, token = live
    port = free_port()
    cp = run_agent(
        agent_cmd(
            srv.base_url,
            agent_id,
            token,
            scene["folder"],
            f"rosbridge://127.0.0.1:{port}",
            "--frame-timeout",
            "2",
        )
    )
    assert cp.returncode == 5, cp.stderr
    assert "no image on /camera/image_raw" in cp.stderr and "link down" in cp.stderr


def _new_survey(base: str, agent_id: int) -> int:
    r = httpx.post(
        f"{base}/api/v1/surveys",
        headers=ADMIN_HEADERS,
        json={"agent_id": agent_id, "floor": "testbed", "lamp_height_m": 2.04},
    )
    assert r.status_code == 201, r.text
    return int(r.json()["id"])


def _solved_to_the_registry(base: str, survey_id: int, at_least: int) -> None:
    """The survey solved: at least ``at_least`` lamps, each within 3 cm of its registry
    entry under its own UID."""
    r = httpx.post(f"{base}/api/v1/surveys/{survey_id}/solve", headers=ADMIN_HEADERS, timeout=60)
    assert r.status_code == 200, r.text
    lamps = r.json()["lamps"]
    assert len(lamps) >= at_least, r.json()
    for lp in lamps:
        assert lp["registry_uid"] == lp["uid"]
        assert lp["registry_delta_m"] < 0.03, lp


def test_survey_from_bag(scene: dict[str, Any], live: Any, tmp_path: Path) -> None:
    """--survey: samples (decoded lamps with the odometry's pose, the camera 0.2 m above the
    base) instead of observations; solved on the server, the lamps are where the registry has
    them."""
    srv, agent_id, token = live
    base = srv.base_url
    survey_id = _new_survey(base, agent_id)
    out = tmp_path / "out.jsonl"
    cp = run_agent(
        agent_cmd(
            base,
            agent_id,
            token,
            scene["folder"],
            str(scene["mcap"]["file"]),
            "--rate",
            "20",
            "--survey",
            str(survey_id),
            "--camera-mount",
            f"0,0,{HEIGHT_M},0",
            "--output",
            f"jsonl:{out}",
            "-v",
        )
    )
    assert cp.returncode == 0, cp.stderr
    records = read_jsonl(out)
    assert len(records) == N_FRAMES
    sampled = [r for r in records if r["status"] == "sampled"]
    assert len(sampled) == N_FRAMES, [r["status"] for r in records]
    for r in sampled:
        t = scene["truth"][r["frame"]]
        assert math.hypot(r["pose"]["x"] - t[0], r["pose"]["y"] - t[1]) < 0.01
        assert r["pose"]["z"] == pytest.approx(HEIGHT_M, abs=1e-6)
    summary = json.loads(cp.stderr.split("summary ", 1)[1].splitlines()[0])
    assert (
        summary["survey"]["posted"] == N_FRAMES and summary["survey"]["server_samples"] == N_FRAMES
    )
    assert "ingest" not in summary["links"]  # no observations were sent
    _solved_to_the_registry(base, survey_id, 4)


def test_survey_refused(scene: dict[str, Any], live: Any) -> None:
    srv, agent_id, token = live
    cp = run_agent(
        agent_cmd(
            srv.base_url,
            agent_id,
            token,
            scene["folder"],
            str(scene["mcap"]["file"]),
            "--survey",
            "9999",
        )
    )
    assert cp.returncode == 6, cp.stderr
    assert "survey 9999 does not exist" in cp.stderr


def _scrape(port: int) -> dict[str, float]:
    text = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=2).text
    out = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            name, _, value = line.rpartition(" ")
            out[name] = float(value)
    return out


def test_metrics_port_and_registry_refresh(
    scene: dict[str, Any], live: Any, tmp_path: Path
) -> None:
    """--metrics-port is scraped while the agent runs; the registry is checked by ETag (304s)
    and refetched at once on lamps_changed (--stream-token, an admin token here)."""
    srv, agent_id, token = live
    port = free_port()
    frames = sorted(scene["frames"].glob("*.png"))
    loop_dir = tmp_path / "loop"
    loop_dir.mkdir()
    for k in range(3):
        for i, f in enumerate(frames):
            (loop_dir / f"f{k}{i:02d}.png").symlink_to(f)
    out = tmp_path / "out.jsonl"
    proc = subprocess.Popen(
        agent_cmd(
            srv.base_url,
            agent_id,
            token,
            scene["folder"],
            str(loop_dir),
            "--rate",
            "5",
            "--output",
            f"jsonl:{out}",
            "--gravity",
            ",".join(f"{c:.6f}" for c in scene["gravity"]),
            "--metrics-port",
            str(port),
            "--registry-refresh",
            "0.5",
            "--stream-token",
            ADMIN_HEADERS["Authorization"].split()[1],
            "-v",
        ),
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        m: dict[str, float] = {}
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                m = _scrape(port)
            except httpx.HTTPError:
                m = {}
            if m.get("vlp_agent_fixes_total", 0) >= 3:
                break
            time.sleep(0.3)
        assert m.get("vlp_agent_fixes_total", 0) >= 3, m
        assert m['vlp_agent_link_up{link="ingest"}'] == 1.0
        assert m['vlp_agent_link_state{link="ingest",state="up"}'] == 1.0
        assert m["vlp_agent_frames_total"] >= m["vlp_agent_fixes_total"]
        assert m["vlp_agent_decode_ms_count"] == m["vlp_agent_frames_total"]
        assert m["vlp_agent_latency_ms_count"] >= 3
        assert m["vlp_agent_lamps_seen"] >= 3
        assert m["vlp_agent_fps"] > 0.5  # a folder paced at 5 Hz (late frames catch up)
        assert m["vlp_agent_registry_lamps"] == 9
        assert m['vlp_agent_buffer_dropped_total{link="ingest"}'] == 0
        assert m['vlp_agent_messages_total{link="ingest",outcome="acked"}'] >= 3
        # the periodic refresh (every 0.5 s) finds the list unchanged: 304
        key = 'vlp_agent_registry_refreshes_total{result="not_modified"}'
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and _scrape(port).get(key, 0) < 1:
            time.sleep(0.1)
        assert _scrape(port).get(key, 0) >= 1
        # a lamp is added: the stream's lamps_changed has the agent fetch the registry now
        r = httpx.post(
            f"{srv.base_url}/api/v1/lamps",
            headers=ADMIN_HEADERS,
            json={"uid": "0999", "x": 9.0, "y": 9.0, "z": 2.04, "floor": "testbed"},
        )
        assert r.status_code == 201, r.text
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and _scrape(port)["vlp_agent_registry_lamps"] != 10:
            time.sleep(0.1)
        m = _scrape(port)
        assert m["vlp_agent_registry_lamps"] == 10
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        httpx.delete(f"{srv.base_url}/api/v1/lamps/0999", headers=ADMIN_HEADERS)
    assert proc.returncode == 0, stderr
    assert "lamps_changed: refreshing the registry" in stderr


def test_survey_while_the_server_is_away(scene: dict[str, Any], tmp_path: Path) -> None:
    """The server is down when the survey drive starts and comes back 1.5 s later: the samples
    wait, are retried with backoff and land once each."""
    from bench.faults.harness import server_env
    from bench.loadgen.servers import ServerProcess

    env = server_env(tmp_path / "vlp.db")
    env.pop("VLP_REDIS_URL", None)
    srv = ServerProcess(env, tmp_path / "a.log")
    srv.wait_ready(90)
    agent_id, token = setup_server(srv.base_url)
    r = httpx.post(
        f"{srv.base_url}/api/v1/surveys",
        headers=ADMIN_HEADERS,
        json={"agent_id": agent_id, "floor": "testbed", "lamp_height_m": 2.04},
    )
    survey_id = r.json()["id"]
    srv.stop()
    proc = subprocess.Popen(
        agent_cmd(
            srv.base_url,
            agent_id,
            token,
            scene["folder"],
            str(scene["mcap"]["file"]),
            "--rate",
            "5",
            "--survey",
            str(survey_id),
            "--camera-mount",
            f"0,0,{HEIGHT_M},0",
            "--registry-refresh",
            "0.5",
            "--output",
            f"jsonl:{tmp_path / 'out.jsonl'}",
            "-v",
        ),
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        time.sleep(1.5)
        srv2 = ServerProcess(env, tmp_path / "b.log", port=srv.port)
        srv2.wait_ready(90)
        try:
            _, stderr = proc.communicate(timeout=90)
            got = httpx.get(f"{srv2.base_url}/api/v1/surveys/{survey_id}", headers=ADMIN_HEADERS)
        finally:
            srv2.stop()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    summary = json.loads(stderr.split("summary ", 1)[1].splitlines()[0])
    sampled = [r for r in read_jsonl(tmp_path / "out.jsonl") if r["status"] == "sampled"]
    assert len(sampled) >= N_FRAMES - 2  # decoded blind until the registry came
    assert summary["survey"]["failures"] >= 1 and summary["survey"]["dropped"] == 0
    assert summary["survey"]["posted"] == len(sampled)
    assert got.json()["samples"] == len(sampled)  # each once


def test_survey_dead_reckoned_from_a_start_pose(
    scene: dict[str, Any], live: Any, tmp_path: Path
) -> None:
    """--survey with no pose source: --survey-start and v/omega JSON lines on stdin (a robot
    standing at its start) give every sample its pose; the survey solves to the registry."""
    srv, agent_id, token = live
    base = srv.base_url
    survey_id = _new_survey(base, agent_id)
    still = tmp_path / "still"
    still.mkdir()
    first = sorted(scene["frames"].glob("*.png"))[0]
    for i in range(6):  # the robot stands at its start: the same view six times
        (still / f"frame_{i:04d}.png").write_bytes(first.read_bytes())
    start = scene["poses"][0]
    x, y, _ = start.position
    yaw = start.ypr()[0]
    now = time.time()
    lines = "".join(
        json.dumps({"t": now - 5.0 + 0.1 * k, "v": 0.0, "omega": 0.0}) + "\n" for k in range(1200)
    )
    gravity = ",".join(f"{c:.6f}" for c in gravity_in_camera(start.r_wc))
    out = tmp_path / "out.jsonl"
    cmd = agent_cmd(
        base, agent_id, token, scene["folder"], str(still),
        "--rate", "10", "--survey", str(survey_id),
        "--survey-start", f"{x:.6f},{y:.6f},{yaw:.6f}",
        "--camera-mount", f"0,0,{HEIGHT_M},0",
        "--sensors", "-", "--gravity", gravity,
        "--output", f"jsonl:{out}", "-v",
    )  # fmt: skip
    cp = subprocess.run(cmd, cwd=REPO, input=lines, capture_output=True, text=True, timeout=120)
    assert cp.returncode == 0, cp.stderr
    records = read_jsonl(out)
    assert [r["status"] for r in records] == ["sampled"] * 6, records
    for rec in records:
        assert rec["pose"]["x"] == pytest.approx(x, abs=1e-6)
        assert rec["pose"]["y"] == pytest.approx(y, abs=1e-6)
        assert rec["pose"]["z"] == pytest.approx(HEIGHT_M, abs=1e-6)
    _solved_to_the_registry(base, survey_id, 3)
