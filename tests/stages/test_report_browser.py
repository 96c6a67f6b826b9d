"""The report as a person sees it: the e2e store's report opened in a real headless Chromium
(Debian's `chromium-headless-shell`, driven by Playwright): no console errors, every image
decoded, the tables and the session pages hold the rows the score artifacts say they should,
and a screenshot is written next to the report."""
from __future__ import annotations

import os
import shutil

import pytest
from click.testing import CliRunner

from schemas import report as RP
from schemas import scores as SC
from stages.report import sessions as sessions_report

pytestmark = pytest.mark.slow

BROWSERS = ("chromium-headless-shell", "chromium", "chromium-browser", "google-chrome")


def browser_path() -> str:
    path = os.environ.get("CHROMIUM") or next((p for p in map(shutil.which, BROWSERS) if p), None)
    if path is None:
        pytest.fail("no Chromium for the report's browser test: `make test` installs Debian's "
                    "chromium-headless-shell (apt-get install chromium-headless-shell), or set $CHROMIUM")
    return path


def open_page(browser, url: str):
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    problems: list[str] = []
    page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.goto(url, wait_until="load")
    return page, problems


def test_the_report_in_a_real_browser(synth_e2e, tmp_path):
    from playwright.sync_api import sync_playwright

    from stages.report.cli import report_command

    project, root = synth_e2e.project, synth_e2e.root
    out = tmp_path / "report"
    result = CliRunner().invoke(report_command, ["--catalog", str(root / "catalog.yaml"), "--out", str(out)])
    assert result.exit_code == 0, result.output
    scores = [r.table(SC.RISK_SCORES_TABLE).to_pandas() for r in project.readers("score").values()]
    windows_per_session = {}
    for table in scores:
        for session, group in table.groupby(SC.COL_SESSION):
            keys = set(zip(group[SC.COL_CLIP_ID], group[SC.COL_WINDOW_END_FRAME]))
            windows_per_session[session] = windows_per_session.get(session, set()) | keys
    assert windows_per_session

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=browser_path(), args=["--no-sandbox"])
        try:
            page, problems = open_page(browser, (out / RP.REPORT_FILE).as_uri())
            images = page.evaluate("Array.from(document.images).map(i => [i.alt, i.complete, i.naturalWidth])")
            assert len(images) >= 6 and all(done and width > 0 for _, done, width in images), images
            index = page.locator(f"#{sessions_report.INDEX_TABLE_ID} tbody tr")
            assert index.count() == len(windows_per_session)
            assert page.locator("#table-response_metrics tbody tr").count() >= 3  # the model + 2 kinematics rows
            assert page.locator("#table-droid_metrics table").count() >= 1
            screenshot = out / "report.png"
            page.screenshot(path=str(screenshot), full_page=True)
            assert screenshot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
            assert problems == []
            links = page.eval_on_selector_all(f"#{sessions_report.INDEX_TABLE_ID} a", "els => els.map(e => e.getAttribute('href'))")
            assert sorted(links) == sorted(sessions_report.page_name(s) for s in windows_per_session)
            for session, keys in sorted(windows_per_session.items()):
                page, problems = open_page(browser, (out / sessions_report.page_name(session)).as_uri())
                assert page.locator(f"#{sessions_report.WINDOWS_TABLE_ID} tbody tr").count() == len(keys), session
                assert page.locator(f"#{sessions_report.OBJECTS_TABLE_ID} tbody tr").count() >= 1
                assert problems == []
                page.click(f"a[href='{RP.REPORT_FILE}']")
                assert page.title().startswith("DROID report")
        finally:
            browser.close()
