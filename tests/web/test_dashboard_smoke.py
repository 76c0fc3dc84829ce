"""Browser smoke test of web/: the dashboard and admin page against a real server.

Starts ``vlp serve`` on a free port with a temporary SQLite database, lets the simulated fleet
seed lamps and agents for a few seconds, then drives headless Chromium over the DevTools
protocol: the dashboard must go live and show every agent and lamp without script errors, the
side panel must start collapsed on a phone-sized screen, and the admin page must list the
lamps. Skipped when no Chromium is installed.
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

websockets = pytest.importorskip("websockets")

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed")

ROOT = Path(__file__).resolve().parents[2]
ADMIN_TOKEN = "web-smoke-admin-token-0123456789"
SHOTS = Path(os.environ.get("VLP_WEB_SHOTS", tempfile.gettempdir()))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    port = _free_port()
    db = tmp_path_factory.mktemp("web") / "web.db"
    env = os.environ | {
        "VLP_DATABASE_URL": f"sqlite:///{db}",
        "VLP_PUBLIC_DASHBOARD": "true",
        "VLP_ADMIN_TOKEN": ADMIN_TOKEN,
    }
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--port", str(port)],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        _wait_healthy(base, proc)
        from app.sim.fleet import run_fleet

        asyncio.run(run_fleet(base, ADMIN_TOKEN, robots=1, people=1, duration_s=3.0))
        yield base
    finally:
        proc.terminate()
        proc.wait(10)


def _wait_healthy(base: str, proc: subprocess.Popen[bytes]) -> None:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        assert proc.poll() is None, "server exited"
        try:
            if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise AssertionError("server did not become healthy")


class Page:
    """Just enough of the DevTools protocol: evaluate, screenshot, collect script errors."""

    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.next_id = 0
        self.pending: dict[int, asyncio.Future[dict[str, Any]]] = {}
        self.errors: list[str] = []

    async def read(self) -> None:
        async for raw in self.ws:
            msg = json.loads(raw)
            if msg.get("id") in self.pending:
                self.pending.pop(msg["id"]).set_result(msg)
            elif msg.get("method") == "Runtime.exceptionThrown":
                self.errors.append(str(msg["params"]["exceptionDetails"]))
            elif msg.get("method") == "Runtime.consoleAPICalled":
                if msg["params"]["type"] in ("error", "assert"):
                    self.errors.append(str(msg["params"]["args"]))

    async def send(self, method: str, **params: Any) -> dict[str, Any]:
        self.next_id += 1
        future: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self.pending[self.next_id] = future
        await self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        msg = await asyncio.wait_for(future, 30)
        assert "error" not in msg, msg
        result: dict[str, Any] = msg["result"]
        return result

    async def eval(self, expression: str) -> Any:
        result = await self.send("Runtime.evaluate", expression=expression,
                                 awaitPromise=True, returnByValue=True)
        assert "exceptionDetails" not in result, result
        return result["result"].get("value")

    async def goto(self, url: str, width: int, height: int, mobile: bool = False) -> None:
        await self.send("Emulation.setDeviceMetricsOverride", width=width, height=height,
                        deviceScaleFactor=1, mobile=mobile)
        await self.send("Page.navigate", url=url)

    async def wait_for(self, expression: str, timeout: float = 15.0) -> Any:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = await self.eval(expression)
            if value:
                return value
            await asyncio.sleep(0.2)
        raise AssertionError(f"timed out waiting for {expression}")

    async def screenshot(self, name: str) -> None:
        data = (await self.send("Page.captureScreenshot", format="png"))["data"]
        (SHOTS / name).write_bytes(base64.b64decode(data))


async def _browse(check: Any) -> None:
    assert CHROMIUM is not None
    port = _free_port()
    profile = tempfile.mkdtemp(prefix="vlp-chromium-")
    browser = subprocess.Popen(
        [CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--no-first-run", f"--remote-debugging-port={port}", f"--user-data-dir={profile}",
         "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    try:
        target = await _page_target(port)
        async with websockets.connect(target, max_size=2**26) as ws:
            page = Page(ws)
            reader = asyncio.create_task(page.read())
            for domain in ("Runtime", "Page"):
                await page.send(f"{domain}.enable")
            await check(page)
            assert page.errors == []
            reader.cancel()
    finally:
        browser.terminate()
        browser.wait(10)
        shutil.rmtree(profile, ignore_errors=True)


async def _page_target(port: int) -> str:
    for _ in range(150):
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list") as response:
                pages = [t for t in json.load(response) if t["type"] == "page"]
            if pages:
                return str(pages[0]["webSocketDebuggerUrl"])
        except OSError:
            pass
        await asyncio.sleep(0.1)
    raise AssertionError("chromium did not start")


def test_dashboard_goes_live_and_shows_agents_and_lamps(server: str) -> None:
    agents = httpx.get(f"{server}/api/v1/agents").json()
    floors = httpx.get(f"{server}/api/v1/floors").json()
    busiest = max(floors, key=lambda f: f["lamp_count"])

    async def check(page: Page) -> None:
        await page.goto(f"{server}/#floor={busiest['name']}", 1280, 800)
        await page.wait_for("document.querySelector('#conn-text')?.textContent === 'Live'")
        rows = await page.wait_for(
            f"document.querySelectorAll('.agent-row').length >= {len(agents)}"
            " && document.querySelectorAll('.agent-row').length"
        )
        assert rows == len(agents)
        lamps = await page.wait_for("document.querySelectorAll('path.lamp').length")
        assert lamps == busiest["lamp_count"]
        on_floor = sum(1 for a in agents if a["floor"] == busiest["name"])
        markers = await page.eval("document.querySelectorAll('.agent-icon').length")
        assert markers == on_floor
        await page.screenshot("vlp-dashboard.png")

        await page.goto(f"{server}/?phone", 390, 844, mobile=True)
        await page.wait_for("document.querySelector('#conn-text')?.textContent === 'Live'")
        expanded = await page.eval(
            "document.querySelector('#panel-toggle').getAttribute('aria-expanded')"
        )
        assert expanded == "false"
        await page.screenshot("vlp-dashboard-phone.png")

    asyncio.run(_browse(check))


def test_admin_page_lists_lamps(server: str) -> None:
    lamps = httpx.get(f"{server}/api/v1/lamps").json()

    async def check(page: Page) -> None:
        await page.goto(f"{server}/admin.html", 1280, 900)
        await page.wait_for("document.readyState === 'complete'")
        await page.eval(f"localStorage.setItem('vlp.adminToken', '{ADMIN_TOKEN}'); 1")
        await page.goto(f"{server}/admin.html?reload", 1280, 900)
        count = await page.wait_for(
            f"document.querySelectorAll('#lamp-rows tr').length === {len(lamps)}"
            " && document.querySelectorAll('#lamp-rows tr').length"
        )
        assert count == len(lamps)
        await page.screenshot("vlp-admin.png")

    asyncio.run(_browse(check))
