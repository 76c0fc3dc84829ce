"""Per-token rate limits (the ``limits`` library): 429 with ``Retry-After`` when exceeded.

Each bearer token (hashed) or, without one, each client address has a fixed-window budget per
second, counted in each replica's memory: the reverse proxy sends an agent's requests to one
replica, and a shared counter would cost a Redis round trip on every request.
"""

from __future__ import annotations

import hashlib
import json
import math
import time

from limits import RateLimitItem, parse
from limits.aio.strategies import FixedWindowRateLimiter
from limits.storage import storage_from_string
from starlette.types import ASGIApp, Receive, Scope, Send

EXEMPT = ("/healthz", "/readyz", "/metrics")


class RateLimitMiddleware:
    def __init__(
        self,
        app: ASGIApp,
        *,
        per_token: str,
        anonymous: str,
    ) -> None:
        self.app = app
        self.per_token: RateLimitItem = parse(per_token)
        self.anonymous: RateLimitItem = parse(anonymous)
        storage = storage_from_string("async+memory://")
        self.limiter = FixedWindowRateLimiter(storage)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if (
            scope["type"] not in ("http", "websocket")
            or scope["path"] in EXEMPT
            or not scope["path"].startswith(("/api/", "/ws/"))
        ):
            await self.app(scope, receive, send)
            return
        identity, item = self._identity(scope)
        try:
            allowed = await self.limiter.hit(item, identity)
        except Exception:  # the limiter's store is down: serve rather than refuse everyone
            allowed = True
        if allowed:
            await self.app(scope, receive, send)
            return
        reset, _ = await self.limiter.get_window_stats(item, identity)
        retry = max(1, math.ceil(reset - time.time()))
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1013, "reason": "rate limited"})
            return
        body = json.dumps({"detail": f"rate limit of {item} exceeded; retry in {retry} s"}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 429,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"retry-after", str(retry).encode()),
                    (b"content-length", str(len(body)).encode()),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})

    def _identity(self, scope: Scope) -> tuple[str, RateLimitItem]:
        token = None
        for key, value in scope.get("headers", []):
            if key == b"authorization":
                token = value
                break
        if token is None and scope.get("query_string"):
            for part in scope["query_string"].split(b"&"):
                if part.startswith(b"token="):
                    token = part[6:]
        if token:
            return "t:" + hashlib.sha256(token).hexdigest()[:32], self.per_token
        client = scope.get("client") or ("-", 0)
        return f"ip:{client[0]}", self.anonymous
