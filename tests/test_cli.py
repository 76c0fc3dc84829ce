"""The `vlp` command line: registry import/export, db commands, serve."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from typer.testing import CliRunner

from app.cli import cli
from app.core.config import get_settings


@pytest.fixture
def env_db(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    url = f"sqlite:///{tmp_path / 'cli.db'}"
    monkeypatch.setenv("VLP_DATABASE_URL", url)
    get_settings.cache_clear()
    yield url
    get_settings.cache_clear()


def test_lamps_import_export_round_trip(env_db: str, tmp_path: Path) -> None:
    runner = CliRunner()
    src = tmp_path / "lamps.csv"
    src.write_text("uid,x,y,z,diameter_m,unit_us,frequency_hz,floor\n"
                   "0001,0.0,0.0,2.04,0.175,100.0,,A\nF1,1.0,0.0,2.04,0.175,100.0,2000.0,A\n")
    r = runner.invoke(cli, ["lamps", "import", str(src)])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["created"] == 2
    r = runner.invoke(cli, ["lamps", "export", "--format", "csv"])
    assert r.exit_code == 0
    assert r.output == src.read_text()
    out = tmp_path / "out.json"
    r = runner.invoke(cli, ["lamps", "export", "--format", "json", "-o", str(out)])
    assert [lp["uid"] for lp in json.loads(out.read_text())] == ["0001", "F1"]


def test_lamps_import_reports_bad_rows_and_changes_nothing(env_db: str, tmp_path: Path) -> None:
    src = tmp_path / "bad.csv"
    src.write_text("uid,x,y,z\n0001,0,0,2\n12,1,1,2\n")
    r = CliRunner().invoke(cli, ["lamps", "import", str(src)])
    assert r.exit_code == 1
    assert "row 2" in r.output and "4-digit" in r.output
    r = CliRunner().invoke(cli, ["lamps", "export"])
    assert r.output.strip().count("\n") == 0  # header only


def test_db_upgrade_downgrade(env_db: str) -> None:
    runner = CliRunner()
    assert runner.invoke(cli, ["db", "upgrade"]).exit_code == 0
    assert runner.invoke(cli, ["db", "downgrade", "base"]).exit_code == 0
    assert runner.invoke(cli, ["db", "upgrade"]).exit_code == 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_serve_migrates_then_answers(tmp_path: Path) -> None:
    port = _free_port()
    env = os.environ | {"VLP_DATABASE_URL": f"sqlite:///{tmp_path / 'serve.db'}",
                        "VLP_ENV": "development", "VLP_ADMIN_TOKEN": "dev-admin-token"}
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(port)],
                            env=env)
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                r = httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1)
                break
            except httpx.HTTPError:
                assert time.monotonic() < deadline, "server did not start"
                assert proc.poll() is None, "server exited"
                time.sleep(0.2)
        assert r.json() == {"status": "ok"}
        r = httpx.get(f"http://127.0.0.1:{port}/api/v1/lamps",
                      headers={"Authorization": "Bearer dev-admin-token"})
        assert r.status_code == 200 and r.json() == []
    finally:
        proc.terminate()
        proc.wait(10)


def test_simulate_events_writes_a_loadable_batch_and_truth(tmp_path: Path) -> None:
    from app.positioning.events import load_npz, unpack_events

    out = tmp_path / "ev.npz"
    r = CliRunner().invoke(cli, ["simulate", "events", str(out), "--duration", "0.05"])
    assert r.exit_code == 0, r.output
    batch = load_npz(out.read_bytes())
    truth = json.loads((tmp_path / "ev.npz.json").read_text())
    assert len(batch) == truth["events"] > 1000 and len(truth["lamps"]) == 6
    packed = tmp_path / "ev.bin"
    assert CliRunner().invoke(cli, ["simulate", "events", str(packed), "--duration", "0.02"]
                              ).exit_code == 0
    assert len(unpack_events(packed.read_bytes())) > 100
    bad = CliRunner().invoke(cli, ["simulate", "events", str(packed), "--duration", "0"])
    assert bad.exit_code != 0
