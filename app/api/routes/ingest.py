"""High-rate ingest: an agent streams observations over one WebSocket instead of one HTTP
request per fix. Same payloads as ``POST /api/v1/agents/{id}/observations``."""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import Any

import orjson
from fastapi import APIRouter, WebSocket, WebSocketDisconnect, status
from pydantic import Field, ValidationError

from app.api.auth import UNRESOLVED, bearer_token, scope_principal
from app.api.deps import resolve_token_async
from app.core.metrics import OBSERVATIONS
from app.schemas.observation import ObservationIn, ObservationOut
from app.services.errors import ServiceError
from app.state import AppState

router = APIRouter(tags=["ingest"])
MAX_MESSAGE_BYTES = 256 * 1024


@router.websocket("/ws/v1/agents/{agent_id}")
async def agent_ingest(websocket: WebSocket, agent_id: int) -> None:
    """Each text message is one observation (JSON; an optional ``"id"`` is echoed back).
    Replies, in order: ``{"type": "ack", "id", "seq", "result": ObservationOut}``,
    ``{"type": "error", "id", "status": 4xx, "detail"}``, or, when the server is behind,
    ``{"type": "skipped", "id", "reason": "superseded", "waited_ms"}`` for a message that
    waited ``VLP_INGEST_STALE_MS`` behind a newer one from the same agent (not solved).
    Between replies the server may push ``{"type": "lamps_changed", "seq"}`` (no ``id``, not
    an answer to any message): the lamp registry changed, fetch it again."""
    state: AppState = websocket.app.state.vlp
    token = bearer_token(websocket.scope)
    principal = scope_principal(websocket.scope)
    if principal is UNRESOLVED:  # no AuthMiddleware in front: resolve the token here
        principal = await resolve_token_async(state, token) if token else None
    if principal is None or principal.role != "agent" or principal.agent_id != agent_id:
        await websocket.close(
            code=status.WS_1008_POLICY_VIOLATION,
            reason="this agent's own token is required (?token=...)",
        )
        return
    client = websocket.client.host if websocket.client else "-"
    guarded = state.guard.admit("ingest", principal, token, client)
    if isinstance(guarded, str):
        # Accepted only to say why (a close before the accept reaches the client as HTTP 403).
        await websocket.accept()
        await websocket.close(code=status.WS_1013_TRY_AGAIN_LATER, reason=guarded)
        return
    inbox: asyncio.Queue[tuple[float, str] | None] = asyncio.Queue(state.settings.ingest_backlog)
    # A revocation or a notice wakes the loop below (or, with the inbox full, it sees the flag
    # or the notice next turn).
    guarded.on_revoke = lambda: _wake(inbox)
    guarded.on_notice = lambda: _wake(inbox, _NOTICE)
    try:
        await websocket.accept()
        reader = asyncio.create_task(_read_ahead(websocket, inbox), name=f"ingest-{agent_id}")
        stale_s = state.settings.ingest_stale_ms / 1000.0
        try:
            while True:
                batch = await _take_waiting(inbox)
                if guarded.revoked.is_set():  # nothing more is solved on a revoked token
                    close = websocket.close(status.WS_1008_POLICY_VIOLATION, guarded.reason)
                    with contextlib.suppress(Exception):  # bounded: the peer may read nothing
                        await asyncio.wait_for(close, 1.0)
                    return
                for notice in guarded.take_notices():  # lamps_changed: not a reply
                    await websocket.send_text(notice)
                items = [item for item in batch if item is not None and item is not _NOTICE]
                if items:
                    skip = _superseded(items, stale_s)
                    for reply in await _answer(state, agent_id, items, skip):
                        await websocket.send_text(reply)
                if batch[-1] is None:
                    return
        except (WebSocketDisconnect, RuntimeError):
            return  # the client went away while we answered
        finally:
            reader.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await reader
    finally:
        state.guard.release(guarded)


#: Put in an inbox (by identity) to wake its loop for a notice; never a message.
_NOTICE: tuple[float, str] = (-1.0, "")


def _wake(
    inbox: asyncio.Queue[tuple[float, str] | None], marker: tuple[float, str] | None = None
) -> None:
    """Wake the loop: ``None`` ends it (a revocation), ``_NOTICE`` has it send the notices."""
    with contextlib.suppress(asyncio.QueueFull):
        inbox.put_nowait(marker)


async def _read_ahead(websocket: WebSocket, inbox: asyncio.Queue[tuple[float, str] | None]) -> None:
    """Move messages from the socket into ``inbox`` as they arrive, stamped, so that the
    handler can see how long each has waited; None marks the end of the connection."""
    try:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                break
            text = message.get("text")
            if text is None:  # a binary frame: JSON in it is accepted, anything else is a 422
                text = (message.get("bytes") or b"").decode("utf-8", "replace")
            await inbox.put((time.monotonic(), text))
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        await inbox.put(None)


async def _take_waiting(
    inbox: asyncio.Queue[tuple[float, str] | None],
) -> list[tuple[float, str] | None]:
    """The next message and every one already waiting behind it (in arrival order)."""
    batch = [await inbox.get()]
    while batch[-1] is not None and not inbox.empty():
        batch.append(inbox.get_nowait())
    return batch


def _superseded(items: list[tuple[float, str]], stale_s: float) -> set[int]:
    """Indices of ``items`` to skip: every message with a newer one behind it that has already
    waited ``stale_s`` or more (the server is behind; the newest fix is what counts). A burst
    that arrives at once (say, after a radio gap) is still solved in full."""
    now = time.monotonic()
    return {i for i, (arrived, _) in enumerate(items[:-1]) if now - arrived >= stale_s}


class IngestMessage(ObservationIn):
    """One ingest message: an observation plus an optional ``id`` echoed in its reply."""

    id: int | str | None = Field(default=None, description="echoed in the reply")


async def _answer(
    state: AppState, agent_id: int, items: list[tuple[float, str]], skip: set[int]
) -> list[str]:
    """The replies to ``items`` in order: the valid observations among them are solved
    together with those of every other socket (``state.observations``)."""
    replies: list[str | None] = [None] * len(items)
    valid: list[tuple[int, IngestMessage]] = []
    for i, (arrived, text) in enumerate(items):
        if i in skip:
            replies[i] = _skipped(text, time.monotonic() - arrived)
        elif len(text) > MAX_MESSAGE_BYTES:
            replies[i] = _error(None, 413, f"message larger than {MAX_MESSAGE_BYTES} bytes")
        else:
            try:
                # One pass from text to model (pydantic's JSON parser) on every fix's path.
                valid.append((i, IngestMessage.model_validate_json(text)))
            except ValidationError:
                replies[i] = _invalid(text)
    outcomes = await state.observations.submit_many([(agent_id, msg) for _, msg in valid])
    for (i, msg), outcome in zip(valid, outcomes, strict=True):
        replies[i] = _reply(msg, outcome)
    return [r for r in replies if r is not None]


def _reply(msg: IngestMessage, outcome: ObservationOut | ServiceError) -> str:
    if isinstance(outcome, ServiceError):
        return _error(msg.id, outcome.status_code, outcome.detail())
    # The result is serialised by pydantic straight to JSON and spliced in: no dict round trip.
    head = orjson.dumps({"type": "ack", "id": msg.id, "seq": outcome.seq}).decode()
    return f'{head[:-1]},"result":{outcome.model_dump_json()}}}'


def _invalid(text: str) -> str:
    """The 422 reply to a message that is not a valid observation, saying why."""
    try:
        payload = orjson.loads(text)
    except orjson.JSONDecodeError as exc:
        return _error(None, 422, f"invalid JSON: {exc.msg}")
    if not isinstance(payload, dict):
        return _error(None, 422, "each message must be a JSON object")
    msg_id = payload.get("id")
    try:
        IngestMessage.model_validate(payload)
    except ValidationError as exc:
        errors = [{"loc": e["loc"], "msg": e["msg"]} for e in exc.errors()]
        return _error(msg_id if isinstance(msg_id, int | str) else None, 422, errors)
    return _error(msg_id, 422, "invalid observation")  # unreachable: JSON and dict agree


def _skipped(text: str, waited_s: float) -> str:
    """Reply to a superseded message: its id (when it has one), never solved."""
    state_id = None
    with contextlib.suppress(orjson.JSONDecodeError, AttributeError):
        payload = orjson.loads(text)
        state_id = payload.get("id") if isinstance(payload, dict) else None
    OBSERVATIONS.labels("skipped", "superseded").inc()
    return orjson.dumps(
        {
            "type": "skipped",
            "id": state_id,
            "reason": "superseded",
            "waited_ms": round(waited_s * 1000.0, 1),
        }
    ).decode()


def _error(msg_id: Any, code: int, detail: Any) -> str:
    return orjson.dumps(
        {"type": "error", "id": msg_id, "status": code, "detail": detail},
        option=orjson.OPT_NON_STR_KEYS,
    ).decode()
