"""``vlp agent`` end to end against a real ``vlp serve`` (SQLite in a tmp dir): a rendered image
folder and video of a drive on the 3 x 3 bed, a rosbridge server receiving ``/vlp/pose``, the
server killed and restarted mid-run, a revoked token, a camera with no frames."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.sim import scenarios
from bench.faults.harness import ADMIN_HEADERS, kill9, server, server_env
from bench.loadgen.servers import ServerProcess
from tests.agent.rosbridge import Rosbridge
from tests.agent.scene import (
    REPO,
    agent_cmd,
    errors_m,
    read_jsonl,
    render_drive,
    run_agent,
    setup_server,
)

N_FRAMES = 10


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    folder = tmp_path_factory.mktemp("agent-scene")
    sc = render_drive(folder, N_FRAMES, video=True)
    sc["folder"] = folder
    sc["gravity_arg"] = ",".join(f"{c:.6f}" for c in sc["gravity"])
    return sc


@pytest.fixture(scope="module")
def live(scene: dict[str, Any], tmp_path_factory: pytest.TempPathFactory) -> Any:
    work = tmp_path_factory.mktemp("agent-server")
    with server(work) as srv:
        agent_id, token = setup_server(srv.base_url)
        yield srv, agent_id, token


def _check_drive(records: list[dict[str, Any]], truth: list[list[float]]) -> None:
    records.sort(key=lambda r: r["frame"])
    assert [r["frame"] for r in records] == list(range(len(truth)))
    assert all(r["status"] == "ok" for r in records), [
        (r["status"], r.get("detail")) for r in records
    ]
    errs = errors_m(records, truth)
    assert len(errs) == len(truth)
    assert sum(errs) / len(errs) < 0.03, errs
    for r in records:
        assert set(r["pose"]) == {"x", "y", "z", "yaw_deg", "pitch_deg", "roll_deg"}
        assert r["accuracy_m"] > 0 and len(r["covariance"]) == 36
        assert r["track"]["x"] is not None


@pytest.mark.parametrize("kind", ["folder", "video"])
def test_drive_jsonl(scene: dict[str, Any], live: Any, kind: str, tmp_path: Path) -> None:
    srv, agent_id, token = live
    src = str(scene["frames"]) if kind == "folder" else str(scene["video"])
    out = tmp_path / "out.jsonl"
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
            "--gravity",
            scene["gravity_arg"],
            "-v",
        )
    )
    assert cp.returncode == 0, cp.stderr
    records = read_jsonl(out)
    _check_drive(records, scene["truth"])
    if kind == "folder":
        assert records[3]["source"] == "frame_0003.png"
        # issue 20's goal for local decoding, measured as bench.agent does (an image folder;
        # FFmpeg's decoder adds ~35 MB for a video), the agent's own peak, not its parent's
        summary = json.loads(cp.stderr.split("summary ", 1)[1].splitlines()[0])
        assert summary["peak_rss_mb"] <= 200, summary["peak_rss_mb"]
    else:
        assert {r["source"] for r in records} == {"drive.avi"}


def test_server_mode_and_toml(scene: dict[str, Any], live: Any, tmp_path: Path) -> None:
    """--decode server posts crops to /frames; the settings come from agent.toml."""
    srv, agent_id, token = live
    out = tmp_path / "out.jsonl"
    toml = tmp_path / "agent.toml"
    toml.write_text(
        f'server = "{srv.base_url}"\nagent_id = {agent_id}\ntoken = "{token}"\n'
        f'camera = "{scene["folder"] / "camera.json"}"\nsource = "{scene["frames"]}/*.png"\n'
        f'decode = "server"\nrate = 2\noutput = ["jsonl:{out}"]\n'
        f"gravity_cam = [{scene['gravity_arg']}]\nstatus = false\n"
        f'cache_dir = "{tmp_path / "cache"}"\n'
    )
    cp = run_agent([*agent_cmd("", 0, "", scene["folder"], "")[:4], "--config", str(toml)])
    assert cp.returncode == 0, cp.stderr
    _check_drive(read_jsonl(out), scene["truth"])


def test_rosbridge_output(scene: dict[str, Any], live: Any) -> None:
    srv, agent_id, token = live
    ros = Rosbridge()
    try:
        cp = run_agent(
            agent_cmd(
                srv.base_url,
                agent_id,
                token,
                scene["folder"],
                str(scene["frames"]),
                "--rate",
                "10",
                "--output",
                f"rosbridge://127.0.0.1:{ros.port}",
                "--gravity",
                scene["gravity_arg"],
            )
        )
        assert cp.returncode == 0, cp.stderr
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and len(ros.ops) < N_FRAMES + 1:
            time.sleep(0.05)
    finally:
        ros.close()
    assert ros.ops[0]["op"] == "advertise"
    assert ros.ops[0]["type"] == "geometry_msgs/PoseWithCovarianceStamped"
    pubs = [op for op in ros.ops if op["op"] == "publish"]
    assert len(pubs) == N_FRAMES
    msg = pubs[-1]["msg"]
    assert pubs[-1]["topic"] == "/vlp/pose" and msg["header"]["frame_id"] == "map"
    assert len(msg["pose"]["covariance"]) == 36
    pos = msg["pose"]["pose"]["position"]
    t = scene["truth"][-1]
    assert abs(pos["x"] - t[0]) < 0.05 and abs(pos["y"] - t[1]) < 0.05
    q = msg["pose"]["pose"]["orientation"]
    assert abs(sum(v * v for v in q.values()) - 1.0) < 1e-6


def test_server_restart_mid_run(scene: dict[str, Any], tmp_path: Path) -> None:
    """Killed (-9) and restarted on the same port and database: the agent keeps running,
    buffers, and fixes resume; no frame answered twice, none sent twice."""
    db = tmp_path / "vlp.db"
    env = server_env(db)
    env.pop("VLP_REDIS_URL", None)
    srv = ServerProcess(env, tmp_path / "a.log")
    srv.wait_ready(90)
    agent_id, token = setup_server(srv.base_url)
    out = tmp_path / "out.jsonl"
    # the 10 frames played 3 times (a glob repeated): 30 frames at 6 Hz, 5 s
    frames = sorted(str(p) for p in scene["frames"].glob("*.png"))
    loop_dir = tmp_path / "loop"
    loop_dir.mkdir()
    for k in range(3):
        for i, f in enumerate(frames):
            (loop_dir / f"f{k}{i:02d}.png").symlink_to(f)
    truth = scene["truth"] * 3
    proc = subprocess.Popen(
        agent_cmd(
            srv.base_url,
            agent_id,
            token,
            scene["folder"],
            str(loop_dir),
            "--rate",
            "6",
            "--output",
            f"jsonl:{out}",
            "--gravity",
            scene["gravity_arg"],
            "-v",
        ),
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        time.sleep(1.5)
        kill9(srv)
        killed = time.time()
        time.sleep(1.0)
        srv2 = ServerProcess(env, tmp_path / "b.log", port=srv.port)
        srv2.wait_ready(90)
        try:
            _, stderr = proc.communicate(timeout=90)
        finally:
            srv2.stop()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    records = read_jsonl(out)
    frames_seen = [r["frame"] for r in records]
    assert sorted(frames_seen) == list(range(len(truth))), "each frame reported exactly once"
    summary = json.loads(stderr.split("summary ", 1)[1].splitlines()[0])
    ingest = summary["links"]["ingest"]
    assert ingest["reconnects"] >= 1
    # the link came back: a lamps_changed pushed while it was down would have been missed, so
    # the registry was checked at once (unchanged: a 304; the next poll is 30 s away)
    assert summary["registry_refreshes"]["not_modified"] >= 1, summary["registry_refreshes"]
    assert ingest["sent"] == ingest["acked"] + ingest["lost"] + ingest["errors"] + ingest["skipped"]
    ok = [r for r in records if r["status"] == "ok"]
    assert len(ok) >= len(truth) - 6
    after = [r for r in ok if r["ts"] > killed + 0.2]  # captured while down or after
    assert after, "fixes resume after the restart"
    errs = errors_m(ok, truth)
    assert sum(errs) / len(errs) < 0.03


def test_a_lamp_added_and_moved_through_the_api_reaches_the_agent_over_ingest(
    scene: dict[str, Any], tmp_path: Path
) -> None:
    """Local decoding, no stream token, the registry polled only every 600 s: a lamp added
    through the REST API is pushed as lamps_changed on the agent's ingest socket, the agent
    refetches the registry and its next fixes decode and use the new lamp; a lamp moved is
    pushed and refetched the same way."""
    with server(tmp_path) as srv:
        bed = scenarios.testbed_lamps()
        missing = next(lp for lp in bed if lp["uid"] == "0105")  # seen in every frame
        rest = [lp for lp in bed if lp["uid"] != "0105"]
        httpx.post(
            f"{srv.base_url}/api/v1/lamps/import", json=rest, headers=ADMIN_HEADERS, timeout=30
        ).raise_for_status()
        agent_id, token = setup_server(srv.base_url, lamps=False)
        # the 10 frames played 8 times at 10 Hz: 8 s
        frames = sorted(scene["frames"].glob("*.png"))
        loop_dir = tmp_path / "loop"
        loop_dir.mkdir()
        for k in range(8):
            for i, f in enumerate(frames):
                (loop_dir / f"f{k}{i:02d}.png").symlink_to(f)
        out = tmp_path / "out.jsonl"
        cmd = agent_cmd(
            srv.base_url,
            agent_id,
            token,
            scene["folder"],
            str(loop_dir),
            "--rate",
            "10",
            "--output",
            f"jsonl:{out}",
            "--gravity",
            scene["gravity_arg"],
            "--registry-refresh",
            "600",
            "--cache-dir",
            str(tmp_path / "cache"),
            "-v",
        )
        proc = subprocess.Popen(
            cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        try:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and not (out.exists() and len(read_jsonl(out)) >= 12):
                time.sleep(0.05)
            added = time.time()
            r = httpx.post(f"{srv.base_url}/api/v1/lamps", json=missing, headers=ADMIN_HEADERS)
            assert r.status_code == 201, r.text
            time.sleep(2.0)
            moved_at = time.time()
            moved = {"x": missing["x"] + 0.01}
            r = httpx.patch(f"{srv.base_url}/api/v1/lamps/0105", json=moved, headers=ADMIN_HEADERS)
            assert r.status_code == 200, r.text
            _, stderr = proc.communicate(timeout=90)
        finally:
            if proc.poll() is None:
                proc.kill()
        seen = httpx.get(f"{srv.base_url}/api/v1/lamps/0105/sightings", headers=ADMIN_HEADERS)
    assert proc.returncode == 0, stderr
    assert stderr.count("lamps_changed (ingest): refreshing the registry") == 2, stderr
    summary = json.loads(stderr.split("summary ", 1)[1].splitlines()[0])
    assert summary["links"]["ingest"]["notices"] == 2
    assert summary["registry_refreshes"] == {"changed": 3, "not_modified": 0, "failed": 0}
    assert summary["registry_lamps"] == 9
    records = sorted(read_jsonl(out), key=lambda r: r["frame"])
    assert all(r["status"] == "ok" for r in records), [r["status"] for r in records]
    # Each drive frame (its file name) before the lamp was added and after: one lamp more,
    # decoded on the robot and used in the fix, from the frames right after the add on.
    before: dict[str, int] = {}
    for rec in records:
        if rec["ts"] < added:
            name = rec["source"][-6:]
            before[name] = max(before.get(name, 0), rec["lamps_seen"])
    assert len(before) == 10, before
    between = [r for r in records if added < r["ts"] < moved_at]
    # (at least one more: with the new lamp registered, a lamp seen only in partial views may
    # also be told from it, and firmed up from its views, where it could not before)
    more = [r for r in between if r["lamps_seen"] >= before[r["source"][-6:]] + 1]
    assert more and more[0]["ts"] < added + 1.0, "the next frames decode the new lamp"
    assert len(more) >= 0.8 * len(between), (len(more), len(between))
    assert all(r["lamps_used"] == r["lamps_seen"] for r in more)  # and their fixes use it
    assert seen.json()["count"] == 1 and seen.json()["agents"][0]["agent_id"] == agent_id
    # the agent's registry (its disk cache) holds the lamp where it was moved to
    (cache,) = (tmp_path / "cache").glob("registry-*.json")
    rows = {lp["uid"]: lp for lp in json.loads(cache.read_text())["lamps"]}
    assert abs(rows["0105"]["x"] - moved["x"]) < 1e-9


def test_revoked_token(scene: dict[str, Any], live: Any, tmp_path: Path) -> None:
    srv, _, _ = live
    r = httpx.post(
        f"{srv.base_url}/api/v1/agents",
        headers=ADMIN_HEADERS,
        timeout=30,
        json={
            "name": "revoked",
            "kind": "robot",
            "camera": json.loads((scene["folder"] / "camera.json").read_text()),
            "height_m": 0.2,
        },
    )
    agent_id, token = r.json()["id"], r.json()["token"]
    tokens = httpx.get(f"{srv.base_url}/api/v1/tokens", headers=ADMIN_HEADERS).json()
    tid = next(t["id"] for t in tokens if t["agent_id"] == agent_id)
    httpx.delete(f"{srv.base_url}/api/v1/tokens/{tid}", headers=ADMIN_HEADERS).raise_for_status()
    t0 = time.monotonic()
    cp = run_agent(agent_cmd(srv.base_url, agent_id, token, scene["folder"], str(scene["frames"])))
    assert cp.returncode == 3, cp.stderr
    assert "token refused" in cp.stderr
    assert time.monotonic() - t0 < 30


def test_no_frames(scene: dict[str, Any], live: Any, tmp_path: Path) -> None:
    srv, agent_id, token = live
    empty = tmp_path / "empty"
    empty.mkdir()
    cp = run_agent(agent_cmd(srv.base_url, agent_id, token, scene["folder"], str(empty)))
    assert cp.returncode == 5, cp.stderr
    assert "no images" in cp.stderr
    cp = run_agent(agent_cmd(srv.base_url, agent_id, token, scene["folder"], "/dev/video97"))
    assert cp.returncode == 5 and "camera" in cp.stderr, cp.stderr
