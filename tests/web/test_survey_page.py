"""The survey review page in Chromium: a solved survey of the test bed in which lamp 0105 sits
6 cm east of its registry position and lamp 0110 is new. The page must show the difference and
the new lamp; rejecting 0110, anchoring on three corner lamps and applying writes the rest, shows
the alignment, and moves 0105 in the registry."""

from __future__ import annotations

import re

import pytest

pytest.importorskip("playwright.sync_api", reason="playwright is not installed")

from playwright.sync_api import BrowserContext, Page, expect  # noqa: E402

from tests.web import seed  # noqa: E402
from tests.web.conftest import LiveServer, admin_page_context, screenshot  # noqa: E402


def test_review_and_apply_a_survey(server: LiveServer, context: BrowserContext, page: Page) -> None:
    robot, _ = seed.create_agent(server.base, server.admin, "web-survey-robot")
    survey = seed.create_survey(server.base, server.admin, robot)
    sid = survey["id"]
    assert len(survey["lamps"]) == 10

    admin_page_context(context)
    page.goto(f"{server.base}/admin.html")
    page.get_by_role("link", name="Survey review").first.click()
    expect(page).to_have_url(re.compile(r"/survey\.html"))
    page.get_by_role("button", name=f"Open survey {sid}").click()
    expect(page.locator("#detail-heading")).to_contain_text(f"Survey #{sid}")
    rows = page.locator("#proposed-rows tr")
    expect(rows).to_have_count(10)
    moved = page.get_by_test_id(f"proposed-{seed.MOVED_UID}")
    expect(moved.locator(".delta-chip")).to_have_text(re.compile(r"^(5\.[5-9]|6\.[0-5])$"))
    new = page.get_by_test_id(f"proposed-{seed.NEW_UID}")
    expect(new).to_have_class(re.compile(r"\bnew-lamp\b"))
    expect(new).to_contain_text("new")
    expect(page.get_by_test_id(f"anchor-{seed.NEW_UID}")).to_be_disabled()
    expect(page.locator("#survey-map path.proposed-lamp")).to_have_count(10)
    expect(page.locator("#survey-map path.registry-lamp")).to_have_count(9)
    screenshot(page, "survey.png")

    page.get_by_test_id(f"accept-{seed.NEW_UID}").uncheck()
    expect(new).to_have_class(re.compile(r"\brejected\b"))
    for uid in ("0101", "0103", "0107"):
        page.get_by_test_id(f"anchor-{uid}").check()
    page.get_by_test_id("survey-apply").click()
    dialog = page.get_by_role("dialog", name=f"Apply survey #{sid}")
    expect(dialog).to_contain_text("9 lamps")
    expect(dialog).to_contain_text("1 rejected")
    page.keyboard.press("Escape")  # first: cancel, nothing written
    expect(dialog).to_have_count(0)
    assert server.get(f"surveys/{sid}")["status"] == "solved"

    page.get_by_test_id("survey-apply").click()
    dialog.get_by_role("button", name="Apply").click()
    result = page.get_by_test_id("survey-result")
    expect(result).to_contain_text("Applied 9 lamps: 0 created, 9 updated")
    expect(result.get_by_test_id("alignment")).to_contain_text(re.compile(r"rms \d+\.\d\d cm"))
    expect(page.locator("#detail-heading")).to_contain_text("applied")

    lamps = {lp["uid"]: lp for lp in server.get(f"lamps?floor={seed.FLOOR}")}
    assert seed.NEW_UID not in lamps
    truth = {lp["uid"]: lp for lp in seed.survey_truth()}
    assert abs(lamps[seed.MOVED_UID]["x"] - truth[seed.MOVED_UID]["x"]) < 0.01
    assert server.get(f"surveys/{sid}")["status"] == "applied"
    screenshot(page, "survey-applied.png")
