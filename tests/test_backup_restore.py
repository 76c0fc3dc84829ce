"""`vlp backup` / `vlp restore` round trips, on SQLite and PostgreSQL: the whole file comes back
(the audit log included, the restore's own row counted apart), --replace never discards pose
history, tasks or surveys' agents without --discard-history and keeps the history of agents
that come back, every record is validated before anything is written (a floor name over 64
characters is refused naming it, not a database error), and the file is written 0600."""

from __future__ import annotations

import json
import os
import stat
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text
from sqlalchemy.orm import sessionmaker
from typer.testing import CliRunner

from app.cli import cli
from app.core.config import Settings, get_settings
from app.db.migrate import upgrade
from app.main import create_app
from app.positioning.geometry import Pose
from app.schemas.floor import PlanTransform
from app.services.floors import set_plan
from tests.api.test_observations import sightings
from tests.conftest import ADMIN, ADMIN_HEADERS, CAMERA, grid_lamps

API = "/api/v1"


@pytest.fixture(params=["sqlite", "postgresql"])
def databases(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[str, str]]:
    """Two fresh, migrated databases of one backend: (source, destination)."""
    if request.param == "sqlite":
        urls = (f"sqlite:///{tmp_path / 'src.db'}", f"sqlite:///{tmp_path / 'dst.db'}")
        for url in urls:
            upgrade(url)
        yield urls
        return
    first = request.getfixturevalue("postgres_url")  # skips without VLP_TEST_POSTGRES_URL
    base, _, _ = first.partition("options=")
    schema = f"r_{os.urandom(5).hex()}"
    admin = create_engine(base.rstrip("?&"), isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE SCHEMA "{schema}"'))
    second = f"{base}options=-csearch_path%3D{schema}"
    try:
        for url in (first, second):
            upgrade(url)
        yield first, second
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP SCHEMA "{schema}" CASCADE'))
        admin.dispose()


def _client(url: str) -> TestClient:
    return TestClient(create_app(Settings(database_url=url, admin_token=ADMIN, _env_file=None)))


def _vlp(url: str, monkeypatch: pytest.MonkeyPatch, *args: str) -> Any:
    monkeypatch.setenv("VLP_DATABASE_URL", url)
    get_settings.cache_clear()
    try:
        return CliRunner().invoke(cli, list(args))
    finally:
        get_settings.cache_clear()


def _post_fixes(
    client: TestClient, agent_id: int, token: str, n: int, t0: float, xy: tuple[float, float]
) -> None:
    lamps = sightings(Pose.from_ypr(xy[0], xy[1], 0.2))
    headers = {"Authorization": f"Bearer {token}"}
    for i in range(n):
        r = client.post(
            f"{API}/agents/{agent_id}/observations",
            json={"ts": t0 + 0.1 * i, "lamps": lamps},
            headers=headers,
        )
        assert r.status_code == 200, r.text


def _populate(url: str) -> dict[str, Any]:
    """Lamps (created, updated, deleted: audited), a floor plan, two agents with history, a
    viewer token, a zone, a task."""
    with _client(url) as client:
        r = client.post(f"{API}/lamps/import", json=grid_lamps(), headers=ADMIN_HEADERS)
        assert r.status_code == 200, r.text
        lamp = client.get(f"{API}/lamps/0101", headers=ADMIN_HEADERS).json()
        body = {k: lamp[k] for k in ("x", "y", "z", "diameter_m", "unit_us", "floor")}
        r = client.put(
            f"{API}/lamps/0101", json={"uid": "0101", **body | {"z": 2.05}}, headers=ADMIN_HEADERS
        )
        assert r.status_code == 200, r.text
        extra = {"uid": "F7", "x": 9, "y": 9, "z": 3, "frequency_hz": 700, "floor": "0"}
        assert client.post(f"{API}/lamps", json=extra, headers=ADMIN_HEADERS).status_code == 201
        assert client.delete(f"{API}/lamps/F7", headers=ADMIN_HEADERS).status_code == 204
        agents = []
        for name, kind in (("robot-1", "robot"), ("walker", "phone")):
            r = client.post(
                f"{API}/agents",
                headers=ADMIN_HEADERS,
                json={"name": name, "kind": kind, "camera": CAMERA, "height_m": 0.2},
            )
            assert r.status_code == 201, r.text
            agents.append((r.json()["id"], r.json()["token"]))
        # 1.4 m apart: the robot's task to reach the walker stays active whenever the
        # coordinator of the restored server first looks at their restored last poses
        for (agent_id, token), xy in zip(agents, ((0.1, 0.1), (1.1, 1.1)), strict=True):
            _post_fixes(client, agent_id, token, 3, time.time() - 60, xy)
        viewer = client.post(f"{API}/tokens", json={"role": "viewer"}, headers=ADMIN_HEADERS)
        r = client.post(
            f"{API}/zones",
            headers=ADMIN_HEADERS,
            json={
                "name": "dock",
                "floor": "0",
                "polygon": [[0, 0], [1, 0], [1, 1]],
                "safety_distance_m": 1,
            },
        )
        assert r.status_code == 201, r.text
        r = client.post(
            f"{API}/zones",
            headers=ADMIN_HEADERS,
            json={
                "name": "bay",
                "floor": "0",
                "center": [4, 2],
                "radius_m": 1.5,
                "safety_distance_m": 2,
            },
        )
        assert r.status_code == 201, r.text
        r = client.post(
            f"{API}/tasks",
            headers=ADMIN_HEADERS,
            json={"robot": agents[0][0], "target_agent": agents[1][0]},
        )
        assert r.status_code == 201, r.text
    png = cv2.imencode(".png", np.full((20, 30, 3), 200, np.uint8))[1].tobytes()
    engine = create_engine(url)
    with sessionmaker(engine)() as session:
        set_plan(session, "0", png, PlanTransform(origin_px=[1, 19], px_per_m=10), "admin")
    engine.dispose()
    return {"agents": agents, "viewer": viewer.json()["token"]}


def _snapshot(url: str) -> dict[str, Any]:
    with _client(url) as client:
        get = lambda path: client.get(f"{API}{path}", headers=ADMIN_HEADERS).json()  # noqa: E731
        out = {
            "lamps": get("/lamps/export?format=json"),
            "floors": get("/floors"),
            "agents": [
                {
                    k: a[k]
                    for k in ("id", "name", "kind", "camera", "height_m", "floor", "created_at")
                }
                for a in get("/agents")
            ],
            "tokens": get("/tokens"),
            "zones": get("/zones"),
            "tasks": [
                {
                    k: t[k]
                    for k in ("id", "robot_id", "target_id", "status", "created_by", "created_at")
                }
                for t in get("/tasks")
            ],
            "audit": get("/audit?limit=1000"),
            "plan": client.get(f"{API}/floors/0/plan", headers=ADMIN_HEADERS).content,
        }
    engine = create_engine(url)
    with engine.connect() as conn:
        out["poses"] = conn.execute(text("SELECT agent_id, ts FROM poses ORDER BY id")).all()
    engine.dispose()
    return out


def _audit_rows(snapshot: dict[str, Any]) -> list[tuple[Any, ...]]:
    return [
        (
            e["ts"],
            e["actor"],
            e["action"],
            e["target"],
            json.dumps(e["before"]),
            json.dumps(e["after"]),
        )
        for e in snapshot["audit"]
    ]


def test_restore_round_trips_the_whole_backup_audit_included(
    databases: tuple[str, str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    src, dst = databases
    made = _populate(src)
    before = _snapshot(src)
    out = tmp_path / "vlp.backup"
    r = _vlp(src, monkeypatch, "backup", str(out))
    assert r.exit_code == 0, r.output
    data = json.loads(out.read_text())
    assert {"lamps", "floors", "agents", "tokens", "zones", "tasks", "audit"} <= set(data)
    assert len(data["audit"]) == len(before["audit"]) == 13  # 9 imported, put, post, delete, plan
    r = _vlp(dst, monkeypatch, "restore", str(out))
    assert r.exit_code == 0, r.output
    assert f"{len(data['audit'])} audit_restored" in r.output and "1 audit_new" in r.output
    after = _snapshot(dst)
    for key in ("lamps", "floors", "agents", "tokens", "zones", "tasks", "plan"):
        assert after[key] == before[key], key
    # the file's audit log as it was (same order), then the restore's own row on top
    assert _audit_rows(after)[1:] == _audit_rows(before)
    assert after["audit"][0]["action"] == "restore"
    assert after["audit"][0]["after"]["audit_restored"] == len(data["audit"])
    assert after["poses"] == []  # history is not in a backup without --with-history
    with _client(dst) as client:  # credentials work after the restore
        agent_id, token = made["agents"][0]
        _post_fixes(client, agent_id, token, 1, time.time(), (0.6, 0.6))
        r = client.get(f"{API}/lamps", headers={"Authorization": f"Bearer {made['viewer']}"})
        assert r.status_code == 200


def test_with_history_round_trips_the_pose_history(
    databases: tuple[str, str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    src, dst = databases
    _populate(src)
    out = tmp_path / "vlp.backup"
    assert _vlp(src, monkeypatch, "backup", "--with-history", str(out)).exit_code == 0
    r = _vlp(dst, monkeypatch, "restore", str(out))
    assert r.exit_code == 0, r.output
    assert _snapshot(dst)["poses"] == _snapshot(src)["poses"]
    r = _vlp(dst, monkeypatch, "restore", "--replace", str(out))  # over itself: no duplicates
    assert r.exit_code == 0, r.output
    assert "0 poses_restored" in r.output
    assert _snapshot(dst)["poses"] == _snapshot(src)["poses"]


def test_replace_keeps_the_history_of_agents_that_come_back(
    databases: tuple[str, str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    src, _ = databases
    made = _populate(src)
    out = tmp_path / "vlp.backup"
    assert _vlp(src, monkeypatch, "backup", str(out)).exit_code == 0
    with _client(src) as client:  # more history after the backup, same agents
        agent_id, token = made["agents"][0]
        _post_fixes(client, agent_id, token, 4, time.time(), (0.6, 0.6))
    before = _snapshot(src)
    assert len(before["poses"]) == 10
    r = _vlp(src, monkeypatch, "restore", "--replace", str(out))
    assert r.exit_code == 0, r.output
    assert "0 audit_restored" in r.output  # all of the file's already there: none twice
    after = _snapshot(src)
    assert after["poses"] == before["poses"]  # nothing of it lost
    assert _audit_rows(after)[1:] == _audit_rows(before)  # the log kept, the restore on top
    assert after["audit"][0]["action"] == "restore"


def test_replace_refuses_to_discard_history_without_the_flag(
    databases: tuple[str, str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    src, _ = databases
    _populate(src)
    out = tmp_path / "vlp.backup"
    assert _vlp(src, monkeypatch, "backup", str(out)).exit_code == 0
    with _client(src) as client:  # after the backup: an agent with history, and a task
        r = client.post(
            f"{API}/agents",
            headers=ADMIN_HEADERS,
            json={"name": "late", "kind": "robot", "camera": CAMERA, "height_m": 0.2},
        )
        late_id, late_token = r.json()["id"], r.json()["token"]
        _post_fixes(client, late_id, late_token, 2, time.time(), (0.6, 0.6))
        r = client.post(
            f"{API}/tasks", headers=ADMIN_HEADERS, json={"robot": late_id, "target_agent": 1}
        )
        assert r.status_code == 201, r.text
    before = _snapshot(src)
    r = _vlp(src, monkeypatch, "restore", "--replace", str(out))
    assert r.exit_code == 1
    assert "2 poses of agents 3" in r.output and "1 task 2" in r.output, r.output
    assert "--discard-history" in r.output and "Nothing was changed" in r.output
    assert _snapshot(src) == before  # nothing changed
    r = _vlp(src, monkeypatch, "restore", "--replace", "--discard-history", str(out))
    assert r.exit_code == 0, r.output
    assert "discarded: 2 poses of agents 3" in r.output
    after = _snapshot(src)
    assert [a["id"] for a in after["agents"]] == [1, 2] and len(after["poses"]) == 6
    restore_row = after["audit"][0]
    assert restore_row["action"] == "restore" and restore_row["after"]["discarded"]


def _bad(data: dict[str, Any], path: Path) -> Path:
    path.write_text(json.dumps(data))
    return path


def test_an_invalid_record_is_refused_by_name_before_anything_is_written(
    databases: tuple[str, str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    src, dst = databases
    _populate(src)
    out = tmp_path / "vlp.backup"
    assert _vlp(src, monkeypatch, "backup", str(out)).exit_code == 0
    good = json.loads(out.read_text())
    long_name = "F" * 65  # fits SQLite's TEXT, not PostgreSQL's VARCHAR(64)
    cases = {
        "floor name": (
            good
            | {
                "floors": [*good["floors"], {"name": long_name}],
                "lamps": [
                    *good["lamps"],
                    {"uid": "F9", "x": 5, "y": 5, "z": 3, "frequency_hz": 900, "floor": long_name},
                ],
            },
            ["floors[1] (name 'FFFF", "lamps[9] (uid 'F9')"],
        ),
        "agent name": (
            good | {"agents": [good["agents"][0] | {"name": "n" * 101}, *good["agents"][1:]]},
            ["agents[0] (name 'nnn", "name"],
        ),
        "audit actor": (
            good | {"audit": [*good["audit"], good["audit"][0] | {"actor": "a" * 65}]},
            [f"audit[{len(good['audit'])}]", "actor"],
        ),
        "token of no agent": (
            good
            | {
                "tokens": [
                    *good["tokens"],
                    good["tokens"][0] | {"id": 99, "agent_id": 77, "token_hash": "0" * 64},
                ]
            },
            [f"tokens[{len(good['tokens'])}]", "agent_id 77"],
        ),
    }
    for name, (data, expected) in cases.items():
        r = _vlp(dst, monkeypatch, "restore", str(_bad(data, tmp_path / f"{name}.json")))
        assert r.exit_code == 1, (name, r.output)
        assert "backup refused, nothing was changed" in r.output, (name, r.output)
        for part in expected:
            assert part in r.output, (name, part, r.output)
        assert "Traceback" not in r.output and "psycopg" not in r.output
        with _client(dst) as client:
            assert client.get(f"{API}/lamps", headers=ADMIN_HEADERS).json() == []
            assert client.get(f"{API}/audit", headers=ADMIN_HEADERS).json() == []


def test_the_backup_file_is_0600_and_written_atomically(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    url = f"sqlite:///{tmp_path / 'src.db'}"
    upgrade(url)
    _populate(url)
    out = tmp_path / "vlp.backup"
    out.write_text("an older backup")
    out.chmod(0o644)
    old_umask = os.umask(0)  # the most permissive umask: the file must still be private
    try:
        r = _vlp(url, monkeypatch, "backup", str(out))
    finally:
        os.umask(old_umask)
    assert r.exit_code == 0, r.output
    assert stat.S_IMODE(out.stat().st_mode) == 0o600
    assert json.loads(out.read_text())["format"] == "vlp-hub-backup"
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []
