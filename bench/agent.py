"""``python -m bench.agent [--quick]``: the robot side (``vlp agent``) measured.

- edge CPU per 1600 x 1200 frame in ``local`` mode (ROI + registry decoding + tracking; CPU
  time of the decoding thread), median and p90, cold (no UID carried between frames) and
  tracked, for the tracker before and after motion prediction and retry backoff, on the drive
  at 2 cm a frame and at 5 cm a frame;
- the agent process's peak resident memory;
- bytes sent per fix for ``local``, ``auto`` and ``server``;
- capture -> pose back on the robot, p50 / p99, at 10 Hz over loopback: over the 40-frame drive
  (its p99 is about its slowest frame, the first, decoded cold) and over ``--laps`` runs of the
  drive back and forth (a robot that keeps driving: about 40 x laps frames), with the first
  frame's latency and the maximum beside them.
Goals (issue 20): edge <= 15 ms median, RSS <= 200 MB, local <= 600 B a fix, p50 <= 30 ms,
p99 <= 80 ms.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from app.agent.config import load_camera
from app.agent.local import LocalDecoder, Registry
from bench.faults.harness import server
from tests.agent.scene import agent_cmd, render_drive, setup_server

TRACKERS = {
    # the tracker as it was: last centre, failures retried every frame, border lamps decoded
    "before": {
        "predict": False,
        "max_retry_skip": 0,
        "decode_unreliable": True,
        "accumulate": False,
    },
    # motion-predicted matches, failures retried after 1-3 frames, border lamps only followed
    # (the agent's default)
    "after": {},
    # ... once 4 lamps of a frame are firm, one new lamp decoded a frame (the others wait)
    "budget 1": {"cold_budget": 1},
    # ... and partial views accumulated over frames (vlp agent --partial-views)
    "views": {"accumulate": True},
}


def edge_cpu(
    frames_dir: Path, camera_json: Path, lamps: list[dict[str, object]]
) -> dict[str, dict[str, float]]:
    """Per tracker: CPU ms of ``LocalDecoder.decode`` per frame over the drive, twice (cold:
    no UID carried from frame to frame; tracked: the agent's default), and the decoder runs a
    frame; the first pass over the frames is a warm-up."""
    cam = load_camera(camera_json)
    images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted(frames_dir.glob("*.png"))]
    reg = Registry("http://unused", "", tempfile.gettempdir())
    reg.set_rows(lamps, None)
    out: dict[str, dict[str, float]] = {}
    for tracker, opts in TRACKERS.items():
        row: dict[str, float] = {}
        for name, reverify in (("cold", 0), ("tracked", 10)):
            dec = LocalDecoder(cam, reverify_frames=reverify, **opts)  # type: ignore[arg-type]
            dec.use_registry(reg)
            for img in images[:3]:  # warm-up (FFT plans, caches)
                dec.decode(img)
            dec = LocalDecoder(cam, reverify_frames=reverify, **opts)  # type: ignore[arg-type]
            dec.use_registry(reg)
            times = []
            for img in images:
                t0 = time.thread_time()
                dec.decode(img)
                times.append((time.thread_time() - t0) * 1e3)
            row[f"{name}_p50_ms"] = float(np.median(times))
            row[f"{name}_p90_ms"] = float(np.percentile(times, 90))
            row[f"{name}_decodes"] = dec.decodes / len(images)
        out[tracker] = row
    return out


def print_edge(title: str, edge: dict[str, dict[str, float]]) -> None:
    print(title)
    print(
        f"  {'tracker':8} {'cold p50':>9} {'p90':>6} {'dec/frame':>9}  "
        f"{'tracked p50':>11} {'p90':>6} {'dec/frame':>9}"
    )
    for tracker, r in edge.items():
        print(
            f"  {tracker:8} {r['cold_p50_ms']:>9.1f} {r['cold_p90_ms']:>6.1f} "
            f"{r['cold_decodes']:>9.2f}  {r['tracked_p50_ms']:>11.1f} "
            f"{r['tracked_p90_ms']:>6.1f} {r['tracked_decodes']:>9.2f}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames")
    ap.add_argument(
        "--laps", type=int, default=5, help="the drive played back and forth this many times"
    )
    args = ap.parse_args()
    n = 12 if args.quick else 40
    from app.sim.scenarios import testbed_lamps

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        sc = render_drive(folder, n)
        edge = edge_cpu(sc["frames"], folder / "camera.json", testbed_lamps())
        # the same arc in fewer frames: 5 cm a frame, a robot at 0.5 m/s filmed at 10 Hz
        fast = render_drive(folder / "fast", max(6, n * 2 // 5))
        edge_fast = edge_cpu(fast["frames"], folder / "camera.json", testbed_lamps())
        grav = ",".join(f"{c:.6f}" for c in sc["gravity"])
        rows = []
        lat: dict[str, list[tuple[float, float]]] = {}
        with server(folder) as srv:
            agent_id, token = setup_server(srv.base_url)
            for mode in ("local", "auto", "server"):
                out = folder / f"{mode}.jsonl"
                cmd = agent_cmd(
                    srv.base_url,
                    agent_id,
                    token,
                    folder,
                    str(sc["frames"]),
                    "--rate",
                    "10",
                    "--decode",
                    mode,
                    "--output",
                    f"jsonl:{out}",
                    "--gravity",
                    grav,
                    "-v",
                )
                cp = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
                summary = json.loads(cp.stderr.split("summary ", 1)[1].splitlines()[0])
                rss_mb = summary["peak_rss_mb"]  # the agent process's own
                rows.append((mode, summary, rss_mb, cp.returncode))
                lat[mode] = frame_latencies(out)
            if args.laps > 1:
                long_dir = back_and_forth(sc["frames"], folder / "long", args.laps)
                out = folder / "long.jsonl"
                cmd = agent_cmd(srv.base_url, agent_id, token, folder, str(long_dir),
                                "--rate", "10", "--decode", "local", "--output", f"jsonl:{out}",
                                "--gravity", grav)  # fmt: skip
                subprocess.run(cmd, capture_output=True, text=True, timeout=600, check=False)
                lat[f"local, {args.laps} laps"] = frame_latencies(out)
    print_edge(
        f"edge CPU per 1600x1200 frame, local mode (ms, {n} frames at 2 cm a frame); "
        "goal <= 15 ms median (tracked)",
        edge,
    )
    print_edge("the same at 5 cm a frame (0.5 m/s at 10 Hz)", edge_fast)
    print(
        f"{'mode':8} {'frames':>6} {'fixes':>5} {'B/fix':>7} {'edge p50':>9} "
        f"{'lat p50':>8} {'lat p99':>8} {'peak RSS MB':>11} rc"
    )
    for mode, s, rss, rc in rows:
        print(
            f"{mode:8} {s['frames']:>6} {s['fixes']:>5} {s['bytes_per_fix'] or 0:>7.0f} "
            f"{s['edge_ms_p50'] or 0:>9.1f} {s['latency_ms_p50'] or 0:>8.1f} "
            f"{s['latency_ms_p99'] or 0:>8.1f} {rss:>11.0f} {rc}"
        )
    print(
        f"\n{'latency (ms)':18} {'fixes':>5} {'p50':>6} {'p99':>6} {'max':>6} {'frame 0':>8}"
        f" {'(edge)':>7}"
    )
    for name, v in lat.items():
        if not v:
            print(f"{name:18} {0:>5}")
            continue
        a = np.array([t for t, _ in v])
        print(
            f"{name:18} {a.size:>5} {np.percentile(a, 50):>6.1f} {np.percentile(a, 99):>6.1f} "
            f"{a.max():>6.1f} {a[0]:>8.1f} {v[0][1]:>7.1f}"
        )
    print("goals: local <= 600 B/fix, latency p50 <= 30 ms, p99 <= 80 ms, agent RSS <= 200 MB")


def frame_latencies(jsonl: Path) -> list[tuple[float, float]]:
    """(capture -> pose back, decode CPU on the robot) in ms of each frame that got a pose,
    in frame order."""
    out = []
    for line in jsonl.read_text().splitlines():
        rec = json.loads(line)
        if rec.get("pose") and "latency_ms" in rec:
            out.append((float(rec["latency_ms"]), float(rec.get("edge_ms") or 0.0)))
    return out


def back_and_forth(frames: Path, out: Path, laps: int) -> Path:
    """The drive's frames played forward, back, forward... ``laps`` times (links, numbered in
    play order): a robot that keeps driving, tracked lamps and new ones as in the drive."""
    src = sorted(frames.glob("*.png"))
    order = list(src)
    for lap in range(1, laps):
        order += src[-2::-1] if lap % 2 else src[1:]
    out.mkdir(parents=True, exist_ok=True)
    for i, path in enumerate(order):
        (out / f"frame_{i:04d}.png").symlink_to(path.resolve())
    return out


if __name__ == "__main__":
    main()
