"""``Idempotency-Key`` on POST: the first response is stored; a repeat of the same request with
the same key (by the same caller) gets the stored response instead of running again.

A repeat while the first is still running gets 409; the same key with a different body, path
or query gets 422. Server errors (5xx) are not stored, so such a request can be retried. Keys
are kept 24 h (``app.services.idempotency``).
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

from anyio import to_thread
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.db.models import IdempotencyKey
from app.services.idempotency import IN_PROGRESS, claim_key, finish_key

HEADER = b"idempotency-key"
MAX_KEY = 200
MAX_BODY = 64 * 1024 * 1024


class IdempotencyMiddleware:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        key = _header(scope, HEADER) if scope["type"] == "http" else None
        if key is None or scope["method"] != "POST":
            await self.app(scope, receive, send)
            return
        if not key or len(key) > MAX_KEY or not key.isprintable():
            await _json(send, 422, f"Idempotency-Key must be 1..{MAX_KEY} printable characters")
            return
        body = await _read_body(receive)
        if body is None:
            await _json(send, 413, f"body exceeds {MAX_BODY} bytes")
            return
        state = scope["app"].state.vlp
        principal = hashlib.sha256((_header(scope, b"authorization") or "-").encode()).hexdigest()
        digest = hashlib.sha256(
            b"\0".join(
                [
                    scope["method"].encode(),
                    scope["path"].encode(),
                    scope.get("query_string", b""),
                    body,
                ]
            )
        ).hexdigest()
        claim = await to_thread.run_sync(
            claim_key, state.session_factory, principal, key, scope, digest
        )
        if isinstance(claim, IdempotencyKey):
            if claim.request_hash != digest:
                await _json(send, 422, "Idempotency-Key was used for a different request")
            elif claim.status_code == IN_PROGRESS:
                await _json(send, 409, "a request with this Idempotency-Key is still running")
            else:
                await _replay(send, claim)
            return
        await self._run_and_store(scope, body, send, state, claim)

    async def _run_and_store(
        self, scope: Scope, body: bytes, send: Send, state: Any, row_id: int
    ) -> None:
        sent = False

        async def replay_receive() -> Message:
            nonlocal sent
            if sent:
                return {"type": "http.disconnect"}
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}

        status = 500
        media_type = "application/json"
        chunks: list[bytes] = []

        async def capture(message: Message) -> None:
            nonlocal status, media_type
            if message["type"] == "http.response.start":
                status = message["status"]
                media_type = (
                    _header({"headers": message.get("headers", [])}, b"content-type") or media_type
                )
            elif message["type"] == "http.response.body":
                chunks.append(message.get("body", b""))
            await send(message)

        try:
            await self.app(scope, replay_receive, capture)
        finally:
            await to_thread.run_sync(
                finish_key, state.session_factory, row_id, status, b"".join(chunks), media_type
            )


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", []):
        if key == name:
            return str(value.decode("latin-1")).strip()
    return None


async def _read_body(receive: Receive) -> bytes | None:
    parts: list[bytes] = []
    size = 0
    while True:
        message = await receive()
        if message["type"] != "http.request":
            return b"".join(parts)
        chunk = message.get("body", b"")
        size += len(chunk)
        if size > MAX_BODY:
            return None
        parts.append(chunk)
        if not message.get("more_body", False):
            return b"".join(parts)


async def _replay(send: Send, row: IdempotencyKey) -> None:
    await send(
        {
            "type": "http.response.start",
            "status": row.status_code,
            "headers": [
                (b"content-type", row.media_type.encode() or b"application/json"),
                (b"content-length", str(len(row.response_body)).encode()),
                (b"idempotent-replayed", b"true"),
            ],
        }
    )
    await send({"type": "http.response.body", "body": row.response_body})


async def _json(send: Send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})
