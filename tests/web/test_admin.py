"""The admin page in Chromium against a live server: add and import lamps (with the per-row
error report of a bad CSV), add a lamp with the keyboard only, set up a floor plan and a zone by
clicking the plan preview, and create a phone agent whose QR code encodes the agent page link."""

from __future__ import annotations

import json
import re

import cv2
import numpy as np
import pytest

pytest.importorskip("playwright.sync_api", reason="playwright is not installed")

from playwright.sync_api import BrowserContext, Page, expect  # noqa: E402

from tests.web.conftest import LiveServer, admin_page_context, screenshot  # noqa: E402


def open_admin(context: BrowserContext, page: Page, server: LiveServer) -> None:
    admin_page_context(context)
    page.goto(f"{server.base}/admin.html")
    expect(page.locator("#token-state")).to_contain_text("Token saved")
    expect(page.locator('[data-testid="admin-lamp-0101"]')).to_be_visible()


def status(page: Page):  # noqa: ANN201 - a Locator
    return page.locator("#status")


def test_add_lamp_and_import_csv(server: LiveServer, context: BrowserContext, page: Page) -> None:
    open_admin(context, page, server)
    form = page.locator("#add-lamp-form")
    form.get_by_label("UID").fill("0201")
    form.get_by_label("x (m, east)").fill("4.5")
    form.get_by_label("y (m, north)").fill("0.25")
    form.get_by_label("z (m, up)").fill("2.5")
    form.get_by_label("Floor").fill("lab")
    form.get_by_role("button", name="Add lamp").click()
    expect(status(page)).to_have_text("Lamp 0201 added.")
    expect(page.locator('[data-testid="admin-lamp-0201"]')).to_contain_text("lab")
    lamp = server.get("lamps/0201")
    assert (lamp["x"], lamp["y"], lamp["z"], lamp["floor"]) == (4.5, 0.25, 2.5, "lab")

    # client-side validation: an ITF lamp needs a 4-digit UID
    form.get_by_label("UID").fill("L7")
    form.get_by_role("button", name="Add lamp").click()
    expect(page.locator("#lamp-uid-error")).to_contain_text("4-digit")
    expect(page.locator("#lamp-uid")).to_be_focused()

    good = (
        "uid,x,y,z,diameter_m,unit_us,frequency_hz,floor\n"
        "0202,5,1,2.5,,,,lab\n"
        "F1,6,1,2.5,0.2,100,1250,lab\n"
    )
    page.set_input_files(
        "#import-file",
        files=[{"name": "good.csv", "mimeType": "text/csv", "buffer": good.encode()}],
    )
    page.get_by_role("button", name="Import", exact=True).click()
    expect(page.locator("#import-result")).to_contain_text("created 2")
    expect(page.locator('[data-testid="admin-lamp-F1"]')).to_be_visible()

    bad = "uid,x,y,z\n0203,7,1,2.5\n0204,not-a-number,1,2.5\n0205,8,1\n"
    page.set_input_files(
        "#import-file", files=[{"name": "bad.csv", "mimeType": "text/csv", "buffer": bad.encode()}]
    )
    page.get_by_role("button", name="Import", exact=True).click()
    report = page.locator("#import-result table.error-list")
    expect(report).to_be_visible()
    rows = report.locator("tbody tr")
    expect(rows.first).to_be_visible()
    texts = rows.all_inner_texts()
    assert any(t.startswith("2") and "0204" in t for t in texts), texts
    assert any("0205" in t for t in texts), texts
    assert not any("0203" in t for t in texts), texts
    assert server.get("lamps?floor=lab") and all(
        lp["uid"] != "0203" for lp in server.get("lamps")
    ), "a failed import must store nothing"
    screenshot(page, "admin-import-errors.png")


def test_keyboard_only_add_lamp_and_escape_closes_the_dialog(
    server: LiveServer, context: BrowserContext, page: Page
) -> None:
    open_admin(context, page, server)
    page.locator("body").focus()
    # Tab order: the skip link first, then the page in reading order, down to the lamp form.
    page.keyboard.press("Tab")
    expect(page.locator(".skip-link")).to_be_focused()
    visited: list[str] = []
    for _ in range(80):
        page.keyboard.press("Tab")
        visited.append(
            page.evaluate(
                "(e => e.id || e.textContent.trim().slice(0, 20))(document.activeElement)"
            )
        )
        if visited[-1] == "lamp-uid":
            break
    assert visited[-1] == "lamp-uid", visited
    assert (
        visited.index("admin-token")
        < visited.index("lamp-floor-filter")
        < visited.index("lamp-uid")
    )
    outline = page.evaluate("getComputedStyle(document.activeElement).outlineStyle")
    assert outline not in ("none", ""), "focus must be visible"

    page.keyboard.type("0301")
    for value in ("3.25", "-1.5", "2.75"):
        page.keyboard.press("Tab")
        page.keyboard.type(value)
    for _ in range(4):  # diameter, unit, frequency: defaults; then floor
        page.keyboard.press("Tab")
    expect(page.locator("#lamp-floor")).to_be_focused()
    page.keyboard.type("kb")
    page.keyboard.press("Enter")  # Enter submits
    expect(status(page)).to_have_text("Lamp 0301 added.")
    expect(page.locator("#lamp-uid")).to_be_focused()
    lamp = server.get("lamps/0301")
    assert (lamp["x"], lamp["y"], lamp["z"], lamp["floor"]) == (3.25, -1.5, 2.75, "kb")

    delete = page.get_by_role("button", name="Delete lamp 0301")
    delete.focus()
    page.keyboard.press("Enter")
    dialog = page.get_by_role("dialog", name="Delete lamp")
    expect(dialog).to_be_visible()
    expect(dialog.get_by_role("button", name="Cancel")).to_be_focused()
    page.keyboard.press("Escape")  # Escape closes the dialog, nothing is deleted
    expect(dialog).to_have_count(0)
    expect(delete).to_be_focused()
    assert server.get("lamps/0301")["uid"] == "0301"

    page.keyboard.press("Enter")
    expect(dialog).to_be_visible()
    page.keyboard.press("Shift+Tab")
    expect(dialog.get_by_role("button", name="Delete lamp")).to_be_focused()
    page.keyboard.press("Enter")
    expect(status(page)).to_have_text("Lamp 0301 deleted.")
    assert all(lp["uid"] != "0301" for lp in server.get("lamps"))


def _plan_png(width: int = 400, height: int = 300) -> bytes:
    img = np.full((height, width, 3), 255, np.uint8)
    for u in range(50, width, 50):
        img[:, u] = (200, 200, 200)
    for v in range(0, height, 50):
        img[v, :] = (200, 200, 200)
    cv2.rectangle(img, (50, 50), (350, 250), (60, 60, 60), 3)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def test_floor_plan_origin_scale_and_zone_by_clicking(
    server: LiveServer, context: BrowserContext, page: Page
) -> None:
    open_admin(context, page, server)
    page.locator("#plan-floor").fill("testbed")
    page.locator("#plan-floor").dispatch_event("change")
    expect(page.locator("#plan-state")).to_contain_text("no plan yet")
    page.set_input_files(
        "#plan-file", files=[{"name": "plan.png", "mimeType": "image/png", "buffer": _plan_png()}]
    )
    expect(page.locator("#plan-state")).to_contain_text("400 × 300 px")
    canvas = page.locator("#plan-canvas")
    canvas.scroll_into_view_if_needed()
    border, width = canvas.evaluate("c => [c.clientLeft, c.clientWidth]")
    k = width / 400  # CSS px per plan pixel

    def click(u: float, v: float) -> None:
        canvas.click(position={"x": border + (u + 0.5) * k, "y": border + (v + 0.5) * k})

    page.get_by_role("button", name="Origin", exact=True).click()
    click(50, 250)
    assert abs(float(page.locator("#plan-origin_u").input_value()) - 50) <= 1
    assert abs(float(page.locator("#plan-origin_v").input_value()) - 250) <= 1
    page.get_by_role("button", name="Scale from two points").click()
    click(50, 250)
    click(350, 250)
    page.get_by_label("Distance between the two points (m)").fill("6")
    page.keyboard.press("Enter")
    assert abs(float(page.locator("#plan-px_per_m").input_value()) - 50) < 0.5
    # the same with the keyboard: the preview takes the focus, arrows move a cursor, Enter picks
    page.get_by_role("button", name="Origin", exact=True).focus()
    page.keyboard.press("Enter")
    expect(canvas).to_be_focused()
    for _ in range(3):
        page.keyboard.press("ArrowRight")
    page.keyboard.press("Shift+ArrowUp")
    page.keyboard.press("Enter")
    assert abs(float(page.locator("#plan-origin_u").input_value()) - 353) <= 1
    assert abs(float(page.locator("#plan-origin_v").input_value()) - 240) <= 1
    page.locator("#plan-origin_u").fill("50")
    page.locator("#plan-origin_v").fill("250")
    page.locator("#plan-px_per_m").fill("50")
    page.get_by_role("button", name="Save plan").click()
    expect(status(page)).to_have_text("Plan of floor testbed uploaded.")
    plan = next(f for f in server.get("floors") if f["name"] == "testbed")["plan"]
    assert plan["origin_px"] == [50, 250] and plan["px_per_m"] == 50
    assert plan["width_px"] == 400 and plan["height_px"] == 300

    zone_form = page.locator("#zone-form")
    zone_form.get_by_label("Name").fill("loading bay")
    zone_form.get_by_role("button", name="Draw on the plan").click()
    for u, v in ((100, 200), (200, 200), (200, 100)):
        click(u, v)
    polygon = json.loads(page.locator("#zone-polygon").input_value())
    assert np.allclose(polygon, [[1, 1], [3, 1], [3, 3]], atol=0.02), polygon
    zone_form.get_by_label("Safety distance (m)").fill("0.8")
    zone_form.get_by_label("Safety distance (m)").press("Enter")
    expect(status(page)).to_contain_text("Zone loading bay added")
    zones = server.get("zones?floor=testbed")
    assert [z["polygon"] for z in zones] == [polygon]
    screenshot(page, "admin-plan.png")
    canvas.screenshot(path=_shot_path("admin-plan-preview.png"))

    # PATCH: change the scale only
    page.locator("#plan-px_per_m").fill("25")
    page.get_by_role("button", name="Save plan").click()
    expect(status(page)).to_have_text("Origin and scale of floor testbed saved.")
    assert next(f for f in server.get("floors") if f["name"] == "testbed")["plan"]["px_per_m"] == 25

    page.get_by_role("button", name="Delete plan").click()
    page.get_by_role("dialog").get_by_role("button", name="Delete plan").click()
    expect(status(page)).to_have_text("Plan of floor testbed deleted.")
    assert next(f for f in server.get("floors") if f["name"] == "testbed")["plan"] is None


def _shot_path(name: str) -> str:
    from tests.web.conftest import SHOTS

    SHOTS.mkdir(parents=True, exist_ok=True)
    return str(SHOTS / name)


def test_agent_creation_shows_a_qr_code_of_the_agent_page_link(
    server: LiveServer, context: BrowserContext, page: Page
) -> None:
    open_admin(context, page, server)
    form = page.locator("#add-agent-form")
    form.get_by_label("Name").fill("phone-qr")
    form.get_by_label("Kind").select_option("phone")
    form.get_by_role("button", name="Create agent").click()
    expect(status(page)).to_contain_text("Agent phone-qr created")
    link = page.get_by_test_id("agent-link").input_value()
    match = re.fullmatch(re.escape(server.base) + r"/agent\.html#agent=(\d+)&token=(.+)", link)
    assert match, link
    token = page.locator("#agent-secret-value").input_value()
    assert match.group(2) == token
    qr = page.get_by_test_id("agent-qr-code").locator("svg")
    expect(qr).to_be_visible()
    png = qr.screenshot()
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE)
    decoded, _, _ = cv2.QRCodeDetector().detectAndDecode(image)
    assert decoded == link
    page.get_by_role("button", name="Copy link").focus()
    screenshot(page, "admin.png")
