"""The one settings object (pydantic-settings, environment prefix ``VLP_``)."""

from __future__ import annotations

import math
from collections import Counter
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

DEV_ADMIN_TOKEN = "dev-admin-token"
REPO_ROOT = Path(__file__).resolve().parents[2]


#: What a production admin token must have: length, and enough distinct characters that it
#: is not a repeated or keyboard-walk string. 32 random bytes in hex or base64 pass easily.
MIN_SECRET_LENGTH = 24
MIN_SECRET_BITS = 96.0


def secret_bits(secret: str) -> float:
    """The secret's length times the empirical entropy of its characters (bits): 0 for
    ``"a" * 24``, ~190 for 48 random hex digits, ~190 for ``secrets.token_urlsafe(32)``."""
    counts = Counter(secret)
    n = len(secret)
    return max(0.0, -n * sum(c / n * math.log2(c / n) for c in counts.values())) if n else 0.0


def weak_secret(secret: str) -> str | None:
    """Why ``secret`` is not fit to be the production admin token, or None."""
    if secret == DEV_ADMIN_TOKEN:
        return "is the well-known development token"
    if len(secret) < MIN_SECRET_LENGTH:
        return f"must be at least {MIN_SECRET_LENGTH} characters"
    if not secret.isascii() or not secret.isprintable() or secret != secret.strip():
        return "must be printable ASCII without leading or trailing spaces (an HTTP header)"
    bits = secret_bits(secret)
    if bits < MIN_SECRET_BITS:
        return (
            f"is too predictable ({bits:.0f} bits of character entropy; "
            f"at least {MIN_SECRET_BITS:.0f} needed)"
        )
    return None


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
    # MQTT bridge (app/mqtt/): off without a URL, e.g. mqtt://user:pass@broker:1883. Poses,
    # statuses and events go out under the topic prefix; agents' observations come in.
    mqtt_url: str | None = Field(default=None, description="MQTT bridge broker (mqtt://...)")
    mqtt_prefix: str = Field(default="vlp", pattern=r"^[A-Za-z0-9_\-]{1,32}$")
    # Messages held for the broker while it is unreachable (beyond: dropped, counted).
    mqtt_queue_size: int = Field(default=10_000, ge=10, le=1_000_000)
    log_format: Literal["json", "text"] = "text"
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    host: str = "127.0.0.1"
    # Addresses whose X-Forwarded-For `vlp serve` believes (comma-separated IPs or networks,
    # "*" for all: only when the server is reachable through the proxy alone).
    forwarded_allow_ips: str = "127.0.0.1"
    port: int = Field(default=8000, ge=1, le=65535)
    # `vlp serve` over TLS with a local CA and a certificate for this machine's LAN names and
    # addresses, kept in tls_dir (app/core/tls.py); the CA is offered for download at /ca.
    https: bool = False
    tls_dir: Path = REPO_ROOT / "var" / "tls"
    # The origin phones and links use (QR codes on the admin page), e.g.
    # "https://hub.example.org" behind a reverse proxy; empty: the page's own origin.
    public_url: str = ""

    @field_validator("public_url")
    @classmethod
    def _origin_only(cls, value: str) -> str:
        from urllib.parse import urlsplit

        value = value.strip().rstrip("/")
        if not value:
            return ""
        parts = urlsplit(value)
        if parts.scheme not in ("http", "https") or not parts.hostname or parts.path:
            raise ValueError("VLP_PUBLIC_URL: an origin such as https://hub.example.org[:port]")
        if parts.query or parts.fragment or parts.username or parts.password:
            raise ValueError("VLP_PUBLIC_URL: an origin only (no query, fragment or user)")
        return value

    web_dir: Path = REPO_ROOT / "web"
    # Live stream: per-client queue bound and heartbeat period (seconds).
    ws_queue_size: int = Field(default=1000, ge=10)
    ws_heartbeat_s: float = Field(default=10.0, gt=0, le=15.0)
    # WebSocket protocol pings: a peer that answers none within the timeout is disconnected.
    ws_ping_interval_s: float = Field(default=20.0, gt=0)
    ws_ping_timeout_s: float = Field(default=20.0, gt=0)
    # permessage-deflate on WebSockets: off by default, since every frame is then compressed
    # again for each socket it goes to (~0.4 ms a frame a subscriber, measured with 10 omlox
    # subscribers), which a fan-out of small JSON messages on a LAN does not pay back.
    ws_compression: bool = False
    # Open WebSockets per replica (0: no cap): per token (the bootstrap admin token is exempt),
    # anonymous live-stream sockets in all and per client address (VLP_PUBLIC_DASHBOARD), and
    # ingest sockets per agent. One over a cap is refused with close code 1013.
    ws_max_per_token: int = Field(default=16, ge=0)
    ws_max_anonymous: int = Field(default=64, ge=0)
    ws_max_anonymous_per_client: int = Field(default=8, ge=0)
    ws_max_ingest_per_agent: int = Field(default=2, ge=0)
    # Open sockets re-validate their token this often through the token cache (and at once
    # whenever tokens change); one whose token no longer resolves is closed with 1008.
    ws_token_recheck_s: float = Field(default=1.0, gt=0, le=60)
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
    # A fix is acknowledged once its pose-history row is committed (group commit): at most
    # this many rows wait for the database (past that, fixes are refused with a 503 instead
    # of queueing without bound), and a fix waits at most this long for its commit (then 503).
    history_max_pending: int = Field(default=20_000, ge=1)
    history_commit_timeout_s: float = Field(default=10.0, gt=0)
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
    # Deadlines of `vlp serve`'s HTTP connections (app.core.httpguard): request line and
    # headers, the longest pause inside a body, and a whole body (seconds; 408 when missed).
    http_header_timeout_s: float = Field(default=10.0, gt=0, le=600)
    http_body_idle_timeout_s: float = Field(default=10.0, gt=0, le=600)
    http_body_timeout_s: float = Field(default=120.0, gt=0, le=3600)
    # Largest JSON body, bytes (upload routes have their own limits below).
    max_body_bytes: int = Field(default=4 * 1024 * 1024, ge=1024)
    # An Idempotency-Key's "in progress" claim is a lease of this many seconds, renewed by the
    # replica running the request every third of it; a claim not renewed for that long (its
    # replica crashed) is taken over by the next retry, which runs the request (409 before).
    idempotency_lease_s: float = Field(default=60.0, ge=1, le=3600)
    # Request budgets (the `limits` syntax, e.g. "100/second"): per bearer token, and per
    # client address without one. A few observations per second per agent is normal.
    rate_limit_per_token: str = "200/second"
    rate_limit_anonymous: str = "50/second"
    # Database look-ups of tokens the server has not seen valid (each a query), per client
    # address; unset: they share the address's anonymous budget. Lower, it bounds the queries
    # a flood of made-up tokens can cause, but also how fast new tokens from one address (many
    # agents behind one proxy address after a restart) are admitted.
    rate_limit_token_lookups: str | None = None
    # Frame uploads: bytes per request, pixels per image, images per request, seconds per frame.
    frames_max_bytes: int = Field(default=40 * 1024 * 1024, ge=1024)
    frame_max_pixels: int = Field(default=40_000_000, ge=1000)
    frames_max_images: int = Field(default=32, ge=1, le=256)
    frame_decode_timeout_s: float = Field(default=5.0, gt=0)
    # A whole frame's lamps followed into the agent's next frame (decoded again every 10
    # frames), unless more than this many seconds lie between them.
    frame_tracking: bool = True
    frame_track_gap_s: float = Field(default=1.0, gt=0, le=60)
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
        if self.env != "development" and (problem := weak_secret(self.admin_token)):
            raise ValueError(
                f"VLP_ADMIN_TOKEN {problem} (VLP_ENV=production); make one with "
                "`openssl rand -hex 24` or `python -c 'import secrets; "
                "print(secrets.token_urlsafe(32))'`"
            )
        return self

    @property
    def uses_dev_admin_token(self) -> bool:
        return self.admin_token == DEV_ADMIN_TOKEN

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
