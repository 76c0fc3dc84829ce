"""Stored responses of idempotent POSTs (see ``app.api.idempotency``)."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from typing import Any

from sqlalchemy import delete, select
from sqlalchemy.exc import IntegrityError
from starlette.types import Scope

from app.db.models import IdempotencyKey

RETENTION_S = 24 * 3600
IN_PROGRESS = 0


def claim_key(
    factory: Any, principal: str, key: str, scope: Scope, digest: str
) -> IdempotencyKey | int:
    """Insert an in-progress row (returns its id) or return the row already there."""
    with factory() as session:
        row = IdempotencyKey(
            principal=principal,
            key=key,
            method=scope["method"],
            path=scope["path"][:500],
            request_hash=digest,
            status_code=IN_PROGRESS,
            response_body=b"",
            media_type="",
        )
        session.add(row)
        try:
            session.commit()
            return int(row.id)
        except IntegrityError:
            session.rollback()
        existing = session.scalar(
            select(IdempotencyKey).where(
                IdempotencyKey.principal == principal, IdempotencyKey.key == key
            )
        )
        if existing is None:  # deleted in between (a 5xx): run it
            return claim_key(factory, principal, key, scope, digest)
        session.expunge(existing)
        return existing


def finish_key(factory: Any, row_id: int, status: int, body: bytes, media_type: str) -> None:
    with factory() as session:
        row = session.get(IdempotencyKey, row_id)
        if row is None:
            return
        if status >= 500:
            session.delete(row)  # not stored: the client may retry
        else:
            row.status_code, row.response_body, row.media_type = status, body, media_type
        session.commit()


def purge_idempotency_keys(factory: Any) -> int:
    cutoff = datetime.now(UTC) - timedelta(seconds=RETENTION_S)
    with factory() as session:
        result = session.execute(delete(IdempotencyKey).where(IdempotencyKey.created_at < cutoff))
        session.commit()
        return int(result.rowcount or 0)  # type: ignore[attr-defined]
