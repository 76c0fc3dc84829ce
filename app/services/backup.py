"""`vlp backup` / `vlp restore`: the registry and configuration as one JSON document.

Included: lamps, floors (with plan images), agents with their token hashes (so agents keep
working after a restore; the file is as sensitive as the database), zones and the audit log.
Pose history, events and surveys are operational data and are not included. A restore runs in
one transaction: all of it or nothing.
"""

from __future__ import annotations

import base64
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session, undefer

from app import __version__
from app.db.models import Agent, ApiToken, AuditEntry, Floor, Lamp, Site, Zone
from app.services.errors import Conflict, Invalid
from app.services.lamps import CSV_COLUMNS, audit, ensure_floor, import_lamps, lamp_record

FORMAT = "vlp-hub-backup"
FORMAT_VERSION = 1


def _iso(value: datetime | None) -> str | None:
    return value.isoformat() if value is not None else None


def _dt(value: str | None) -> datetime | None:
    return datetime.fromisoformat(value) if value else None


def make_backup(session: Session) -> dict[str, Any]:
    floors = []
    for floor in session.scalars(
        select(Floor).options(undefer(Floor.plan_image)).order_by(Floor.name)
    ):
        floors.append(
            {
                "name": floor.name,
                "plan_transform": floor.plan_transform,
                "plan_media_type": floor.plan_media_type,
                "plan_image": base64.b64encode(floor.plan_image).decode()
                if floor.plan_image
                else None,
            }
        )
    agents = []
    for agent in session.scalars(select(Agent).order_by(Agent.id)):
        agents.append(
            {
                "id": agent.id,
                "name": agent.name,
                "kind": agent.kind,
                "camera": agent.camera,
                "height_m": agent.height_m,
                "floor": agent.floor,
                "created_at": _iso(agent.created_at),
            }
        )
    tokens = [
        {
            "id": t.id,
            "role": t.role,
            "agent_id": t.agent_id,
            "token_hash": t.token_hash,
            "prefix": t.prefix,
            "created_at": _iso(t.created_at),
            "revoked_at": _iso(t.revoked_at),
            "expires_at": _iso(t.expires_at),
        }
        for t in session.scalars(select(ApiToken).order_by(ApiToken.id))
    ]
    zones = [
        {
            "name": z.name,
            "floor": z.floor,
            "polygon": z.polygon,
            "safety_distance_m": z.safety_distance_m,
        }
        for z in session.scalars(select(Zone).order_by(Zone.id))
    ]
    audit_log = [
        {
            "ts": _iso(a.ts),
            "actor": a.actor,
            "action": a.action,
            "target": a.target,
            "before": a.before,
            "after": a.after,
        }
        for a in session.scalars(select(AuditEntry).order_by(AuditEntry.id))
    ]
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "app_version": __version__,
        "created_at": datetime.now(UTC).isoformat(),
        "lamps": [lamp_record(lp) for lp in session.scalars(select(Lamp).order_by(Lamp.uid))],
        "floors": floors,
        "agents": agents,
        "tokens": tokens,
        "zones": zones,
        "audit": audit_log,
    }


def restore_backup(
    session: Session, data: dict[str, Any], *, replace: bool, actor: str
) -> dict[str, int]:
    if data.get("format") != FORMAT or data.get("format_version") != FORMAT_VERSION:
        raise Invalid(f"not a {FORMAT} v{FORMAT_VERSION} file")
    has_data = (session.scalar(select(func.count(Lamp.id))) or 0) + (
        session.scalar(select(func.count(Agent.id))) or 0
    )
    if has_data and not replace:
        raise Conflict(
            "the database already holds lamps or agents: use --replace to overwrite them"
        )
    try:
        if replace:
            for table in (Zone, ApiToken, Agent):
                session.execute(delete(table))
        for floor in data.get("floors", []):
            ensure_floor(session, floor["name"])
            row = session.scalar(select(Floor).where(Floor.name == floor["name"]))
            assert row is not None
            row.plan_transform = floor.get("plan_transform")
            row.plan_media_type = floor.get("plan_media_type")
            image = floor.get("plan_image")
            row.plan_image = base64.b64decode(image) if image else None
        lamps = [
            {k: lamp.get(k) for k in CSV_COLUMNS if lamp.get(k) is not None}
            for lamp in data.get("lamps", [])
        ]
        result = import_lamps(session, lamps, replace=True, actor=actor, commit=False)
        for agent in data.get("agents", []):
            session.add(
                Agent(
                    id=agent["id"],
                    name=agent["name"],
                    kind=agent["kind"],
                    camera=agent["camera"],
                    height_m=agent.get("height_m"),
                    floor=agent.get("floor"),
                    created_at=_dt(agent["created_at"]),
                )
            )
        session.flush()
        for tok in data.get("tokens", []):
            session.add(
                ApiToken(
                    id=tok["id"],
                    role=tok["role"],
                    agent_id=tok.get("agent_id"),
                    token_hash=tok["token_hash"],
                    prefix=tok["prefix"],
                    created_at=_dt(tok["created_at"]),
                    revoked_at=_dt(tok.get("revoked_at")),
                    expires_at=_dt(tok.get("expires_at")),
                )
            )
        for zone in data.get("zones", []):
            session.add(Zone(**zone))
        if not session.scalar(select(func.count(AuditEntry.id))):
            for entry in data.get("audit", []):
                session.add(
                    AuditEntry(
                        ts=_dt(entry["ts"]),
                        actor=entry["actor"],
                        action=entry["action"],
                        target=entry["target"],
                        before=entry.get("before"),
                        after=entry.get("after"),
                    )
                )
        audit(
            session,
            actor,
            "restore",
            data.get("created_at") or "?",
            None,
            {"lamps": result.total, "agents": len(data.get("agents", []))},
        )
        if session.get_bind().dialect.name == "postgresql":
            _reset_sequences(session)
        session.commit()
    except BaseException:
        session.rollback()
        raise
    if not session.scalar(select(func.count(Site.id))):
        raise Invalid("restore produced no site")  # pragma: no cover - ensure_floor makes one
    return {
        "lamps": result.total,
        "agents": len(data.get("agents", [])),
        "tokens": len(data.get("tokens", [])),
        "zones": len(data.get("zones", [])),
        "floors": len(data.get("floors", [])),
    }


def _reset_sequences(session: Session) -> None:
    from sqlalchemy import text

    for table in ("agents", "api_tokens", "zones", "lamps", "floors", "audit_log"):
        session.execute(
            text(
                f"SELECT setval(pg_get_serial_sequence('{table}', 'id'), "
                f"COALESCE((SELECT MAX(id) FROM {table}), 0) + 1, false)"
            )
        )
