"""Server load benchmark: one command, real uvicorn server, simulated fleet, live stream latency.

    .venv/bin/python bench/server.py [--agents 50 --rate 10 --duration 20 --max-duration 10]

Starts ``python -m app.cli serve`` on a free port with a throw-away SQLite database, registers
the agents through the API and runs the simulated fleet (:mod:`app.sim.fleet`) in two phases:

1. *rated*: ``--agents`` agents posting at ``--rate`` Hz each for ``--duration`` seconds;
2. *max*: the same number of agents posting back-to-back (next POST when the last one returned)
   for ``--max-duration`` seconds: the capacity of the server (with this client on this box).

A separate process listens on ``/ws/v1/positions`` (admin token) and stamps every pose message;
POST->WS latency is from just before the POST was sent to the arrival of its pose message
(matched by agent id and ``ts``; both stamps are ``time.perf_counter``, CLOCK_MONOTONIC, which is
system-wide on Linux). Server CPU is read from ``/proc/<pid>/stat`` (100 % = one core).

Writes ``var/bench/server.md`` (the table and notes) and ``var/bench/server.png`` (latency CDFs
drawn with OpenCV). The server is stopped at the end (SIGTERM, then SIGKILL after 10 s).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import multiprocessing as mp
import os
import platform
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import cv2  # noqa: E402
import httpx  # noqa: E402
import numpy as np  # noqa: E402

from app.sim.fleet import FleetStats, PostRecord, run_fleet  # noqa: E402

ADMIN = "bench-admin"
log = logging.getLogger("bench.server")


# ------------------------------------------------------------------------------ server process


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _descendants(pid: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        children.setdefault(ppid, []).append(int(entry.name))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(children.get(p, []))
    return out


def cpu_seconds(pid: int) -> float:
    """utime + stime (s) of ``pid`` and its descendants; 0 where /proc is unavailable."""
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    total = 0.0
    for p in _descendants(pid):
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / tick
    return total


class Server:
    def __init__(self, workdir: Path) -> None:
        self.port = free_port()
        self.base_url = f"http://127.0.0.1:{self.port}"
        self.log_path = workdir / "server.log"
        env = {
            **os.environ,
            "VLP_DATABASE_URL": f"sqlite:///{workdir / 'bench.db'}",
            "VLP_ADMIN_TOKEN": ADMIN,
            "VLP_ENV": "development",
            "VLP_PUBLIC_DASHBOARD": "false",
        }
        self._log = self.log_path.open("wb")
        cmd = [
            sys.executable,
            "-m",
            "app.cli",
            "serve",
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
        ]
        self.proc = subprocess.Popen(
            cmd,
            cwd=REPO,
            env=env,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}: {self.tail()}")
            try:
                r = httpx.get(f"{self.base_url}/healthz", timeout=1.0)
                if r.status_code == 200 and r.json().get("status") == "ok":
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"server not healthy after {timeout_s:.0f} s: {self.tail()}")

    def tail(self, n: int = 2000) -> str:
        with contextlib.suppress(OSError):
            return self.log_path.read_text(errors="replace")[-n:]
        return ""

    def cpu(self) -> float:
        return cpu_seconds(self.proc.pid)

    def stop(self, timeout_s: float = 10.0) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5.0)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)  # stragglers in the group, if any
        self._log.close()


# ------------------------------------------------------------------------------ stream listener


def _listen(url: str, out_path: str, ready: Any, stop: Any) -> None:
    """Child process: stamp every stream message until ``stop``; dump them as JSON lines."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed

    rows: list[tuple[Any, ...]] = []
    info: dict[str, Any] = {"seq_gaps": 0, "messages": 0, "disconnects": 0, "closed": None}

    async def main() -> None:
        last_seq: int | None = None
        first = True
        while not stop.is_set():
            try:
                async with connect(url, max_size=None, ping_interval=None) as ws:
                    if first:
                        ready.set()
                        first = False
                    while not stop.is_set():
                        try:
                            text = await asyncio.wait_for(ws.recv(), timeout=0.2)
                        except TimeoutError:
                            continue
                        now = time.perf_counter()
                        msg = json.loads(text)
                        info["messages"] += 1
                        kind = msg.get("type")
                        if kind == "snapshot":
                            last_seq = int(msg["seq"])
                        elif kind != "heartbeat":
                            seq = int(msg["seq"])
                            if last_seq is not None and seq != last_seq + 1:
                                info["seq_gaps"] += 1
                            last_seq = seq
                        if kind == "pose":
                            data = msg["data"]
                            ts = float(msg.get("ts", data["ts"]))
                            rows.append((int(data["agent_id"]), ts, now))
            except ConnectionClosed as exc:  # e.g. 1013 "client too slow": reconnect
                info["disconnects"] += 1
                info["closed"] = (
                    f"{exc.rcvd.code if exc.rcvd else '?'} {exc.rcvd.reason if exc.rcvd else exc}"
                )
                await asyncio.sleep(0.1)

    try:
        asyncio.run(main())
    except Exception as exc:  # report, do not hang the parent
        info["closed"] = repr(exc)
        ready.set()
    with open(out_path, "w") as f:
        json.dump({"info": info, "rows": rows}, f)


@dataclass
class Listener:
    url: str
    out_path: Path
    ctx: Any = field(default_factory=lambda: mp.get_context("spawn"))

    def __post_init__(self) -> None:
        self.ready = self.ctx.Event()
        self.stop_evt = self.ctx.Event()
        self.proc = self.ctx.Process(
            target=_listen,
            args=(self.url, str(self.out_path), self.ready, self.stop_evt),
            daemon=True,
        )

    def start(self) -> None:
        self.proc.start()
        if not self.ready.wait(30):
            raise RuntimeError("stream listener did not connect")

    def finish(self) -> dict[str, Any]:
        time.sleep(0.5)  # let the last pose messages arrive
        self.stop_evt.set()
        self.proc.join(10)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5)
        try:
            return dict(json.loads(self.out_path.read_text()))
        except (OSError, ValueError):
            return {"info": {"closed": "no output"}, "rows": []}


# ------------------------------------------------------------------------------ phases


@dataclass
class PhaseResult:
    name: str
    agents: int
    rate_hz: float
    duration_s: float
    stats: FleetStats
    post_ms: np.ndarray
    ws_ms: np.ndarray
    ws_info: dict[str, Any]
    server_cpu_pct: float
    client_cpu_pct: float
    unmatched: int

    @property
    def offered(self) -> str:
        if math.isfinite(self.rate_hz):
            return f"{self.agents} x {self.rate_hz:g} Hz = {self.agents * self.rate_hz:g}/s"
        return f"{self.agents} agents, back-to-back"


def _pct(a: np.ndarray, q: float) -> str:
    return f"{np.percentile(a, q):.1f}" if a.size else "-"


async def run_phase(
    server: Server,
    workdir: Path,
    name: str,
    agents: int,
    rate_hz: float,
    duration_s: float,
    seed: int,
) -> PhaseResult:
    robots = max(1, round(agents * 0.7))
    people = max(0, agents - robots)
    sent: dict[int, dict[int, tuple[float, float]]] = {}

    def on_post(rec: PostRecord) -> None:
        if rec.status in (200, None):  # None: timed out client-side, may still be streamed
            sent.setdefault(rec.agent_id, {})[round(rec.ts * 1e4)] = (rec.ts, rec.sent_at)

    ws_url = f"ws://127.0.0.1:{server.port}/ws/v1/positions?token={ADMIN}"
    listener = Listener(ws_url, workdir / f"ws-{name}.json")
    listener.start()
    cpu0 = {"server": 0.0, "client": 0.0, "t": 0.0}

    def on_ready(_: Any) -> None:  # measure CPU over the posting period only
        cpu0.update(server=server.cpu(), client=time.process_time(), t=time.monotonic())

    stats = await run_fleet(
        server.base_url,
        ADMIN,
        robots=robots,
        people=people,
        include_testbed=True,
        rate_hz=rate_hz,
        duration_s=duration_s,
        seed=seed,
        name_prefix=f"bench-{name}",
        replace_existing=False,
        on_post=on_post,
        on_ready=on_ready,
        summary_every_s=5.0,
        max_connections=agents,
    )
    wall = max(time.monotonic() - cpu0["t"], 1e-9)
    server_cpu = (server.cpu() - cpu0["server"]) / wall * 100.0
    client_cpu = (time.process_time() - cpu0["client"]) / wall * 100.0
    result = await asyncio.to_thread(listener.finish)
    ws_lat, unmatched = [], 0
    for agent_id, ts, arrived in result["rows"]:
        per = sent.get(agent_id, {})
        key = round(ts * 1e4)
        hit = None
        for k in (key, key - 1, key + 1):
            cand = per.get(k)
            if cand is not None and abs(cand[0] - ts) < 5e-5:
                hit = cand
                break
        if hit is None:
            unmatched += 1
        else:
            ws_lat.append((arrived - hit[1]) * 1e3)
    return PhaseResult(
        name,
        agents,
        rate_hz,
        stats.duration_s,
        stats,
        np.asarray(stats.post_latency_s) * 1e3,
        np.asarray(ws_lat),
        result["info"],
        server_cpu,
        client_cpu,
        unmatched,
    )


# ------------------------------------------------------------------------------ report


def table(results: list[PhaseResult]) -> str:
    head = (
        "| phase | offered rate | accepted obs/s | rejected | errors | POST p50 / p99 ms "
        "| POST->WS p50 / p99 ms | server CPU % | client CPU % |\n"
        "|---|---|---|---|---|---|---|---|---|\n"
    )
    rows = []
    for r in results:
        s = r.stats
        rows.append(
            f"| {r.name} | {r.offered} | {s.accepted / r.duration_s:.1f} | {s.rejected} "
            f"| {s.errors} | {_pct(r.post_ms, 50)} / {_pct(r.post_ms, 99)} "
            f"| {_pct(r.ws_ms, 50)} / {_pct(r.ws_ms, 99)} | {r.server_cpu_pct:.0f} "
            f"| {r.client_cpu_pct:.0f} |"
        )
    return head + "\n".join(rows) + "\n"


def notes(results: list[PhaseResult]) -> str:
    lines = []
    for r in results:
        s = r.stats
        by_kind: dict[str, list[float]] = {}
        for a in s.per_agent.values():
            if a.mean_error_m is not None:
                by_kind.setdefault(a.kind, []).append(a.mean_error_m)
        acc = ", ".join(f"{k} {np.mean(v) * 100:.1f} cm" for k, v in sorted(by_kind.items()))
        lines.append(
            f"- **{r.name}**: {len(s.per_agent)} agents for {r.duration_s:.1f} s; posted "
            f"{s.posted} ({s.posted / r.duration_s:.1f}/s), accepted {s.accepted}, rejected "
            f"{s.rejected} {dict(s.reject_reasons) or ''}, errors {s.errors} "
            f"{dict(s.error_kinds) or ''}, missed ticks {s.missed_ticks}; stream: "
            f"{len(r.ws_ms)} pose messages matched, {r.unmatched} unmatched, "
            f"{r.ws_info.get('seq_gaps', '?')} seq gaps, "
            f"{r.ws_info.get('disconnects', 0)} disconnects by the server"
            + (f" (last: {r.ws_info['closed']})" if r.ws_info.get("closed") else "")
            + f"; mean position error vs truth: {acc or '-'}; POST max "
            f"{r.post_ms.max() if r.post_ms.size else float('nan'):.1f} ms"
        )
    return "\n".join(lines) + "\n"


COLORS = [(200, 80, 20), (30, 140, 240), (60, 170, 60), (40, 40, 220)]


def draw_png(results: list[PhaseResult], path: Path) -> None:
    """Latency CDFs (log x) of POST and POST->WS per phase, drawn with OpenCV."""
    w, h = 1100, 620
    left, right, top, bottom = 90, 30, 60, 80
    img = np.full((h, w, 3), 255, np.uint8)
    series = []
    for r in results:
        series.append((f"{r.name}: POST", r.post_ms))
        series.append((f"{r.name}: POST->WS", r.ws_ms))
    vals = np.concatenate([s for _, s in series if s.size]) if series else np.array([1.0])
    lo = 10 ** math.floor(math.log10(max(np.min(vals), 0.1))) if vals.size else 0.1
    hi = 10 ** math.ceil(math.log10(max(np.max(vals), lo * 10))) if vals.size else 1000.0

    def px(ms: np.ndarray | float, frac: np.ndarray | float) -> tuple[Any, Any]:
        x = left + (np.log10(np.maximum(ms, lo)) - math.log10(lo)) / (
            math.log10(hi) - math.log10(lo)
        ) * (w - left - right)
        y = top + (1.0 - np.asarray(frac)) * (h - top - bottom)
        return x, y

    font = cv2.FONT_HERSHEY_SIMPLEX
    decade = lo
    while decade <= hi * 1.0001:
        for m in (1, 2, 5):
            v = decade * m
            if v > hi * 1.0001:
                break
            x, _ = px(v, 0)
            cv2.line(img, (int(x), top), (int(x), h - bottom), (225, 225, 225), 1)
            label = f"{v:g}"
            cv2.putText(img, label, (int(x) - 10, h - bottom + 22), font, 0.45, (60, 60, 60), 1)
        decade *= 10
    for q in np.linspace(0, 1, 11):
        _, y = px(lo, q)
        cv2.line(img, (left, int(y)), (w - right, int(y)), (225, 225, 225), 1)
        cv2.putText(img, f"{q:.1f}", (left - 40, int(y) + 5), font, 0.45, (60, 60, 60), 1)
    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    for i, (label, data) in enumerate(series):
        color = COLORS[i % len(COLORS)]
        if data.size:
            xs = np.sort(data)
            fr = np.arange(1, xs.size + 1) / xs.size
            step = max(1, xs.size // 2000)
            x, y = px(xs[::step], fr[::step])
            pts = np.column_stack([x, y]).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(img, [pts], False, color, 2, cv2.LINE_AA)
            p50, p99 = np.percentile(data, [50, 99])
            label = f"{label}  p50 {p50:.1f} ms  p99 {p99:.1f} ms  (n={data.size})"
        ly = top + 25 + 24 * i
        cv2.line(img, (left + 15, ly - 5), (left + 45, ly - 5), color, 3)
        cv2.putText(img, label, (left + 55, ly), font, 0.5, (20, 20, 20), 1, cv2.LINE_AA)
    cv2.putText(img, "VLP Hub server latency CDF", (left, 35), font, 0.8, (0, 0, 0), 2, cv2.LINE_AA)
    cv2.putText(
        img,
        "latency (ms, log scale)",
        (w // 2 - 100, h - 25),
        font,
        0.55,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)


# ------------------------------------------------------------------------------ main


async def bench(args: argparse.Namespace, server: Server, workdir: Path) -> list[PhaseResult]:
    results = [
        await run_phase(server, workdir, "rated", args.agents, args.rate, args.duration, args.seed)
    ]
    print(f"rated phase done: {results[-1].stats.summary()}", flush=True)
    if args.max_duration > 0:
        results.append(
            await run_phase(
                server,
                workdir,
                "max",
                args.max_agents or args.agents,
                math.inf,
                args.max_duration,
                args.seed + 1,
            )
        )
        print(f"max phase done: {results[-1].stats.summary()}", flush=True)
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", type=int, default=50)
    ap.add_argument("--rate", type=float, default=10.0, help="per agent, Hz")
    ap.add_argument("--duration", type=float, default=20.0, help="rated phase, s")
    ap.add_argument("--max-duration", type=float, default=10.0, help="max phase, s (0: skip)")
    ap.add_argument("--max-agents", type=int, default=0, help="agents in the max phase")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=REPO / "var" / "bench")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    logging.getLogger("httpx").setLevel(logging.WARNING)
    if args.verbose:
        logging.getLogger("app.sim").setLevel(logging.INFO)

    workdir = Path(tempfile.mkdtemp(prefix="vlp-bench-"))
    server = Server(workdir)
    try:
        server.wait_ready()
        print(f"server up at {server.base_url} (pid {server.proc.pid})", flush=True)
        results = asyncio.run(bench(args, server, workdir))
    finally:
        server_log = server.tail(4000)
        server.stop()
        shutil.rmtree(workdir, ignore_errors=True)

    md = table(results)
    print()
    print(md)
    print(notes(results))
    args.out.mkdir(parents=True, exist_ok=True)
    when = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    cmd = " ".join(["bench/server.py", *(argv if argv is not None else sys.argv[1:])])
    report = (
        f"# VLP Hub server benchmark\n\n{when}; `{cmd}`; {platform.node()} "
        f"({os.cpu_count()} CPUs, Python {platform.python_version()}); server: uvicorn, one "
        f"process, SQLite (temporary file); client (fleet + stream listener) on the same "
        f"machine.\n\n{md}\n{notes(results)}\n"
        "Offered rate: agents x per-agent rate (max phase: each agent posts as soon as its "
        "previous POST returned). POST latency: request sent -> response (client side). "
        "POST->WS: request sent -> its pose message on /ws/v1/positions (separate listener "
        "process). CPU: 100 % = one core.\n"
    )
    if "Traceback" in server_log or "ERROR" in server_log:
        report += f"\nServer log (tail):\n\n```\n{server_log}\n```\n"
    (args.out / "server.md").write_text(report)
    draw_png(results, args.out / "server.png")
    print(f"wrote {args.out / 'server.md'} and {args.out / 'server.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
