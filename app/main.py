"""The FastAPI application factory."""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles

from app import __version__
from app.api.auth import AuthMiddleware
from app.api.bodylimit import BodyLimitMiddleware
from app.api.idempotency import IdempotencyMiddleware
from app.api.ratelimit import RateLimiter, RateLimitMiddleware
from app.api.routes import (
    agents,
    audit,
    ca,
    coop,
    docs,
    eventcam,
    floors,
    frames,
    ingest,
    lamps,
    misc,
    stream,
    surveys,
    tokens,
)
from app.api.security_headers import SecurityHeadersMiddleware
from app.core.config import Settings, get_settings
from app.core.http_metrics import instrument
from app.core.logging import RequestIdMiddleware
from app.core.metrics import SOLVE_BATCH, bind_live_source
from app.db.session import make_engine, make_session_factory
from app.live.bus import LocalBus, RedisBus
from app.live.guard import SocketCaps, SocketGuard
from app.live.hub import StreamHub
from app.mqtt.bridge import MqttBridge
from app.omlox import routes as omlox_routes
from app.omlox import ws as omlox_ws
from app.omlox.live import OmloxLive
from app.pipeline import observations
from app.pipeline.publish import load_latest_poses
from app.schemas.observation import ObservationIn
from app.services.auth import TokenVerifier
from app.services.batcher import MicroBatcher
from app.services.coop.coordinator import Coordinator
from app.services.errors import ServiceError
from app.services.history import HistoryWriter
from app.services.tracking import TrackBook
from app.state import AppState, RegistryCache


def _json_safe(value: Any) -> Any:
    """Validation errors echo the input; NaN and infinities must not break the response."""
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    if isinstance(value, str) and not value.isascii():
        # A lone surrogate cannot be encoded; show it escaped rather than fail with a 500.
        return value.encode("utf-8", "backslashreplace").decode("utf-8")
    if isinstance(value, dict):
        return {_json_safe(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


log = logging.getLogger(__name__)


def compose(settings: Settings) -> AppState:
    """The composition root: a replica's state, with its bus and socket guard bound to it, the
    micro-batcher bound to the pipeline and the coordinator given what it reads. Nothing runs
    yet (the lifespan starts the bus, the history writer and the coordinator)."""
    engine = make_engine(settings.sqlalchemy_url)
    factory = make_session_factory(engine)
    state = AppState(
        settings=settings,
        engine=engine,
        session_factory=factory,
        verifier=TokenVerifier(settings.admin_token, settings.token_cache_s),
        hub=StreamHub(settings.ws_queue_size),
        registry=RegistryCache(factory),
        history=HistoryWriter(
            factory,
            max_pending=settings.history_max_pending,
            commit_timeout_s=settings.history_commit_timeout_s,
            retention_days=settings.history_retention_days,
        ),
        tracks=TrackBook(
            settings.degraded_after_s, settings.lost_after_s, settings.offline_after_s
        ),
    )
    if settings.redis_url:
        state.bus = RedisBus(
            settings.redis_url,
            state.apply_message,
            prefix=settings.redis_prefix,
            set_seq=state.start_at_seq,
        )
    else:
        state.bus = LocalBus(state.apply_message, lambda: state.hub.seq)
    state.guard = SocketGuard(
        state.resolve_tokens,
        SocketCaps(
            per_token=settings.ws_max_per_token,
            anonymous=settings.ws_max_anonymous,
            anonymous_per_client=settings.ws_max_anonymous_per_client,
            ingest_per_agent=settings.ws_max_ingest_per_agent,
        ),
        period_s=settings.ws_token_recheck_s,
    )

    async def solve(items: list[tuple[int, ObservationIn]]) -> Any:
        # Looked up at each batch, so that a test may stand in for the pipeline.
        return await observations.process_observations(state, items)

    state.observations = MicroBatcher(
        solve,
        max_items=settings.solve_batch_max,
        on_batch=SOLVE_BATCH.observe,
        linger_s=settings.solve_batch_linger_ms / 1e3,
    )
    state.coordinator = Coordinator(
        settings, state.session_factory, state.bus, state.tracks, state.latest
    )
    return state


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if settings.uses_dev_admin_token:
            log.warning(
                "the admin token is the well-known development token %r: anyone who can reach "
                "this server is an admin. Set VLP_ADMIN_TOKEN to a secret before exposing it.",
                settings.admin_token,
            )
        state = compose(settings)
        state.loop = asyncio.get_running_loop()
        load_latest_poses(state)
        await state.bus.start()
        state.history.start()
        state.coordinator.start()
        omlox = OmloxLive(state.hub, state)
        omlox.start()
        app.state.omlox = omlox
        bridge = MqttBridge(state, settings) if settings.mqtt_url else None
        if bridge is not None:
            await bridge.start()
        app.state.mqtt = bridge
        app.state.vlp = state
        bind_live_source(
            lambda: (state.hub.client_count, state.hub.queue_depths(), state.hub.dropped_clients)
        )
        try:
            yield
        finally:
            if bridge is not None:
                await bridge.stop()
            await omlox.stop()
            await state.coordinator.stop()
            await state.observations.stop()
            await state.history.stop()
            await state.bus.stop()
            state.engine.dispose()

    app = FastAPI(
        title="VLP Hub",
        version=__version__,
        summary="Indoor positioning from LED lamps: registry, poses, live map",
        lifespan=lifespan,
        docs_url=None,  # served from vendored files by app.api.routes.docs
        redoc_url=None,
    )

    @app.exception_handler(RequestValidationError)
    async def validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse({"detail": jsonable_encoder(_json_safe(exc.errors()))}, status_code=422)

    @app.exception_handler(ServiceError)
    async def service_error(_: Request, exc: ServiceError) -> JSONResponse:
        return JSONResponse({"detail": exc.detail()}, status_code=exc.status_code)

    app.include_router(agents.observation_router)  # first: the routes every fix takes
    app.include_router(omlox_routes.locations_router)
    for module in (
        misc,
        lamps,
        floors,
        agents,
        tokens,
        audit,
        stream,
        ingest,
        eventcam,
        frames,
        surveys,
        coop,
        docs,
        ca,
        omlox_routes,
        omlox_ws,
    ):
        app.include_router(module.router)
    instrument(app, ["/metrics", "/healthz"])
    # Outermost last. Request ids; authentication before anything reads a body (the principal
    # goes in the scope, see app.api.auth); budgets of the validated identity; body limit;
    # idempotency keys (authenticated callers only, bodies up to the route's limit).
    limiter = RateLimiter(
        settings.rate_limit_per_token,
        settings.rate_limit_anonymous,
        lookups=settings.rate_limit_token_lookups or None,
        redis_url=settings.redis_url or None,
        prefix=settings.redis_prefix,
    )
    app.add_middleware(IdempotencyMiddleware)
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    app.add_middleware(RateLimitMiddleware, limiter=limiter)
    app.add_middleware(AuthMiddleware, limiter=limiter)
    app.add_middleware(RequestIdMiddleware)
    app.add_middleware(SecurityHeadersMiddleware)  # outermost: every response gets them
    if settings.web_dir.is_dir():
        app.mount("/", StaticFiles(directory=settings.web_dir, html=True), name="web")
    return app
