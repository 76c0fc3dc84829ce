"""Audit log of registry changes (admin)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from app.api.deps import AdminDep, SessionDep
from app.schemas.audit import AuditRead
from app.schemas.common import ERROR_RESPONSES, MAX_ID
from app.services.audit import list_audit

router = APIRouter(prefix="/api/v1", tags=["audit"], responses=ERROR_RESPONSES)


@router.get("/audit", response_model=list[AuditRead], summary="Registry changes, newest first")
def get_audit(
    session: SessionDep,
    _: AdminDep,
    target: Annotated[str | None, Query(max_length=64, description="e.g. a lamp uid")] = None,
    action: Annotated[str | None, Query(max_length=32, description="e.g. lamp.update")] = None,
    before_id: Annotated[
        int | None, Query(ge=1, le=MAX_ID, description="page: ids below this")
    ] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> list[AuditRead]:
    rows = list_audit(session, target=target, action=action, before_id=before_id, limit=limit)
    return [AuditRead.model_validate(r) for r in rows]
