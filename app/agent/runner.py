"""The agent's loop: frames from the source, decoded (or cropped) on the robot, sent with the
sensors' readings at capture time, answers written to the outputs.

In survey mode (``--survey ID``) each frame with decoded lamps and the robot's own pose at
capture time (from a bag's or rosbridge's odometry or pose topic, or ``pose`` JSON lines) becomes
a survey sample (the camera's pose: the robot's composed with ``camera_mount``; pitch and roll
from gravity where there is one), posted in batches instead of observations.

Exit codes (:func:`run_agent`): 0 a finite source ended and every answer is in; 2 a bad
configuration; 3 the server refused the token (revoked, another agent's): no retry; 4 the
source ended but some observations were never delivered; 5 the camera gave no frame; 6 the
server refused the survey (unknown, applied, another robot's).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import resource
import sys
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any
from urllib.parse import quote

import httpx
import numpy as np

from app.agent.config import AgentConfig, ConfigError, load_camera
from app.agent.frames import Frame, NoFramesError, Source
from app.agent.local import AuthRefused, LocalDecoder, Registry, Seen, crops_of
from app.agent.outputs import Output, covariance, open_output
from app.agent.sensors import SensorBuffer, start_sensor_input
from app.agent.sources import open_source
from app.agent.transport import (
    Answer,
    FramesLink,
    IngestLink,
    Outgoing,
    SurveyLink,
    SurveyRefused,
)

if TYPE_CHECKING:  # --metrics-port only: prometheus_client is imported when it is asked for
    from app.agent.metrics import AgentMetrics

log = logging.getLogger("vlp.agent")

EXIT_OK, EXIT_CONFIG, EXIT_AUTH, EXIT_UNDELIVERED, EXIT_NO_FRAMES = 0, 2, 3, 4, 5
EXIT_SURVEY = 6
MIN_DECODED_FOR_OBSERVATION = 3  # auto: fewer decoded lamps than this and some unread: crops


@dataclass
class RunStats:
    frames: int = 0
    no_lamps: int = 0
    fixes: int = 0
    edge_ms: list[float] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)
    bytes_per_fix: list[int] = field(default_factory=list)
    lamps_seen: int = 0
    started: float = field(default_factory=time.time)

    def summary(self) -> dict[str, Any]:
        def pct(v: list[float], q: float) -> float | None:
            return round(float(np.percentile(v, q)), 3) if v else None

        return {
            "frames": self.frames,
            "fixes": self.fixes,
            "no_lamps": self.no_lamps,
            "edge_ms_p50": pct(self.edge_ms, 50),
            "edge_ms_p99": pct(self.edge_ms, 99),
            "latency_ms_p50": pct(self.latency_ms, 50),
            "latency_ms_p99": pct(self.latency_ms, 99),
            "bytes_per_fix": pct([float(b) for b in self.bytes_per_fix], 50),
        }


class Agent:
    def __init__(self, cfg: AgentConfig) -> None:
        self.cfg = cfg
        self.camera = load_camera(cfg.camera)
        self.outputs: list[Output] = [open_output(s) for s in cfg.output]
        # local and survey send only lamps whose centre positions: border lamps are not decoded
        self.decoder = LocalDecoder(
            self.camera, decode_unreliable=cfg.decode == "auto", accumulate=cfg.partial_views
        )
        self.sensors = SensorBuffer()
        if cfg.survey_start is not None:
            x, y, yaw, *z = cfg.survey_start
            self.sensors.start_dead_reckoning(x, y, yaw, z[0] if z else 0.0)
        self.stats = RunStats()
        self.registry = Registry(cfg.http_base, cfg.token, cfg.cache_dir)
        self.link: IngestLink | FramesLink | None = None
        self.ingest: IngestLink | None = None
        self.frames_link: FramesLink | None = None
        self.survey_link: SurveyLink | None = None
        self.metrics: AgentMetrics | None = None
        self.metrics_port: int | None = None
        self.last_status = 0.0
        self.no_pose = 0
        self._refresh_now = asyncio.Event()
        self.stream_state = "off"

    # ------------------------------------------------------------------ answers -> outputs

    def base_record(self, frame: Frame) -> dict[str, Any]:
        rec: dict[str, Any] = {"frame": frame.index}
        if frame.name:
            rec["source"] = frame.name
        rec["ts"] = round(frame.ts, 6)
        if frame.stamp is not None and abs(frame.stamp - frame.ts) > 1e-6:
            rec["stamp"] = round(frame.stamp, 6)  # the recorded capture time (a bag's)
        return rec

    def emit(self, rec: dict[str, Any]) -> None:
        for out in self.outputs:
            try:
                out.write(rec)
            except Exception as exc:  # noqa: BLE001 - one output's fault must not stop the rest
                log.warning("output %s: %s", type(out).__name__, exc)

    def on_answer(self, ans: Answer) -> None:
        out = ans.out
        rec = self.base_record(out.frame)
        rec["lamps_seen"] = len(out.payload.get("lamps", [])) or len(out.files)
        rec["bytes_sent"] = out.bytes_sent
        if out.edge_ms is not None:
            rec["edge_ms"] = round(out.edge_ms, 2)
        for key in ("gravity_cam", "odometry", "heading_deg"):  # the sensors sent with it
            if key in out.payload:
                rec[key] = out.payload[key]
        if ans.kind == "ack" and ans.result is not None:
            res = ans.result
            rec.update(
                status="ok" if res.get("pose") else "no_fix",
                pose=res.get("pose"),
                accuracy_m=res.get("accuracy_m"),
                method=res.get("method"),
                lamps_used=res.get("lamps_used"),
                track=res.get("track"),
            )
            if res.get("fix_error"):
                rec["fix_error"] = res["fix_error"]
            rec["covariance"] = covariance(rec)
            latency = (ans.at - out.frame.ts) * 1e3
            rec["latency_ms"] = round(latency, 2)
            if res.get("pose"):
                self.stats.fixes += 1
                self.stats.latency_ms.append(latency)
                self.stats.bytes_per_fix.append(out.bytes_sent)
                if self.metrics is not None:
                    self.metrics.latency_ms.observe(latency)
        else:
            rec["status"] = ans.kind
            if ans.detail is not None:
                rec["detail"] = ans.detail
        self.emit(rec)

    def on_notice(self, msg: dict[str, Any]) -> None:
        """A message the server pushed on the ingest socket: ``lamps_changed`` refreshes the
        registry now (the next frames decode with it)."""
        if msg.get("type") == "lamps_changed":
            log.info("lamps_changed (ingest): refreshing the registry")
            self._refresh_now.set()

    def on_reconnect(self) -> None:
        """The ingest link is back: a ``lamps_changed`` pushed while it was down was missed, so
        the registry is checked now (a 304 if it did not change)."""
        self._refresh_now.set()

    # ------------------------------------------------------------------ frames -> messages

    def process(self, frame: Frame) -> tuple[list[Seen], dict[str, Any], float]:
        """Decode (or find) the lamps of a frame: runs in a worker thread; returns the lamps,
        the sensor fields at capture time and the CPU time spent, ms."""
        t0 = time.thread_time()
        if self.cfg.decode == "server":
            regions = self.decoder.detect(frame.image)
            seen = [
                Seen(None, r.center, r.bbox, "too-small" if r.too_small else "crop", True)
                for r in regions
                if not r.too_small
            ]
        else:
            # the registry as last fetched (a no-op unless it changed): swapped here, between
            # two frames in the decoding thread, never under a decode that is running
            self.decoder.use_registry(self.registry)
            seen = self.decoder.decode(frame.image)
        sensors = dict(frame.sensors) if frame.sensors is not None else self.sensors.at(frame.ts)
        if "gravity_cam" not in sensors and self.cfg.gravity_cam is not None:
            sensors["gravity_cam"] = list(self.cfg.gravity_cam)
        return seen, sensors, (time.thread_time() - t0) * 1e3

    def message(self, frame: Frame, seen: list[Seen], sensors: dict[str, Any]) -> Outgoing | None:
        sensors = {k: v for k, v in sensors.items() if k != "robot_pose"}
        decoded = [s for s in seen if s.uid is not None and s.reliable]
        unread = [s for s in seen if s.uid is None and s.method != "too-small"]
        mode = self.cfg.decode
        use_crops = mode == "server" or (
            mode == "auto" and unread and len(decoded) < MIN_DECODED_FOR_OBSERVATION
        )
        if use_crops:
            todo = [s for s in seen if s.method != "too-small"]
            if not todo:
                return None
            t0 = time.thread_time()
            files, offsets = crops_of(frame.image, todo, jpeg_quality=self.cfg.jpeg_quality)
            self.stats.edge_ms[-1] += (time.thread_time() - t0) * 1e3
            meta: dict[str, Any] = {"ts": frame.ts, "crop_offsets": offsets}
            if "gravity_cam" in sensors:
                meta["gravity_cam"] = sensors["gravity_cam"]
            if "heading_deg" in sensors:
                meta["heading_deg"] = sensors["heading_deg"]
            return Outgoing(frame.index, frame, meta, files=files, offsets=offsets)
        if not decoded and "odometry" not in sensors:
            return None
        payload: dict[str, Any] = {
            "ts": round(frame.ts, 6),
            "lamps": [
                {"uid": s.uid, "u": round(s.center[0], 2), "v": round(s.center[1], 2)}
                | ({"ambiguous": True} if s.ambiguous else {})
                for s in decoded
            ],
            **sensors,
        }
        return Outgoing(frame.index, frame, payload)

    def survey_sample(
        self, frame: Frame, seen: list[Seen], sensors: dict[str, Any]
    ) -> dict[str, Any] | None:
        """The ``POST /surveys/{id}/samples`` item of a frame: its decoded lamps (uid, or an
        FDMA frequency) with the camera's pose; None without lamps or without a pose."""
        robot = sensors.get("robot_pose")
        dets: list[dict[str, Any]] = []
        for s in seen:
            if not s.reliable or s.ambiguous or (s.uid is None and s.frequency_hz is None):
                continue  # a survey learns lamp positions: only firm identities
            det: dict[str, Any] = {"u": round(s.center[0], 2), "v": round(s.center[1], 2)}
            if s.uid is not None:
                det["uid"] = s.uid
            else:
                det["frequency_hz"] = round(float(s.frequency_hz or 0.0), 2)
            dets.append(det)
        if robot is None or not dets:
            return None
        dx, dy, dz, dyaw = self.cfg.camera_mount
        yaw = math.radians(robot["yaw_deg"])
        c, s_ = math.cos(yaw), math.sin(yaw)
        pose: dict[str, Any] = {
            "x": round(robot["x"] + c * dx - s_ * dy, 5),
            "y": round(robot["y"] + s_ * dx + c * dy, 5),
            "z": round(robot["z"] + dz, 5),
            "yaw_deg": round((robot["yaw_deg"] + dyaw + 180.0) % 360.0 - 180.0, 4),
        }
        g = sensors.get("gravity_cam")
        if g is not None:  # g = (sin p, -sin r cos p, -cos r cos p) for R_wc = Rz Ry(p) Rx(r)
            pose["pitch_deg"] = round(math.degrees(math.asin(max(-1.0, min(1.0, g[0])))), 4)
            pose["roll_deg"] = round(math.degrees(math.atan2(-g[1], -g[2])), 4)
        if robot.get("cov") is not None:
            pose["cov"] = robot["cov"]
        return {"ts": round(frame.stamp or frame.ts, 6), "pose": pose, "detections": dets}

    # ------------------------------------------------------------------ the loop

    async def run(self) -> int:
        cfg = self.cfg
        async with httpx.AsyncClient(timeout=httpx.Timeout(10.0, connect=3.0)) as client:
            try:
                await self.registry.refresh(client)
            except AuthRefused as exc:
                return self._fail(EXIT_AUTH, f"token refused by {cfg.server}: {exc}")
            except (httpx.HTTPError, ValueError) as exc:
                if not self.registry.load_cache():
                    log.warning("registry not fetched (%s) and no cache: decoding blind", exc)
            self.decoder.use_registry(self.registry)
            if cfg.decode != "server":
                warm = await asyncio.to_thread(self.decoder.warm_up, self.registry)
                log.info("decoder warmed up in %.0f ms", warm)
            if self.registry.clock_offset_s is not None:
                log.info("clock offset to the server: %+.2f s", self.registry.clock_offset_s)
            try:
                source = open_source(
                    cfg.source,
                    rate=cfg.rate,
                    width=self.camera.width,
                    height=self.camera.height,
                    exposure_us=cfg.exposure_us,
                    frame_timeout_s=cfg.frame_timeout_s,
                    max_frames=cfg.max_frames,
                    ros_topics=cfg.ros_topics,
                    imu_to_camera=cfg.imu_to_camera,
                )
            except NoFramesError as exc:
                return self._fail(EXIT_NO_FRAMES, str(exc))
            if cfg.survey is not None:
                refused = await self._check_survey(client)
                if refused is not None:
                    source.close()
                    return refused
            log.info("source: %s", source.describe())
            for out in self.outputs:
                await out.start()
            tasks: list[asyncio.Task[Any]] = []
            sensor_input = None
            if cfg.sensors:
                sensor_input = await start_sensor_input(cfg.sensors, self.sensors)
            if cfg.metrics_port is not None:
                from app.agent.metrics import AgentMetrics

                self.metrics = AgentMetrics(self)
                try:
                    self.metrics_port = self.metrics.start(cfg.metrics_host, cfg.metrics_port)
                except OSError as exc:
                    source.close()
                    return self._fail(
                        EXIT_CONFIG, f"metrics on {cfg.metrics_host}:{cfg.metrics_port}: {exc}"
                    )
                log.info("metrics on http://%s:%d/metrics", cfg.metrics_host, self.metrics_port)
            common = {"max_in_flight": cfg.max_in_flight, "backoff_max_s": cfg.backoff_max_s}
            if cfg.survey is not None:
                self.survey_link = SurveyLink(
                    client,
                    f"{cfg.http_base}/api/v1/surveys/{cfg.survey}/samples",
                    cfg.token,
                    batch=cfg.survey_batch,
                    buffer_max=cfg.survey_buffer,
                    backoff_max_s=cfg.backoff_max_s,
                )
                tasks.append(asyncio.create_task(self.survey_link.run(), name="survey"))
            elif cfg.decode != "server":
                url = f"{cfg.ws_base}/ws/v1/agents/{cfg.agent_id}?token={quote(cfg.token)}"
                self.ingest = IngestLink(
                    url,
                    self.on_answer,
                    offline_buffer=cfg.offline_buffer,
                    on_notice=self.on_notice,
                    on_reconnect=self.on_reconnect,
                    **common,
                )
                tasks.append(asyncio.create_task(self.ingest.run(), name="ingest"))
            if cfg.decode != "local" and cfg.survey is None:
                self.frames_link = FramesLink(
                    client,
                    f"{cfg.http_base}/api/v1/agents/{cfg.agent_id}/frames",
                    cfg.token,
                    self.on_answer,
                    **common,
                )
            tasks.append(asyncio.create_task(self._refresh_loop(client), name="registry"))
            if cfg.stream_token is not None:
                tasks.append(asyncio.create_task(self._stream_loop(client), name="stream"))
            if source.finite and self.ingest is not None:
                # a file plays on its own clock: let the link come up first (bounded), or its
                # first frames would wait in the offline buffer and count the connect as latency
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(3.0):
                        await self.ingest.up.wait()
            try:
                code = await self._loop(source, tasks)
            finally:
                source.close()
                for task in tasks:
                    task.cancel()
                    with contextlib.suppress(asyncio.CancelledError, Exception):
                        await task
                if self.frames_link is not None:
                    await self.frames_link.close()
                for out in self.outputs:
                    await out.close()
                if sensor_input is not None:
                    sensor_input.close()
                if self.metrics is not None:
                    self.metrics.close()
            self._summary()
            return code

    async def _check_survey(self, client: httpx.AsyncClient) -> int | None:
        """The survey exists, is this robot's and is not applied: else an exit code."""
        url = f"{self.cfg.http_base}/api/v1/surveys/{self.cfg.survey}"
        try:
            r = await client.get(url, headers=self.registry.headers)
        except httpx.HTTPError as exc:
            log.warning("survey %s not checked (%s): samples wait for the server", url, exc)
            return None
        if r.status_code == 401:
            return self._fail(EXIT_AUTH, f"token refused by {self.cfg.server}")
        if r.status_code in (403, 404):
            why = "is another robot's" if r.status_code == 403 else "does not exist"
            return self._fail(EXIT_SURVEY, f"survey {self.cfg.survey} {why} (HTTP {r.status_code})")
        if r.status_code == 200 and r.json().get("status") == "applied":
            return self._fail(
                EXIT_SURVEY, f"survey {self.cfg.survey} was applied already; open a new one"
            )
        return None

    async def _loop(self, source: Source, tasks: list[asyncio.Task[Any]]) -> int:
        it = iter(source.frames())
        done = object()
        while True:
            refused = self._refused(tasks)
            if refused is not None:
                return self._fail(EXIT_SURVEY if "survey" in refused else EXIT_AUTH, refused)
            try:
                frame = await asyncio.to_thread(next, it, done)
            except NoFramesError as exc:
                return self._fail(EXIT_NO_FRAMES, str(exc))
            if frame is done:
                break
            assert isinstance(frame, Frame)
            if self.cfg.max_frames is not None and frame.index >= self.cfg.max_frames:
                break
            seen, sensors, cpu_ms = await asyncio.to_thread(self.process, frame)
            self.stats.frames += 1
            self.stats.edge_ms.append(cpu_ms)
            self.stats.lamps_seen = sum(1 for s in seen if s.uid)
            if self.metrics is not None:
                self.metrics.frame(cpu_ms)
            if self.survey_link is not None:
                self._survey_frame(frame, seen, sensors)
                self._status()
                continue
            msg = self.message(frame, seen, sensors)
            if msg is None:
                self.stats.no_lamps += 1
                rec = self.base_record(frame)
                rec.update(status="no_lamps", lamps_seen=len(seen))
                self.emit(rec)
            else:
                msg.edge_ms = cpu_ms
                try:
                    link = self.frames_link if msg.files else self.ingest
                    assert link is not None
                    await link.submit(msg)
                except AuthRefused as exc:
                    return self._fail(EXIT_AUTH, str(exc))
            self._status()
        return await self._drain(tasks)

    def _survey_frame(self, frame: Frame, seen: list[Seen], sensors: dict[str, Any]) -> None:
        assert self.survey_link is not None
        sample = self.survey_sample(frame, seen, sensors)
        rec = self.base_record(frame)
        rec["lamps_seen"] = sum(1 for s in seen if s.uid or s.frequency_hz)
        if sample is None:
            if "robot_pose" not in sensors:
                self.no_pose += 1
                rec["status"] = "no_pose"
            else:
                self.stats.no_lamps += 1
                rec["status"] = "no_lamps"
        else:
            self.survey_link.add(sample)
            rec.update(status="sampled", pose=sample["pose"], detections=sample["detections"])
        self.emit(rec)

    async def _drain(self, tasks: list[asyncio.Task[Any]]) -> int:
        deadline = time.monotonic() + self.cfg.drain_timeout_s
        survey = self.survey_link
        if survey is not None:
            while not await survey.drain(min(0.5, max(0.0, deadline - time.monotonic()))):
                refused = self._refused(tasks)
                if refused is not None:
                    return self._fail(EXIT_SURVEY if "survey" in refused else EXIT_AUTH, refused)
                if time.monotonic() >= deadline:
                    left = len(survey.pending) + len(survey.inflight or ())
                    return self._fail(
                        EXIT_UNDELIVERED,
                        f"{left} survey samples still unposted after "
                        f"{self.cfg.drain_timeout_s:g} s (server unreachable?)",
                    )
            refused = self._refused(tasks)
            if refused is not None:
                return self._fail(EXIT_SURVEY if "survey" in refused else EXIT_AUTH, refused)
        for link in (self.ingest, self.frames_link):
            if link is None:
                continue
            while not await link.drain(min(0.5, max(0.0, deadline - time.monotonic()))):
                refused = self._refused(tasks)
                if refused is not None:
                    return self._fail(EXIT_AUTH, refused)
                if time.monotonic() >= deadline:
                    left = len(link.in_flight) + (1 if link.pending else 0)
                    left += len(getattr(link, "offline", ()))
                    return self._fail(
                        EXIT_UNDELIVERED,
                        f"{left} observations still undelivered after "
                        f"{self.cfg.drain_timeout_s:g} s (server unreachable?)",
                    )
        return EXIT_OK

    def _refused(self, tasks: list[asyncio.Task[Any]]) -> str | None:
        for task in tasks:
            if task.done() and not task.cancelled():
                exc = task.exception()
                if isinstance(exc, AuthRefused):
                    return f"token refused by {self.cfg.server}: {exc}"
                if isinstance(exc, SurveyRefused):
                    return f"the server refused samples for survey {self.cfg.survey}: {exc}"
        if self.frames_link is not None and self.frames_link.refused is not None:
            return f"token refused by {self.cfg.server}: {self.frames_link.refused}"
        return None

    async def _refresh_loop(self, client: httpx.AsyncClient) -> None:
        """The registry checked every ``registry_refresh_s`` and at once when asked (a
        ``lamps_changed``, a reconnect). A check that fails is tried again after 1, 2, 4 ... s
        (at most the period): the one a reconnect asks for may meet a server still starting,
        or a pooled connection to the one that died, and a change missed while the link was
        down must not wait a whole period."""
        retry_s: float | None = None
        while True:
            wait_s = self.cfg.registry_refresh_s if retry_s is None else retry_s
            # asyncio.timeout, not wait_for: 3.11's wait_for can swallow the cancellation that
            # stops this task when the two meet (the task then never ends)
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(wait_s):
                    await self._refresh_now.wait()
            self._refresh_now.clear()
            try:
                await self.registry.refresh(client)  # the decoder takes it up at the next frame
            except (httpx.HTTPError, ValueError):
                retry_s = min(2.0 * retry_s if retry_s else 1.0, self.cfg.registry_refresh_s)
            else:
                retry_s = None

    async def _stream_loop(self, client: httpx.AsyncClient) -> None:
        """The positions stream (a viewer token): a ``lamps_changed`` message refreshes the
        registry at once; everything else is ignored. Reconnects with backoff; a refused
        token is said once and the stream left (the ETag polling goes on)."""
        from websockets.asyncio.client import connect
        from websockets.exceptions import ConnectionClosed, InvalidStatus, WebSocketException

        token = self.cfg.stream_token or ""
        url = f"{self.cfg.ws_base}/ws/v1/positions"
        if token:
            url += f"?token={quote(token)}"
        attempt = 0
        while True:
            try:
                async with connect(url, open_timeout=5, max_size=2**24) as ws:
                    attempt = 0
                    self.stream_state = "up"
                    async for raw in ws:
                        for line in str(raw).splitlines():
                            if '"lamps_changed"' not in line:
                                continue
                            with contextlib.suppress(ValueError):
                                if json.loads(line).get("type") == "lamps_changed":
                                    log.info("lamps_changed: refreshing the registry")
                                    self._refresh_now.set()
            except ConnectionClosed as exc:
                if exc.rcvd is not None and exc.rcvd.code == 1008:
                    log.warning("positions stream refused: %s", exc.rcvd.reason)
                    self.stream_state = "refused"
                    return
            except InvalidStatus as exc:
                if exc.response.status_code in (401, 403):
                    log.warning("positions stream refused (HTTP %s)", exc.response.status_code)
                    self.stream_state = "refused"
                    return
            except (OSError, WebSocketException, TimeoutError):
                pass
            self.stream_state = "down"
            attempt += 1
            await asyncio.sleep(min(self.cfg.backoff_max_s, 0.1 * 2 ** min(attempt, 10)))

    def links(self) -> list[tuple[str, Any]]:
        pairs = (
            ("ingest", self.ingest),
            ("frames", self.frames_link),
            ("survey", self.survey_link),
        )
        return [(name, link) for name, link in pairs if link is not None]

    def link_stats(self) -> dict[str, Any]:
        return {name: link.stats.as_dict() for name, link in self.links()}

    def _status(self) -> None:
        if not self.cfg.status or not sys.stderr.isatty():
            return
        now = time.time()
        if now - self.last_status < 1.0:
            return
        self.last_status = now
        s = self.stats
        el = max(now - s.started, 1e-6)
        link = self.ingest or self.frames_link or self.survey_link
        state = link.stats.state if link else "-"
        edge = np.median(s.edge_ms[-50:]) if s.edge_ms else 0.0
        sys.stderr.write(
            f"\r{s.frames / el:5.1f} fps  decode {edge:5.1f} ms  lamps {s.lamps_seen}  "
            f"fixes/s {s.fixes / el:5.1f}  link {state}   "
        )
        sys.stderr.flush()

    def _fail(self, code: int, message: str) -> int:
        sys.stderr.write(f"vlp agent: error: {message}\n")
        return code

    def _summary(self) -> None:
        summary = {
            **self.stats.summary(),
            "links": self.link_stats(),
            "clock_offset_s": None
            if self.registry.clock_offset_s is None
            else round(self.registry.clock_offset_s, 3),
            "registry_lamps": len(self.registry.lamps),
            "registry_refreshes": dict(self.registry.refreshes),
            "peak_rss_mb": round(peak_rss_mb(), 1),
        }
        if self.survey_link is not None:
            summary["survey"] = {
                **self.survey_link.stats.as_dict(),
                "no_pose": self.no_pose,
                "server_samples": self.survey_link.server_total,
            }
        log.info("summary %s", json.dumps(summary))
        self.final = summary


def peak_rss_mb() -> float:
    """This process's peak resident memory, MB: ``VmHWM`` (the high-water mark of its own
    address space) where ``/proc`` has it. ``ru_maxrss`` is only the fallback: on Linux it
    also counts the parent's resident memory at the fork, carried across ``exec``, so a
    program started by a large one (a benchmark, a supervisor) would report its parent's."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_agent(cfg: AgentConfig) -> int:
    try:
        agent = Agent(cfg)
    except (ConfigError, ValueError) as exc:
        sys.stderr.write(f"vlp agent: error: {exc}\n")
        return EXIT_CONFIG
    try:
        return asyncio.run(agent.run())
    except KeyboardInterrupt:
        return 130
