"""The one settings object (pydantic-settings, environment prefix ``VLP_``)."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

DEV_ADMIN_TOKEN = "dev-admin-token"
REPO_ROOT = Path(__file__).resolve().parents[2]


def default_database_url() -> str:
    return f"sqlite:///{REPO_ROOT / 'var' / 'vlp.db'}"


class Settings(BaseSettings):
    """Typed configuration; every field reads ``VLP_<NAME>`` from the environment."""

    model_config = SettingsConfigDict(env_prefix="VLP_", env_file=".env", extra="ignore")

    @field_validator("gc_threshold", mode="before")
    @classmethod
    def _gc_threshold(cls, value: Any) -> Any:
        if isinstance(value, str):
            parts = [p.strip() for p in value.split(",") if p.strip()]
            if not parts:
                return None
            if len(parts) != 3 or not all(p.isdigit() and int(p) > 0 for p in parts):
                raise ValueError("VLP_GC_THRESHOLD: three positive integers (a,b,c), or empty")
            return tuple(int(p) for p in parts)
        return value

    env: Literal["development", "production"] = "development"
    database_url: str = Field(default_factory=default_database_url)
    admin_token: str = DEV_ADMIN_TOKEN
    public_dashboard: bool = False
    redis_url: str | None = Field(default=None, description="Fan-out across replicas")
    redis_prefix: str = Field(default="vlp", pattern=r"^[A-Za-z0-9_.:-]{1,64}$")
    log_format: Literal["json", "text"] = "text"
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=1, le=65535)
    web_dir: Path = REPO_ROOT / "web"
    # Live stream: per-client queue bound and heartbeat period (seconds).
    ws_queue_size: int = Field(default=1000, ge=10)
    ws_heartbeat_s: float = Field(default=10.0, gt=0, le=15.0)
    # WebSocket protocol pings: a peer that answers none within the timeout is disconnected.
    ws_ping_interval_s: float = Field(default=20.0, gt=0)
    ws_ping_timeout_s: float = Field(default=20.0, gt=0)
    # WebSocket ingest under overload: a message that has waited this long behind a newer one
    # from the same agent is answered "skipped" instead of solved (the newest fix wins), and
    # at most ingest_backlog messages per socket are read ahead (then TCP backpressure).
    ingest_stale_ms: float = Field(default=200.0, gt=0)
    ingest_backlog: int = Field(default=64, ge=1, le=10_000)
    # Observations that arrive together (every socket and request of a replica) are solved as
    # one batch of at most this many: a batched solve costs a fraction of one-by-one solves.
    solve_batch_max: int = Field(default=256, ge=1, le=4096)
    # A batch of observations that arrived while the previous batch ran waits up to this long
    # for 16 (small batches cost several times more per fix; 0: never wait). A lone caller
    # that waits for each answer, and an idle replica, never wait.
    solve_batch_linger_ms: float = Field(default=5.0, ge=0, le=100)
    # Cyclic garbage collector thresholds of `vlp serve` (see app.core.runtime.tune_gc), as
    # "gen0,gen1,gen2"; "" keeps Python's defaults.
    gc_threshold: Annotated[tuple[int, int, int] | None, NoDecode] = (10_000, 20, 20)
    # Pose history is written in batches by a background writer.
    history_flush_s: float = Field(default=0.5, gt=0)
    # Pixel noise assumed by the solvers when estimating accuracy.
    pixel_sigma: float = Field(default=1.0, gt=0)
    # Default camera height (m) per agent kind for single-lamp fixes when the agent has none.
    phone_height_m: float = 1.3
    # Token look-ups are cached this long; revocations and rotations also clear every
    # replica's cache at once through the bus, so this only bounds a missed broadcast.
    token_cache_s: float = Field(default=30.0, ge=0)
    # Track statuses by seconds since the last accepted fix; offline: nothing heard at all.
    degraded_after_s: float = Field(default=1.0, gt=0)
    lost_after_s: float = Field(default=5.0, gt=0)
    offline_after_s: float = Field(default=30.0, gt=0)
    # Robot-person safety distance (m) and the larger distance at which an alert clears.
    safety_distance_m: float = Field(default=1.5, gt=0)
    clear_distance_m: float = Field(default=2.0, gt=0)
    coop_period_s: float = Field(default=0.2, gt=0, le=10)
    # Pose history older than this is deleted (0: keep forever).
    history_retention_days: float = Field(default=30.0, ge=0)
    # Largest JSON body, bytes (upload routes have their own limits below).
    max_body_bytes: int = Field(default=4 * 1024 * 1024, ge=1024)
    # Request budgets (the `limits` syntax, e.g. "100/second"): per bearer token, and per
    # client address without one. A few observations per second per agent is normal.
    rate_limit_per_token: str = "200/second"
    rate_limit_anonymous: str = "50/second"
    # Frame uploads: bytes per request, pixels per image, images per request, seconds per frame.
    frames_max_bytes: int = Field(default=40 * 1024 * 1024, ge=1024)
    frame_max_pixels: int = Field(default=40_000_000, ge=1000)
    frames_max_images: int = Field(default=32, ge=1, le=256)
    frame_decode_timeout_s: float = Field(default=5.0, gt=0)
    # Event-camera uploads: bytes per request and events per batch.
    events_max_bytes: int = Field(default=64 * 1024 * 1024, ge=1024)
    events_max_count: int = Field(default=5_000_000, ge=1000)

    @model_validator(mode="after")
    def _clear_beyond_safety(self) -> Settings:
        if self.clear_distance_m <= self.safety_distance_m:
            raise ValueError("VLP_CLEAR_DISTANCE_M must exceed VLP_SAFETY_DISTANCE_M")
        return self

    @model_validator(mode="after")
    def _refuse_default_secrets(self) -> Settings:
        if self.env != "development" and (
            self.admin_token == DEV_ADMIN_TOKEN or len(self.admin_token) < 24
        ):
            raise ValueError(
                "VLP_ADMIN_TOKEN must be set to a secret of at least 24 characters outside "
                "development (VLP_ENV=production)"
            )
        return self

    @property
    def sqlalchemy_url(self) -> str:
        """Database URL with a driver: plain ``postgresql://`` means psycopg 3."""
        url = self.database_url
        if url.startswith("postgresql://") or url.startswith("postgres://"):
            url = "postgresql+psycopg://" + url.split("://", 1)[1]
        return url


@lru_cache
def get_settings() -> Settings:
    return Settings()
