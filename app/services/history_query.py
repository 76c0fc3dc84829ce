"""Pose history read back as JSON records, CSV or GeoJSON; and retention."""

from __future__ import annotations

import csv
import io
import json
from datetime import UTC, datetime, timedelta
from typing import Any

from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from app.db.models import PoseRecord

COLUMNS = [
    "ts",
    "floor",
    "x",
    "y",
    "z",
    "yaw_deg",
    "pitch_deg",
    "roll_deg",
    "accuracy_m",
    "method",
    "lamps_used",
    "residual_px",
    "fix_x",
    "fix_y",
    "fix_z",
    "fix_accepted",
    "status",
]
MAX_ROWS = 100_000


def query_history(
    session: Session, agent_id: int, start: datetime | None, end: datetime | None, limit: int
) -> list[dict[str, Any]]:
    stmt = (
        select(PoseRecord)
        .where(PoseRecord.agent_id == agent_id)
        .order_by(PoseRecord.ts, PoseRecord.id)
        .limit(min(limit, MAX_ROWS))
    )
    if start is not None:
        stmt = stmt.where(PoseRecord.ts >= start)
    if end is not None:
        stmt = stmt.where(PoseRecord.ts <= end)
    rows = []
    for rec in session.scalars(stmt):
        row = {c: getattr(rec, c) for c in COLUMNS}
        row["ts"] = rec.ts.timestamp()
        rows.append(row)
    return rows


def to_csv(rows: list[dict[str, Any]]) -> str:
    out = io.StringIO()
    writer = csv.DictWriter(out, COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return out.getvalue()


def to_geojson(agent_id: int, rows: list[dict[str, Any]]) -> str:
    """A LineString of the track plus one Point per pose (floor metres, not WGS84: the
    coordinates are the site frame's x east / y north)."""
    features: list[dict[str, Any]] = []
    if len(rows) >= 2:
        features.append(
            {
                "type": "Feature",
                "properties": {
                    "agent_id": agent_id,
                    "kind": "track",
                    "from": rows[0]["ts"],
                    "to": rows[-1]["ts"],
                },
                "geometry": {
                    "type": "LineString",
                    "coordinates": [[r["x"], r["y"], r["z"]] for r in rows],
                },
            }
        )
    for r in rows:
        props = {k: v for k, v in r.items() if k not in ("x", "y", "z")}
        features.append(
            {
                "type": "Feature",
                "properties": props | {"agent_id": agent_id},
                "geometry": {"type": "Point", "coordinates": [r["x"], r["y"], r["z"]]},
            }
        )
    return json.dumps(
        {
            "type": "FeatureCollection",
            "features": features,
            "crs_note": "site frame metres (x east, y north, z up), not WGS84",
        }
    )


def purge_history(session: Session, retention_days: float) -> int:
    if retention_days <= 0:
        return 0
    cutoff = datetime.now(UTC) - timedelta(days=retention_days)
    result = session.execute(delete(PoseRecord).where(PoseRecord.ts < cutoff))
    session.commit()
    return int(result.rowcount or 0)  # type: ignore[attr-defined]
