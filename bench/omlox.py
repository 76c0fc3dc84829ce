"""omlox and MQTT fan-out benchmark: external fixes in, ``location_updates`` and fence events
out.

    .venv/bin/python -m bench.omlox [--rate 1000 --agents 20 --subscribers 10 --duration 10
                                     --senders 4 --profile server.prof]

Starts a real server (``python -m app.cli serve``, throw-away SQLite) with the MQTT bridge on a
Mosquitto of its own (``/usr/sbin/mosquitto``, free port; skipped without it), registers the
agents and one fence (a safety zone, x 2..5 m), opens ``--subscribers`` omlox WebSockets
(``location_updates``), one more on ``fence_events`` and one MQTT subscriber
(``vlp/+/+/pose``), each kind in a process of its own (``--in-process``: all in the senders'
process, as this bench first did), then posts ``--rate`` external (UWB) fixes per second with
``PUT /omlox/v2/providers/locations`` for ``--duration`` seconds: ``--senders`` concurrent
providers, each for its share of the agents, one batch every 50 ms (each agent's fixes in
order; the providers' batches spread evenly over the 50 ms, or with ``--phase burst`` all sent
at the same instant, a worst case that no set of independent providers keeps up). Every agent
swings along x between 0.5 and 3.5 m (4 s period, phases spread), so it enters the fence every
4 s.

Before anything is measured, every provider posts one location (its binding stored and
announced, its track started, the route's handler built: the start of a fleet, 150 ms for that
first batch, printed apart). Latency: from each fix's ``timestamp_generated`` (stamped just
before its batch is sent) to its arrival at each subscriber (same machine, wall clock); for a
fence entry, from the entry's ``entry_time`` (the time of the fix whose fused position crossed
into the fence). Gaps: every subscriber must receive every fix (counted per subscriber).
``--profile``: the server runs under cProfile and writes its profile there. Prints one table
(markdown).
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import shutil
import socket
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import orjson
import websockets

from app.omlox import model
from bench.loadgen.servers import ServerProcess

ADMIN = "bench-admin"
MOSQUITTO = shutil.which("mosquitto") or "/usr/sbin/mosquitto"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _start_broker(workdir: Path) -> tuple[subprocess.Popen[bytes] | None, int]:
    if not Path(MOSQUITTO).exists():
        return None, 0
    port = _free_port()
    conf = workdir / "mosquitto.conf"
    conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\nset_tcp_nodelay true\n")
    proc = subprocess.Popen([MOSQUITTO, "-c", str(conf)], stderr=subprocess.DEVNULL)
    for _ in range(200):
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return proc, port
        time.sleep(0.05)
    raise RuntimeError("mosquitto did not start")


def _mqtt_listener(port: int, lat: list[float]) -> Any:
    import paho.mqtt.client as mqtt
    from paho.mqtt.enums import CallbackAPIVersion

    client = mqtt.Client(CallbackAPIVersion.VERSION2, client_id="bench-listener")
    lock = threading.Lock()

    def on_message(_c: Any, _u: Any, msg: Any) -> None:
        now = time.time()
        if msg.retain:
            return
        data = orjson.loads(msg.payload)
        with lock:
            lat.append(now - float(data["ts"]))

    client.on_connect = lambda c, *_: c.subscribe("vlp/+/+/pose", qos=0)
    client.on_message = on_message
    client.connect("127.0.0.1", port)
    client.loop_start()
    return client


def _location_ts(item: dict[str, Any]) -> float | None:
    """When a ``location_updates`` item was generated (unix s)."""
    return datetime.fromisoformat(item["timestamp_generated"]).timestamp()


def _entry_ts(item: dict[str, Any]) -> float | None:
    """When a ``fence_events`` item's entry happened (unix s); None for other events."""
    if item.get("event_type") != "region_entry":
        return None
    return datetime.fromisoformat(item["entry_time"]).timestamp()


async def _subscriber(
    url: str,
    topic: str,
    stamp: Callable[[dict[str, Any]], float | None],
    lat: list[float],
    ready: asyncio.Event,
    stop: asyncio.Event,
) -> None:
    """Subscribe to ``topic``; the age of every payload item ``stamp`` dates goes to ``lat``."""
    async with websockets.connect(url, max_size=None) as ws:
        await ws.send(orjson.dumps({"event": "subscribe", "topic": topic}).decode())
        await ws.recv()
        ready.set()
        while not stop.is_set():
            try:
                text = await asyncio.wait_for(ws.recv(), 0.5)
            except TimeoutError:
                continue
            now = time.time()
            for item in orjson.loads(text).get("payload", []):
                ts = stamp(item)
                if ts is not None:
                    lat.append(now - ts)


def _ws_listener_main(url: str, n: int, conn: Any) -> None:
    """A process of its own for the omlox WebSocket subscribers (``n`` on
    ``location_updates``, one on ``fence_events``): ``ready`` once all are subscribed, then
    every latency list and this process's CPU seconds sent back on ``stop``."""

    async def main() -> None:
        lat: list[list[float]] = [[] for _ in range(n + 1)]
        stop = asyncio.Event()
        readies = [asyncio.Event() for _ in range(n + 1)]
        tasks = [
            asyncio.create_task(
                _subscriber(url, "location_updates", _location_ts, lat[i], readies[i], stop)
            )
            for i in range(n)
        ]
        tasks.append(
            asyncio.create_task(
                _subscriber(url, "fence_events", _entry_ts, lat[n], readies[n], stop)
            )
        )
        await asyncio.wait_for(asyncio.gather(*(e.wait() for e in readies)), 30)
        conn.send("ready")
        while not conn.poll():
            await asyncio.sleep(0.2)
        stop.set()
        await asyncio.gather(*tasks, return_exceptions=True)
        conn.send((lat, _own_cpu()))

    asyncio.run(main())


def _mqtt_listener_main(port: int, conn: Any) -> None:
    """A process of its own for the MQTT subscriber: as :func:`_ws_listener_main`."""
    lat: list[float] = []
    client = _mqtt_listener(port, lat)
    time.sleep(0.5)  # subscribed
    conn.send("ready")
    conn.recv()
    time.sleep(0.2)
    client.loop_stop()
    conn.send(([lat], _own_cpu()))


class _Listeners:
    """The subscribers in processes of their own (``spawn``: this one runs an event loop):
    the applications that subscribe are not the providers that post, and sharing one
    interpreter with the senders would add their GIL and event-loop waits to every latency."""

    def __init__(self, url: str, n: int, mqtt_port: int | None) -> None:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        self.pipes = []
        self.procs = []
        targets: list[tuple[Any, tuple[Any, ...]]] = [(_ws_listener_main, (url, n))]
        if mqtt_port is not None:
            targets.append((_mqtt_listener_main, (mqtt_port,)))
        for target, targs in targets:
            mine, theirs = ctx.Pipe()
            proc = ctx.Process(target=target, args=(*targs, theirs), daemon=True)
            proc.start()
            self.pipes.append(mine)
            self.procs.append(proc)

    def wait_ready(self, timeout: float = 60.0) -> None:
        for pipe in self.pipes:
            if not pipe.poll(timeout) or pipe.recv() != "ready":
                raise RuntimeError("a subscriber process did not come up")

    def stop(self) -> tuple[list[list[list[float]]], float]:
        """Each process's latency lists, and their CPU seconds together."""
        for pipe in self.pipes:
            pipe.send("stop")
        out, cpu = [], 0.0
        for pipe, proc in zip(self.pipes, self.procs, strict=True):
            lists, used = pipe.recv()
            out.append(lists)
            cpu += used
            proc.join(10)
        return out, cpu

    def kill(self) -> None:
        for proc in self.procs:
            if proc.is_alive():
                proc.kill()


def _own_cpu() -> float:
    """CPU seconds of this process (the subscribers, the senders, the MQTT listener)."""
    import resource

    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _x(agent_index: int, t: float) -> float:
    """The swing of agent ``agent_index`` at time ``t`` (s): 0.5 .. 3.5 m, period 4 s."""
    return 2.0 + 1.5 * math.sin(2 * math.pi * (t / 4.0 + agent_index / 7.0))


def _location(index: int, agent: int, now: float, stamp: str) -> dict[str, Any]:
    """The UWB location of agent ``agent`` (the ``index``-th) at ``now``."""
    return {
        "position": {"type": "Point", "coordinates": [_x(index, now), 1.0]},
        "source": model.zone_id("0"),
        "provider_type": "uwb",
        "provider_id": f"uwb-{agent}",
        "accuracy": 0.3,
        "timestamp_generated": stamp,
        "trackables": [model.trackable_id(agent)],
    }


async def _warm_up(http: httpx.AsyncClient, agents: list[int]) -> float:
    """One location of every provider before anything is measured (ms it took), as
    ``bench.load`` warms its fleet: a provider's first location binds it to its trackable
    (stored, then announced) and starts its track, and the first request of a route builds
    its handler; that transient (150 ms for the first batch) is the start of a fleet, not its
    steady state, and it is reported apart."""
    now = time.time()
    stamp = datetime.fromtimestamp(now, UTC).isoformat()
    body = [_location(i, agent, now, stamp) for i, agent in enumerate(agents)]
    t0 = time.perf_counter()
    (await http.put("/omlox/v2/providers/locations", json=body)).raise_for_status()
    took = (time.perf_counter() - t0) * 1e3
    await asyncio.sleep(1.0)
    return took


async def _sender(
    http: httpx.AsyncClient,
    agents: list[tuple[int, int]],
    share: float,
    period: float,
    duration: float,
    t_start: float,
    put_ms: list[float],
    offset: float = 0.0,
) -> int:
    """One provider: a batch of its ``agents``' fixes every ``period``, ``share`` fixes a
    batch on average, the first ``offset`` s after ``t_start``."""
    sent = 0
    k = 0
    cursor = 0
    t_start += offset
    await asyncio.sleep(max(0.0, t_start - time.perf_counter()))
    while time.perf_counter() - t_start < duration:
        now = time.time()
        stamp = datetime.fromtimestamp(now, UTC).isoformat()
        body = []
        for _ in range(math.floor((k + 1) * share) - math.floor(k * share)):
            index, agent = agents[cursor % len(agents)]
            cursor += 1
            body.append(_location(index, agent, now, stamp))
        t0 = time.perf_counter()
        r = await http.put("/omlox/v2/providers/locations", json=body)
        put_ms.append((time.perf_counter() - t0) * 1e3)
        r.raise_for_status()
        sent += len(body)
        k += 1
        next_at = t_start + k * period
        await asyncio.sleep(max(0.0, next_at - time.perf_counter()))
    return sent


async def run(args: argparse.Namespace) -> str:
    workdir = Path(tempfile.mkdtemp(prefix="bench-omlox-"))
    broker, mqtt_port = _start_broker(workdir)
    env = {
        "VLP_DATABASE_URL": f"sqlite:///{workdir / 'bench.db'}",
        "VLP_ADMIN_TOKEN": ADMIN,
        "VLP_ENV": "development",
        "VLP_RATE_LIMIT_PER_TOKEN": "100000/second",
        "VLP_WS_MAX_PER_TOKEN": "0",
    }
    if broker is not None:
        env["VLP_MQTT_URL"] = f"mqtt://127.0.0.1:{mqtt_port}"
    command: tuple[str, ...] = ("app.cli", "serve")
    if args.profile:
        command = ("bench.omlox", "--serve-profiled", str(Path(args.profile).resolve()))
    server = ServerProcess(env, workdir / "server.log", command=command)
    mqtt_client = None
    listeners: _Listeners | None = None
    try:
        server.wait_ready()
        headers = {"Authorization": f"Bearer {ADMIN}"}
        async with httpx.AsyncClient(base_url=server.base_url, headers=headers) as http:
            r = await http.post(
                "/api/v1/lamps/import",
                json=[{"uid": "0101", "x": 0.0, "y": 0.0, "z": 2.0, "floor": "0"}],
            )
            r.raise_for_status()
            agents = []
            camera = {"width": 640, "height": 480, "fx": 500.0, "fy": 500.0, "cx": 320, "cy": 240}
            for i in range(args.agents):
                r = await http.post(
                    "/api/v1/agents", json={"name": f"tag-{i}", "kind": "robot", "camera": camera}
                )
                r.raise_for_status()
                agents.append(r.json()["id"])
            zone = {
                "name": "bench-fence",
                "floor": "0",
                "polygon": [[2.0, -1.0], [5.0, -1.0], [5.0, 3.0], [2.0, 3.0]],
                "safety_distance_m": 0.1,
            }
            (await http.post("/api/v1/zones", json=zone)).raise_for_status()
            warm_ms = await _warm_up(http, agents)
            ws_lat: list[list[float]] = [[] for _ in range(args.subscribers)]
            fence_lat: list[float] = []
            mqtt_lat: list[float] = []
            stop = asyncio.Event()
            url = f"{server.ws_url}/omlox/v2/ws/socket?token={ADMIN}"
            subs: list[asyncio.Task[None]] = []
            if args.in_process:
                if broker is not None:
                    mqtt_client = _mqtt_listener(mqtt_port, mqtt_lat)
                readies = [asyncio.Event() for _ in range(args.subscribers + 1)]
                subs = [
                    asyncio.create_task(
                        _subscriber(
                            url, "location_updates", _location_ts, ws_lat[i], readies[i], stop
                        )
                    )
                    for i in range(args.subscribers)
                ]
                subs.append(
                    asyncio.create_task(
                        _subscriber(url, "fence_events", _entry_ts, fence_lat, readies[-1], stop)
                    )
                )
                await asyncio.wait_for(asyncio.gather(*(e.wait() for e in readies)), 30)
            else:
                listeners = _Listeners(
                    url, args.subscribers, mqtt_port if broker is not None else None
                )
                await asyncio.to_thread(listeners.wait_ready)
            period = 0.05
            senders = max(1, min(args.senders, len(agents)))
            share = args.rate * period / senders
            put_ms: list[float] = []
            cpu0 = server.cpu()
            own0 = _own_cpu()
            t_start = time.perf_counter()
            indexed = list(enumerate(agents))
            counts = await asyncio.gather(
                *(
                    _sender(
                        http,
                        indexed[j::senders],
                        share,
                        period,
                        args.duration,
                        t_start,
                        put_ms,
                        period * j / senders if args.phase == "spread" else 0.0,
                    )
                    for j in range(senders)
                )
            )
            sent = sum(counts)
            elapsed = time.perf_counter() - t_start
            cpu_s = server.cpu() - cpu0
            own_s = _own_cpu() - own0
            await asyncio.sleep(2.0)
            stop.set()
            await asyncio.gather(*subs, return_exceptions=True)
            if listeners is not None:
                got, listener_cpu = await asyncio.to_thread(listeners.stop)
                own_s += listener_cpu
                ws_lat, fence_lat = got[0][: args.subscribers], got[0][args.subscribers]
                mqtt_lat = got[1][0] if len(got) > 1 else []
    finally:
        if listeners is not None:
            listeners.kill()
        if mqtt_client is not None:
            mqtt_client.loop_stop()
        server.stop()
        if broker is not None:
            broker.terminate()
            broker.wait(10)
        shutil.rmtree(workdir, ignore_errors=True)

    def row(name: str, values: list[float]) -> str:
        a = np.array(values) * 1e3 if values else np.array([np.nan])
        return (
            f"| {name} | {len(values)} / {sent} | {np.percentile(a, 50):.1f} | "
            f"{np.percentile(a, 99):.1f} | {a.max():.1f} |"
        )

    expected_entries = int(args.duration / 4.0 * len(agents))
    lines = [
        f"{sent} fixes in {elapsed:.1f} s ({sent / elapsed:.0f}/s asked {args.rate:.0f}/s), "
        f"{senders} senders x {share:.1f} per PUT ({args.phase}); "
        f"PUT p50 {np.percentile(put_ms, 50):.1f} ms, "
        f"p99 {np.percentile(put_ms, 99):.1f} ms; server CPU {cpu_s / elapsed:.2f} cores, "
        f"bench clients {own_s / elapsed:.2f}"
        f" ({'one process' if args.in_process else 'subscribers in processes of their own'}); "
        f"warm-up (every provider's first location, not measured) {warm_ms:.0f} ms; "
        f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}",
        "",
        "| subscriber | received | p50 ms | p99 ms | max ms |",
        "|---|---|---|---|---|",
    ]
    lines += [row(f"ws {i}", v) for i, v in enumerate(ws_lat)]
    if broker is not None:
        lines.append(row("mqtt", mqtt_lat))
    a = np.array(fence_lat) * 1e3 if fence_lat else np.array([np.nan])
    lines.append(
        f"| fence entries | {len(fence_lat)} (~{expected_entries} expected) | "
        f"{np.percentile(a, 50):.1f} | {np.percentile(a, 99):.1f} | {a.max():.1f} |"
    )
    return "\n".join(lines)


def _serve_profiled(path: str, argv: list[str]) -> None:
    """``vlp serve`` under cProfile, the profile written to ``path`` when it stops (uvicorn
    raises the SIGTERM it caught again after its shutdown, which would end the process before
    the profile is written: not here)."""
    import cProfile
    import signal

    from app.cli import cli

    signal.raise_signal = lambda _sig: None  # type: ignore[assignment]
    profile = cProfile.Profile()
    profile.enable()
    try:
        cli(["serve", *argv], standalone_mode=False)
    finally:
        profile.disable()
        profile.dump_stats(path)


def main() -> None:
    import sys

    if len(sys.argv) > 2 and sys.argv[1] == "--serve-profiled":
        _serve_profiled(sys.argv[2], sys.argv[3:])
        return
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--agents", type=int, default=20)
    parser.add_argument("--subscribers", type=int, default=10)
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--senders", type=int, default=4, help="concurrent providers")
    parser.add_argument(
        "--in-process",
        action="store_true",
        help="the subscribers in the senders' process (as before; their GIL and event-loop "
        "waits then count in every latency)",
    )
    parser.add_argument(
        "--phase",
        choices=("spread", "burst"),
        default="spread",
        help="spread: the providers' batches evenly apart in each period (independent "
        "providers); burst: all at the same instant (a worst case)",
    )
    parser.add_argument("--profile", help="run the server under cProfile, write it here")
    print(asyncio.run(run(parser.parse_args())))  # noqa: T201


if __name__ == "__main__":
    main()
