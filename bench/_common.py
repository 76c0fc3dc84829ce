"""Helpers shared by the server benchmarks (``bench/server.py``, ``bench/load.py``).

Kept light at import time (stdlib only): ``bench/load.py`` runs its load clients and stream
listener in ``spawn``-ed processes, which re-import the main module and this one; numpy, cv2
and httpx are imported inside the functions that need them.

- :func:`free_port`, :class:`ServerProcess`: a ``python -m app.cli serve`` process of its own
  session (process group), health-checked, stopped with SIGTERM then SIGKILL;
- :func:`cpu_seconds`, :func:`cpu_by_name`, :func:`loadavg`: CPU accounting from ``/proc``;
- :class:`Listener`: a child process on ``/ws/v1/positions`` stamping every pose message;
- :func:`pct`, :func:`draw_cdfs`: percentiles and latency CDF plots drawn with OpenCV.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import multiprocessing as mp
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------ /proc


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _proc_table() -> dict[int, tuple[int, str, float]]:
    """pid -> (ppid, comm, cpu seconds) of every readable process."""
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    table: dict[int, tuple[int, str, float]] = {}
    with contextlib.suppress(OSError):
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            head, rest = stat.rsplit(")", 1)
            comm = head.split("(", 1)[1]
            fields = rest.split()
            table[int(entry.name)] = (
                int(fields[1]),
                comm,
                (int(fields[11]) + int(fields[12])) / tick,
            )
    return table


def descendants(pid: int, table: dict[int, tuple[int, str, float]] | None = None) -> list[int]:
    table = _proc_table() if table is None else table
    children: dict[int, list[int]] = {}
    for p, (ppid, _, _) in table.items():
        children.setdefault(ppid, []).append(p)
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(children.get(p, []))
    return out


def cpu_seconds(pid: int, table: dict[int, tuple[int, str, float]] | None = None) -> float:
    """utime + stime (s) of ``pid`` and its descendants; 0 where /proc is unavailable."""
    table = _proc_table() if table is None else table
    return sum(table[p][2] for p in descendants(pid, table) if p in table)


def cpu_by_name(names: Sequence[str]) -> dict[str, float]:
    """CPU seconds of all processes whose ``comm`` starts with each name (machine-wide: shared
    services such as ``postgres`` and ``redis-server`` serve other work too)."""
    out = dict.fromkeys(names, 0.0)
    for _, comm, cpu in _proc_table().values():
        for name in names:
            if comm.startswith(name):
                out[name] += cpu
    return out


def loadavg() -> tuple[float, float, float]:
    try:
        return os.getloadavg()
    except OSError:
        return (math.nan, math.nan, math.nan)


# ------------------------------------------------------------------------------ server process


class ServerProcess:
    """``python -m app.cli serve`` on ``127.0.0.1:port`` in its own process group (or, with
    ``command``, another server taking ``--host``/``--port``, e.g. ``("bench._floor_app",)``)."""

    def __init__(
        self,
        env: dict[str, str],
        log_path: Path,
        *,
        port: int | None = None,
        extra_args: Sequence[str] = (),
        command: Sequence[str] = ("app.cli", "serve"),
    ) -> None:
        self.port = port or free_port()
        self.base_url = f"http://127.0.0.1:{self.port}"
        self.ws_url = f"ws://127.0.0.1:{self.port}"
        self.log_path = log_path
        self._log = log_path.open("wb")
        cmd = [
            sys.executable,
            "-m",
            *command,
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
            *extra_args,
        ]
        self.proc = subprocess.Popen(
            cmd,
            cwd=REPO,
            env={**os.environ, **env},
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )

    @property
    def pid(self) -> int:
        return self.proc.pid

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        import httpx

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
            time.sleep(0.1)
        raise RuntimeError(f"server not healthy after {timeout_s:.0f} s: {self.tail()}")

    def tail(self, n: int = 2000) -> str:
        with contextlib.suppress(OSError):
            return self.log_path.read_text(errors="replace")[-n:]
        return ""

    def cpu(self) -> float:
        return cpu_seconds(self.proc.pid)

    def terminate(self) -> None:
        """Send SIGTERM to the group (without waiting): lets several servers stop together."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, signal.SIGTERM)

    def stop(self, timeout_s: float = 10.0) -> None:
        self.terminate()
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(5)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)  # stragglers in the group, if any
        self._log.close()


# ------------------------------------------------------------------------------ stream listener


def _stamp(
    msg: dict[str, Any],
    now: float,
    last_seq: int | None,
    info: dict[str, Any],
    rows: list[tuple[Any, ...]],
) -> int | None:
    """Count one stream message (a seq gap, a pose's arrival); the last seq seen."""
    info["messages"] += 1
    kind = msg.get("type")
    if kind == "snapshot":
        return int(msg["seq"])
    if kind != "heartbeat":
        seq = int(msg["seq"])
        if last_seq is not None and seq != last_seq + 1:
            info["seq_gaps"] += 1
        last_seq = seq
    if kind == "pose":
        data = msg["data"]
        ts = float(msg.get("ts", data["ts"]))
        rows.append((int(data["agent_id"]), ts, now))
    return last_seq


def _listen(url: str, out_path: str, clock: str, ready: Any, stop: Any) -> None:
    """Child process: stamp every stream message until ``stop``; dump them as JSON.

    rows: ``(agent_id, ts, arrival)`` per pose message, ``arrival`` from ``clock``
    (``perf_counter``: CLOCK_MONOTONIC, system-wide on Linux; ``time``: wall clock)."""
    import orjson
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed

    with contextlib.suppress(ImportError):  # the listener shares the machine: keep it cheap
        import uvloop

        asyncio.set_event_loop_policy(uvloop.EventLoopPolicy())
    now_fn = time.perf_counter if clock == "perf_counter" else time.time
    rows: list[tuple[Any, ...]] = []
    info: dict[str, Any] = {"seq_gaps": 0, "messages": 0, "disconnects": 0, "closed": None}
    cpu0 = time.process_time()

    async def watch_stop(ws: Any) -> None:
        while not stop.is_set():
            await asyncio.sleep(0.05)
        await ws.close()

    async def main() -> None:
        last_seq: int | None = None
        first = True
        while not stop.is_set():
            try:
                async with connect(url, max_size=None, ping_interval=None, compression=None) as ws:
                    if first:
                        ready.set()
                        first = False
                    watcher = asyncio.create_task(watch_stop(ws))
                    try:
                        async for text in ws:
                            now = now_fn()
                            # a frame per message, or (``batch=1``) a message per line
                            for line in str(text).split("\n"):
                                last_seq = _stamp(orjson.loads(line), now, last_seq, info, rows)
                    finally:
                        watcher.cancel()
                if not stop.is_set():
                    info["disconnects"] += 1
            except ConnectionClosed as exc:  # e.g. 1013 "client too slow": reconnect
                info["disconnects"] += 1
                info["closed"] = (
                    f"{exc.rcvd.code if exc.rcvd else '?'} {exc.rcvd.reason if exc.rcvd else exc}"
                )
                await asyncio.sleep(0.1)
            except OSError as exc:
                info["closed"] = repr(exc)
                await asyncio.sleep(0.2)

    try:
        asyncio.run(main())
    except Exception as exc:  # report, do not hang the parent
        info["closed"] = repr(exc)
        ready.set()
    info["cpu_s"] = time.process_time() - cpu0
    with open(out_path, "w") as f:
        json.dump({"info": info, "rows": rows}, f)


@dataclass
class Listener:
    """A dashboard client in a child process: ``start()`` connects, ``finish()`` returns
    ``{"info": {...}, "rows": [(agent_id, ts, arrival), ...]}``."""

    url: str
    out_path: Path
    clock: str = "perf_counter"
    ctx: Any = field(default_factory=lambda: mp.get_context("spawn"))

    def __post_init__(self) -> None:
        self.ready = self.ctx.Event()
        self.stop_evt = self.ctx.Event()
        self.proc = self.ctx.Process(
            target=_listen,
            args=(self.url, str(self.out_path), self.clock, self.ready, self.stop_evt),
            daemon=True,
        )

    def start(self, timeout_s: float = 30.0) -> None:
        self.proc.start()
        if not self.ready.wait(timeout_s):
            self.kill()
            raise RuntimeError("stream listener did not connect")

    def finish(self, settle_s: float = 0.5) -> dict[str, Any]:
        time.sleep(settle_s)  # let the last pose messages arrive
        self.stop_evt.set()
        self.proc.join(15)
        self.kill()
        try:
            return dict(json.loads(self.out_path.read_text()))
        except (OSError, ValueError):
            return {"info": {"closed": "no output"}, "rows": []}

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5)


# ------------------------------------------------------------------------------ stats, plots


def pct(a: Any, q: float, fmt: str = "{:.1f}") -> str:
    import numpy as np

    a = np.asarray(a)
    return fmt.format(float(np.percentile(a, q))) if a.size else "-"


COLORS = [
    (200, 80, 20),
    (30, 140, 240),
    (60, 170, 60),
    (40, 40, 220),
    (160, 60, 160),
    (20, 160, 160),
    (90, 90, 90),
    (0, 110, 200),
    (140, 140, 0),
    (200, 0, 120),
]


def draw_cdfs(
    series: Sequence[tuple[str, Any]],
    path: Path,
    title: str,
    *,
    width: int = 1100,
    height: int | None = None,
) -> None:
    """Latency CDFs (log x, ms) of labelled samples, drawn with OpenCV."""
    import cv2
    import numpy as np

    series = [(label, np.asarray(data, dtype=float)) for label, data in series]
    legend_h = 22 * len(series)
    w = width
    h = height or max(620, 420 + legend_h)
    left, right, top, bottom = 90, 30, 60 + legend_h, 80
    img = np.full((h, w, 3), 255, np.uint8)
    nonempty = [s for _, s in series if s.size]
    vals = np.concatenate(nonempty) if nonempty else np.array([1.0])
    vals = vals[np.isfinite(vals)]
    if not vals.size:
        vals = np.array([1.0])
    lo = 10 ** math.floor(math.log10(max(float(np.min(vals)), 0.1)))
    hi = 10 ** math.ceil(math.log10(max(float(np.max(vals)), lo * 10)))

    def px(ms: Any, frac: Any) -> tuple[Any, Any]:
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
            cv2.putText(img, f"{v:g}", (int(x) - 10, h - bottom + 22), font, 0.45, (60, 60, 60), 1)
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
        ly = 60 + 22 * i
        cv2.line(img, (left + 15, ly - 5), (left + 45, ly - 5), color, 3)
        cv2.putText(img, label, (left + 55, ly), font, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
    cv2.putText(img, title, (left, 35), font, 0.8, (0, 0, 0), 2, cv2.LINE_AA)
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
