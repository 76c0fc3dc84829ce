"""High-rate ingest: an agent streams observations over one WebSocket instead of one HTTP
request per fix. Same payloads as ``POST /api/v1/agents/{id}/observations``."""

from __future__ import annotations

from typing import Any

import orjson
from fastapi import APIRouter, WebSocket, WebSocketDisconnect, status
from pydantic import ValidationError

from app.api.deps import resolve_token_async
from app.flows import process_observation
from app.schemas.observation import ObservationIn
from app.services.errors import ServiceError
from app.state import AppState

router = APIRouter(tags=["ingest"])
MAX_MESSAGE_BYTES = 256 * 1024


@router.websocket("/ws/v1/agents/{agent_id}")
async def agent_ingest(websocket: WebSocket, agent_id: int) -> None:
    """Each text message is one observation (JSON; an optional ``"id"`` is echoed back).
    Replies, in order: ``{"type": "ack", "id", "seq", "result": ObservationOut}`` or
    ``{"type": "error", "id", "status": 4xx, "detail"}``."""
    state: AppState = websocket.app.state.vlp
    token = websocket.query_params.get("token", "")
    principal = await resolve_token_async(state, token) if token else None
    if principal is None or principal.role != "agent" or principal.agent_id != agent_id:
        await websocket.close(
            code=status.WS_1008_POLICY_VIOLATION,
            reason="this agent's own token is required (?token=...)",
        )
        return
    await websocket.accept()
    try:
        while True:
            text = await websocket.receive_text()
            await websocket.send_text(await _handle(state, agent_id, text))
    except WebSocketDisconnect:
        return


async def _handle(state: AppState, agent_id: int, text: str) -> str:
    if len(text) > MAX_MESSAGE_BYTES:
        return _error(None, 413, f"message larger than {MAX_MESSAGE_BYTES} bytes")
    try:
        payload = orjson.loads(text)
    except orjson.JSONDecodeError as exc:
        return _error(None, 422, f"invalid JSON: {exc.msg}")
    if not isinstance(payload, dict):
        return _error(None, 422, "each message must be a JSON object")
    msg_id = payload.pop("id", None)
    try:
        obs = ObservationIn.model_validate(payload)
    except ValidationError as exc:
        errors = [{"loc": e["loc"], "msg": e["msg"]} for e in exc.errors()]
        return _error(msg_id, 422, errors)
    try:
        result = await process_observation(state, agent_id, obs)
    except ServiceError as exc:
        return _error(msg_id, exc.status_code, exc.detail())
    # The result is serialised by pydantic straight to JSON and spliced in: no dict round trip.
    head = orjson.dumps({"type": "ack", "id": msg_id, "seq": result.seq}).decode()
    return f'{head[:-1]},"result":{result.model_dump_json()}}}'


def _error(msg_id: Any, code: int, detail: Any) -> str:
    return orjson.dumps(
        {"type": "error", "id": msg_id, "status": code, "detail": detail},
        option=orjson.OPT_NON_STR_KEYS,
    ).decode()
