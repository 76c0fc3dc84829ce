"""Agent configuration: a TOML file with the same keys as the flags (flags win), and the
camera file (``CAM.json``: the API's camera fields)."""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from app.positioning.camera import CameraModel

DECODE_MODES = ("local", "server", "auto")


class ConfigError(ValueError):
    """A configuration the agent cannot run with (the message says which key and why)."""


@dataclass
class AgentConfig:
    """Every setting of ``vlp agent`` (see ``vlp agent --help`` for each one)."""

    server: str = "http://127.0.0.1:8000"
    agent_id: int = 0
    token: str = ""
    camera: str = ""
    source: str = ""
    decode: str = "local"
    output: list[str] = field(default_factory=lambda: ["jsonl"])
    rate: float | None = None
    sensors: str | None = None
    exposure_us: float | None = None
    max_in_flight: int = 2
    offline_buffer: int = 600
    backoff_max_s: float = 2.0
    drain_timeout_s: float = 30.0
    registry_refresh_s: float = 30.0
    cache_dir: str = "~/.cache/vlp-agent"
    frame_timeout_s: float = 5.0
    max_frames: int | None = None
    status: bool = True
    gravity_cam: list[float] | None = None
    jpeg_quality: int = 0  # crops: 0 = PNG (lossless), else JPEG quality
    # partial views accumulated over frames (LampTracker(accumulate=True)): off, for its CPU
    partial_views: bool = False
    # ROS sources (a bag, rosbridge): topics (a bag finds each by type when not named)
    ros_image_topic: str | None = None
    ros_imu_topic: str | None = None
    ros_odom_topic: str | None = None
    ros_pose_topic: str | None = None
    imu_to_camera: list[float] | None = None  # 3 x 3 row-major, v_cam = R @ v_imu
    # survey mode: post samples to this survey instead of observations
    survey: int | None = None
    camera_mount: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])
    # survey mode without a pose source: dead reckoning of v / omega from x, y, yaw_deg[, z]
    survey_start: list[float] | None = None
    survey_batch: int = 50
    survey_buffer: int = 5000
    # Prometheus metrics of the agent (None: off)
    metrics_port: int | None = None
    metrics_host: str = "127.0.0.1"
    # a viewer token for the positions stream: the registry refreshed on lamps_changed (survey
    # mode; local and auto get lamps_changed pushed on their ingest socket)
    stream_token: str | None = None

    @property
    def ros_topics(self) -> dict[str, str | None]:
        return {
            "image": self.ros_image_topic,
            "imu": self.ros_imu_topic,
            "odom": self.ros_odom_topic,
            "pose": self.ros_pose_topic,
        }

    @property
    def http_base(self) -> str:
        return self.server.rstrip("/")

    @property
    def ws_base(self) -> str:
        base = self.http_base
        if base.startswith("https://"):
            return "wss://" + base[len("https://") :]
        if base.startswith("http://"):
            return "ws://" + base[len("http://") :]
        return base

    def validate(self) -> AgentConfig:
        if self.decode not in DECODE_MODES:
            raise ConfigError(f"decode must be one of {', '.join(DECODE_MODES)}: {self.decode!r}")
        if not self.server.startswith(("http://", "https://")):
            raise ConfigError(f"server must be an http:// or https:// URL: {self.server!r}")
        if self.agent_id <= 0:
            raise ConfigError("agent_id is required (the agent's id on the server, >= 1)")
        if not self.token:
            raise ConfigError("token is required (the agent's own token)")
        if not self.camera:
            raise ConfigError("camera is required (CAM.json with the camera's fields)")
        if not self.source:
            raise ConfigError("source is required (a video, a folder or glob, /dev/videoN, ...)")
        if self.rate is not None and self.rate <= 0:
            raise ConfigError("rate must be > 0 Hz")
        if self.max_in_flight < 1:
            raise ConfigError("max_in_flight must be >= 1")
        if self.offline_buffer < 0:
            raise ConfigError("offline_buffer must be >= 0")
        if isinstance(self.output, str):
            self.output = [self.output]
        if self.imu_to_camera is not None and len(self.imu_to_camera) != 9:
            raise ConfigError("imu_to_camera must be 9 numbers (a 3 x 3 rotation, row-major)")
        if self.survey_start is not None and len(self.survey_start) not in (3, 4):
            raise ConfigError("survey_start must be x, y, yaw_deg[, z] (the robot's start pose)")
        if self.survey_start is not None and self.survey is None:
            raise ConfigError("survey_start needs survey (dead reckoning is for survey samples)")
        if len(self.camera_mount) != 4:
            raise ConfigError("camera_mount must be dx, dy, dz, dyaw_deg (the camera on the base)")
        if self.survey is not None and self.survey <= 0:
            raise ConfigError("survey must be a survey id >= 1")
        if not 1 <= self.survey_batch <= 5000:
            raise ConfigError("survey_batch must be 1..5000 samples")
        if self.survey_buffer < self.survey_batch:
            raise ConfigError("survey_buffer must hold at least one batch")
        if self.metrics_port is not None and not 0 <= self.metrics_port <= 65535:
            raise ConfigError("metrics_port must be 0..65535")
        if self.registry_refresh_s <= 0:
            raise ConfigError("registry_refresh_s must be > 0 s")
        return self


_KEYS = {f.name for f in fields(AgentConfig)}


def load_toml(path: Path) -> dict[str, Any]:
    """The keys of an ``agent.toml`` (top level or an ``[agent]`` table; ``-`` or ``_``)."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: {exc}") from exc
    if isinstance(data.get("agent"), dict):
        data = {**{k: v for k, v in data.items() if k != "agent"}, **data["agent"]}
    out: dict[str, Any] = {}
    for key, value in data.items():
        name = key.replace("-", "_")
        if name not in _KEYS:
            raise ConfigError(f"{path}: unknown key {key!r} (known: {', '.join(sorted(_KEYS))})")
        out[name] = value
    return out


def build_config(toml_path: Path | None, overrides: dict[str, Any]) -> AgentConfig:
    """Defaults, then the TOML file, then the flags given (``None`` = not given)."""
    values: dict[str, Any] = load_toml(toml_path) if toml_path is not None else {}
    values.update({k: v for k, v in overrides.items() if v is not None})
    try:
        cfg = AgentConfig(**values)
    except TypeError as exc:
        raise ConfigError(str(exc)) from exc
    return cfg.validate()


def load_camera(path: str | Path) -> CameraModel:
    """``CAM.json``: ``{width, height, fx, fy, cx, cy, dist?, row_time_us?, exposure_us?}``."""
    p = Path(path).expanduser()
    try:
        spec = json.loads(p.read_text(encoding="utf-8"))
        cam = CameraModel(
            width=int(spec["width"]),
            height=int(spec["height"]),
            fx=float(spec["fx"]),
            fy=float(spec["fy"]),
            cx=float(spec["cx"]),
            cy=float(spec["cy"]),
            dist=tuple(float(d) for d in (spec.get("dist") or (0.0,) * 5)),
            row_time_us=None if spec.get("row_time_us") is None else float(spec["row_time_us"]),
            exposure_us=None if spec.get("exposure_us") is None else float(spec["exposure_us"]),
        )
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"camera {p}: {exc!r}") from exc
    if cam.width <= 0 or cam.height <= 0 or cam.fx <= 0 or cam.fy <= 0:
        raise ConfigError(f"camera {p}: width, height, fx and fy must be > 0")
    return cam
