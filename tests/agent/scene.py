"""Rendered drives on the Raspberry Pi paper's 3 x 3 bed, a server with that registry, and an
agent subprocess, for the agent's end-to-end tests and bench/agent.py."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np

from app.positioning.geometry import Pose, gravity_in_camera
from app.positioning.synth.render import RenderLamp, render_frame
from app.sim.scenarios import TESTBED_FRAME_CAMERA, camera_dict, testbed_lamps
from bench.faults.harness import ADMIN_HEADERS

REPO = Path(__file__).resolve().parents[2]
HEIGHT_M = 0.2


def drive_poses(n: int) -> list[Pose]:
    """A slow arc across the bed (2 cm a frame at 10 Hz), camera level, looking up."""
    out = []
    for i in range(n):
        s = i / max(n - 1, 1)
        x = 0.55 + 0.7 * s
        y = 0.6 + 0.25 * math.sin(math.pi * s)
        out.append(Pose.from_ypr(x, y, HEIGHT_M, yaw_deg=20.0 + 30.0 * s))
    return out


def render_drive(folder: Path, n: int, *, video: bool = False, seed: int = 0) -> dict[str, Any]:
    """PNG frames (``frame_0000.png``...) and, with ``video``, ``drive.avi`` (lossless FFV1,
    else MJPG); ``camera.json``; the true poses. Returns ``{"truth", "gravity", "video"}``."""
    folder.mkdir(parents=True, exist_ok=True)
    cam = TESTBED_FRAME_CAMERA
    (folder / "camera.json").write_text(json.dumps(camera_dict(cam)))
    lamps = testbed_lamps()
    render = [
        RenderLamp(lp["uid"], (lp["x"], lp["y"], lp["z"]), lp["diameter_m"], lp["unit_us"])
        for lp in lamps
    ]
    rng = np.random.default_rng(seed)
    frames_dir = folder / "frames"
    frames_dir.mkdir(exist_ok=True)
    writer = None
    video_path = None
    if video:
        for fourcc in ("FFV1", "MJPG"):
            video_path = folder / "drive.avi"
            writer = cv2.VideoWriter(
                str(video_path),
                cv2.VideoWriter_fourcc(*fourcc),
                10.0,
                (cam.width, cam.height),
                False,
            )
            if writer.isOpened():
                break
    truth = []
    poses = drive_poses(n)
    for i, pose in enumerate(poses):
        image = render_frame(cam, pose, render, rng=rng).image
        cv2.imwrite(str(frames_dir / f"frame_{i:04d}.png"), image)
        if writer is not None:
            writer.write(image)
        truth.append([float(c) for c in pose.position])
    if writer is not None:
        writer.release()
    gravity = gravity_in_camera(poses[0].r_wc).tolist()
    return {"truth": truth, "gravity": gravity, "video": video_path, "frames": frames_dir}


def setup_server(base: str, *, lamps: bool = True) -> tuple[int, str]:
    """The testbed's lamps (unless ``lamps`` is False) and the robot agent: its id, token."""
    if lamps:
        r = httpx.post(
            f"{base}/api/v1/lamps/import", json=testbed_lamps(), headers=ADMIN_HEADERS, timeout=30
        )
        r.raise_for_status()
    r = httpx.post(
        f"{base}/api/v1/agents",
        headers=ADMIN_HEADERS,
        timeout=30,
        json={
            "name": "pi-robot",
            "kind": "robot",
            "camera": camera_dict(TESTBED_FRAME_CAMERA),
            "height_m": HEIGHT_M,
        },
    )
    r.raise_for_status()
    return int(r.json()["id"]), str(r.json()["token"])


def agent_cmd(
    base: str, agent_id: int, token: str, folder: Path, source: str, *extra: str
) -> list[str]:
    return [
        sys.executable,
        "-m",
        "app.cli",
        "agent",
        "--server",
        base,
        "--agent-id",
        str(agent_id),
        "--token",
        token,
        "--camera",
        str(folder / "camera.json"),
        "--source",
        source,
        "--cache-dir",
        str(folder / "cache"),
        "--no-status",
        *extra,
    ]


def run_agent(cmd: list[str], timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout)


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def errors_m(records: list[dict[str, Any]], truth: list[list[float]]) -> list[float]:
    out = []
    for rec in records:
        if rec.get("pose"):
            t = truth[rec["frame"]]
            p = rec["pose"]
            out.append(math.hypot(p["x"] - t[0], p["y"] - t[1]))
    return out
