"""Revision 0009 (``zones.radius_m``: circular zones) upgrades and downgrades with data around
it, on SQLite and PostgreSQL: a circle downgrades to the polygon inscribed in it, and a zone's
omlox fence rules and events survive both ways (no table copy cascading them away)."""

from __future__ import annotations

import json
import math
from pathlib import Path

from sqlalchemy import inspect, text

from app.db.migrate import downgrade, upgrade
from app.db.session import make_engine


def _run(url: str, sql: str, **params: object) -> list[tuple[object, ...]]:
    engine = make_engine(url)  # as the server makes it (SQLite with foreign keys on)
    try:
        with engine.begin() as conn:
            result = conn.execute(text(sql), params)
            return [tuple(r) for r in result] if result.returns_rows else []
    finally:
        engine.dispose()


def _columns(url: str) -> set[str]:
    engine = make_engine(url)
    try:
        return {c["name"] for c in inspect(engine).get_columns("zones")}
    finally:
        engine.dispose()


def _polygon(value: object) -> list[list[float]]:
    return json.loads(value) if isinstance(value, str) else value  # type: ignore[return-value]


def _round_trip(url: str) -> None:
    upgrade(url, "0008")
    _run(url, "INSERT INTO agents (id, name, kind, camera, floor, created_at) "
         "VALUES (1, 'r1', 'robot', '{}', '0', CURRENT_TIMESTAMP)")  # fmt: skip
    _run(
        url,
        "INSERT INTO zones (id, name, floor, polygon, safety_distance_m, created_at) "
        "VALUES (1, 'press', '0', '[[0,0],[1,0],[1,1]]', 1.0, CURRENT_TIMESTAMP)",
    )
    _run(url, "INSERT INTO omlox_fence_rules (zone_id, exit_delay_ms) VALUES (1, 300)")
    _run(
        url,
        "INSERT INTO omlox_fence_events (event_id, zone_id, agent_id, event_type, entry_time, "
        "created_at) VALUES ('e1', 1, 1, 'region_entry', CURRENT_TIMESTAMP, CURRENT_TIMESTAMP)",
    )
    upgrade(url, "0009")
    assert "radius_m" in _columns(url)
    assert _run(url, "SELECT radius_m FROM zones") == [(None,)]
    _run(
        url,
        "INSERT INTO zones (id, name, floor, polygon, safety_distance_m, radius_m, created_at) "
        "VALUES (2, 'dock', '0', '[[4,5]]', 1.5, 2.0, CURRENT_TIMESTAMP)",
    )
    _run(url, "INSERT INTO omlox_fence_rules (zone_id, exit_delay_ms) VALUES (2, 100)")
    downgrade(url, "0008")
    assert "radius_m" not in _columns(url)
    rows = dict(_run(url, "SELECT id, polygon FROM zones ORDER BY id"))
    assert _polygon(rows[1]) == [[0, 0], [1, 0], [1, 1]]
    ring = _polygon(rows[2])
    assert len(ring) == 64
    assert all(math.isclose(math.hypot(x - 4, y - 5), 2.0, abs_tol=1e-9) for x, y in ring)
    assert _run(url, "SELECT zone_id FROM omlox_fence_rules ORDER BY zone_id") == [(1,), (2,)]
    assert _run(url, "SELECT event_id FROM omlox_fence_events") == [("e1",)]
    upgrade(url)
    assert "radius_m" in _columns(url)


def test_round_trip_sqlite(tmp_path: Path) -> None:
    _round_trip(f"sqlite:///{tmp_path / 'm.db'}")


def test_round_trip_postgres(postgres_url: str) -> None:
    _round_trip(postgres_url)
