"""The pose-history writer on SQLite and PostgreSQL (COPY there): rows arrive as given."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from typing import Any

import pytest
from sqlalchemy import select, text
from sqlalchemy.orm import sessionmaker

from app.db.migrate import upgrade
from app.db.models import PoseRecord
from app.db.session import make_engine
from app.services.history import HistoryWriter


def _record(agent_id: int, k: int) -> dict[str, Any]:
    fixed = k % 2 == 0
    return {
        "agent_id": agent_id,
        "ts": datetime(2026, 12, 13, 9, 0, tzinfo=UTC) + timedelta(milliseconds=100 * k),
        "floor": "0" if k % 3 else None,
        "x": 1.0 + k,
        "y": -2.5,
        "z": 0.2,
        "yaw_deg": 33.25,
        "pitch_deg": 0.0,
        "roll_deg": -0.5,
        "accuracy_m": 0.012,
        "method": "pnp" if fixed else "odometry",
        "lamps_used": 5 if fixed else 0,
        "residual_px": 0.4,
        "fix_x": 1.0 + k if fixed else None,
        "fix_y": -2.5 if fixed else None,
        "fix_z": 0.2 if fixed else None,
        "fix_accepted": True if fixed else None,
        "status": "ok",
    }


@pytest.fixture(params=["sqlite", "postgresql"])
def database(request: pytest.FixtureRequest, db_url: str) -> str:
    url = db_url if request.param == "sqlite" else request.getfixturevalue("postgres_url")
    upgrade(url)
    with make_engine(url).begin() as conn:
        for agent_id in (1, 2):
            conn.execute(
                text(
                    "INSERT INTO agents (id, name, kind, camera, floor, created_at) "
                    "VALUES (:id, :name, 'robot', '{}', '0', :now)"
                ),
                {"id": agent_id, "name": f"robot-{agent_id}", "now": datetime.now(UTC)},
            )
    return url


def test_records_are_stored_as_given_and_a_deleted_agents_are_dropped(database: str) -> None:
    factory = sessionmaker(make_engine(database))
    writer = HistoryWriter(factory)
    batch = [_record(1 + k % 2, k) for k in range(30)]
    batch.insert(7, _record(999, 99))  # its agent is gone: the others must still be stored
    writer._write(batch)
    with factory() as session:
        rows = session.scalars(select(PoseRecord).order_by(PoseRecord.ts)).all()
    assert len(rows) == 30
    for row, want in zip(rows, [r for r in batch if r["agent_id"] != 999], strict=True):
        got = {key: getattr(row, key) for key in want}
        assert got == want
