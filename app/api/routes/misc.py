"""Health and client configuration."""

from __future__ import annotations

from fastapi import APIRouter

from app import __version__
from app.api.deps import StateDep

router = APIRouter(tags=["misc"])


@router.get("/healthz", summary="Liveness (no auth)")
def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/api/v1/config", summary="What the dashboard needs to know (no auth)")
def client_config(state: StateDep) -> dict[str, object]:
    return {"public_dashboard": state.settings.public_dashboard, "version": __version__}
