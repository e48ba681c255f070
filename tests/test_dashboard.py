"""The web dashboard end to end, in a real headless Chromium driven by Playwright.

Nothing is mocked: a ``gonio serve`` process over a fresh store, a simulator
process that the service launches when the dashboard's form registers it,
and Debian's ``chromium`` (never a browser Playwright downloads: the network
is closed).  Through the page alone, as a person would: the controls are
refused in words without the token (and with a wrong one), then a 2 % run on
the built-in glossy plastic at ``--speed 0`` (about 17,500 readings; the
service makes an online estimate every fifth of a plan at any size, so a
smaller plan shows as many estimates, sooner) is planned, created and
started; the progress bar advances, the runs list follows it live from the
event stream (no reload), the run is
paused and resumed, the render loads and changes as the estimate improves,
the run completes, the final table downloads at the size of a MERL file, and
a screenshot of the run page is saved under ``test-artifacts/`` (its path is
printed).

Skipped, with the reason, where chromium or Playwright is missing (a fresh
machine); under CI (``CI`` set) that is a failure instead, so CI cannot pass
without running it.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import pytest

from gonio.export import FORMATS

from api_support import TOKEN, ServeProcess, client

MATERIAL = "glossy-plastic"
RATE_PERCENT = 2
#: A MERL .binary: three int32 dimensions, then 90 * 90 * 180 * 3 doubles.
TABLE_BYTES = 90 * 90 * 180 * 3 * 8 + 12
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"
#: Milliseconds: the whole run takes well under a minute at --speed 0; these bound each wait generously.
LONG = 150_000
SHORT = 20_000


def _unavailable(reason):
    if os.environ.get("CI"):
        pytest.fail(f"{reason}: CI must run the dashboard test (.ci/run installs chromium)")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def chromium():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _unavailable("Playwright for Python is not installed (pip install -e '.[test]')")
    executable = shutil.which("chromium")
    if executable is None:
        _unavailable("Debian's chromium is not installed (apt-get install -y --no-install-recommends chromium)")
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()


@pytest.fixture()
def service(tmp_path):
    served = ServeProcess(tmp_path / "gonio.sqlite")
    try:
        yield served
    finally:
        assert served.stop() == 0


def _value(page):
    """The run page's progress bar value (readings done)."""
    return page.locator("[data-ref=progress] progress").evaluate("bar => bar.value")


def test_a_run_through_the_dashboard(chromium, service, tmp_path):
    from playwright.sync_api import expect

    t0 = time.monotonic()
    context = chromium.new_context(viewport={"width": 1280, "height": 900}, accept_downloads=True)
    page = context.new_page()
    errors = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    alert = page.get_by_role("alert")
    try:
        page.goto(service.url + "/")
        expect(page.get_by_role("heading", name="Runs", exact=True)).to_be_visible()
        expect(page.locator("#live")).to_have_text("Live updates: on", timeout=SHORT)
        page.evaluate("window.__sameDocument = true")  # gone if anything reloads the page

        # Without a token, planning is refused, in words.
        page.get_by_label("Rate (% of the valid cells)").fill(str(RATE_PERCENT))
        page.get_by_role("button", name="Plan", exact=True).click()
        expect(alert).to_contain_text("401", timeout=SHORT)
        expect(alert).to_contain_text("Enter the API token")
        expect(alert).to_be_visible()

        # With it: plan, whose summary is shown before anything starts.
        page.get_by_label("API token").fill(TOKEN)
        page.get_by_role("button", name="Use token").click()
        expect(page.locator("#token-state")).to_have_text("Token set for this tab.")
        expect(page.locator("#alert")).to_be_empty()
        page.get_by_role("combobox", name="Material", exact=True).select_option(MATERIAL)
        expect(page.get_by_role("combobox", name="Reference to score the final table against")).to_have_value(MATERIAL)
        page.get_by_role("button", name="Plan", exact=True).click()
        summary = page.locator("[data-ref=plan-summary]")
        expect(summary).to_be_visible(timeout=60_000)
        with client(service.url) as http:
            plan = http.get("/plans/1").json()
        expect(summary.locator("[data-ref=plan-cells]")).to_have_text(f"{plan['cells_planned']:,}")
        expect(summary.locator("[data-ref=plan-unreachable]")).to_contain_text(f"{plan['cells_unreachable']:,}")
        expect(summary.locator("[data-ref=plan-duration]")).to_contain_text(plan["estimated"])
        assert plan["rate"] == RATE_PERCENT / 100 and plan["cells_planned"] > 17_000

        # Create the run (the service launches the simulator): the run page, with Start allowed only.
        page.get_by_role("button", name="Create run", exact=True).click()
        page.wait_for_url("**/#/runs/1", timeout=60_000)
        state = page.locator("#run-title [data-ref=state]")
        expect(state).to_have_text("○ created", timeout=SHORT)
        start = page.get_by_role("button", name="Start", exact=True)
        pause = page.get_by_role("button", name="Pause", exact=True)
        resume = page.get_by_role("button", name="Resume", exact=True)
        expect(start).to_be_enabled()
        expect(pause).to_be_disabled()
        expect(resume).to_be_disabled()

        # The controls without the token, then with a wrong one: refused, said so, nothing started.
        page.get_by_role("button", name="Forget").click()
        start.click()
        expect(alert).to_contain_text("Start run 1: refused (HTTP 401", timeout=SHORT)
        page.get_by_label("API token").fill("not-the-token")
        page.get_by_role("button", name="Use token").click()
        start.click()
        expect(alert).to_contain_text("403", timeout=SHORT)
        expect(alert).to_contain_text("not this service's token")
        expect(state).to_have_text("○ created")
        page.get_by_label("API token").fill(TOKEN)
        page.get_by_role("button", name="Use token").click()

        # Start: the bar advances.
        start.click()
        expect(state).to_have_text("▶ running", timeout=SHORT)
        expect(page.locator("#alert")).to_be_empty()
        page.wait_for_function("() => document.querySelector('[data-ref=progress] progress').value > 0",
                               timeout=SHORT)
        first = _value(page)
        page.wait_for_function(f"() => document.querySelector('[data-ref=progress] progress').value > {first}",
                               timeout=SHORT)
        expect(page.locator("[data-ref=progress] .pct")).to_contain_text(" %")

        # Pause: the bar stops; resume: it goes on.
        pause.click()
        expect(state).to_have_text("❚❚ paused", timeout=SHORT)
        expect(resume).to_be_enabled()
        expect(pause).to_be_disabled()
        held = _value(page)
        page.wait_for_timeout(1500)
        assert _value(page) == held
        resume.click()
        expect(state).to_have_text("▶ running", timeout=SHORT)
        page.wait_for_function(f"() => document.querySelector('[data-ref=progress] progress').value > {held}",
                               timeout=SHORT)

        # The runs list follows the run live (progress events, well under the 15 s fallback re-fetch).
        page.get_by_role("link", name="← All runs").click()
        row = page.locator("tr[data-run-id='1']")
        expect(row).to_contain_text("running", timeout=SHORT)
        cell = row.locator(".pct")
        before = cell.inner_text()
        expect(cell).not_to_have_text(before, timeout=5_000)
        expect(row).to_contain_text("simulator, glossy-plastic")
        page.get_by_role("link", name="Run 1", exact=True).click()
        page.wait_for_url("**/#/runs/1")

        # The render loads, then changes as the estimate improves.
        render = page.locator("img[data-ref=render]")
        page.wait_for_function("() => document.querySelector('img[data-ref=render]')?.dataset.key", timeout=LONG)
        key = render.get_attribute("data-key")
        page.wait_for_function(
            f"() => {{ const img = document.querySelector('img[data-ref=render]');"
            f" return img.dataset.key && img.dataset.key !== {key!r} && img.naturalWidth > 0; }}", timeout=LONG)
        assert render.evaluate("img => img.naturalWidth") > 300

        # Completed, with the final table and the comparison against the reference.
        expect(state).to_have_text("✓ completed", timeout=LONG)
        page.wait_for_function("() => document.querySelector('img[data-ref=render]').dataset.key === 'final'",
                               timeout=LONG)
        page.wait_for_function(
            "() => document.querySelector('img[data-ref=comparison]').dataset.key === 'final'", timeout=LONG)
        expect(page.locator("[data-ref=progress] .pct")).to_contain_text("100.0 %")
        expect(page.locator("[data-ref=metrics]")).to_contain_text("render PSNR")
        expect(page.locator("[data-ref=coverage-summary]")).to_contain_text(
            f"Measured {plan['cells_planned']:,} of {plan['cells_planned']:,} planned cells", timeout=SHORT)
        assert page.locator("[data-ref=history-rows] tr").count() >= 3  # two estimates or more, and the final
        assert page.locator("[data-ref=history-plot] svg circle").count() >= 2
        events = page.locator("[data-ref=events]")
        expect(events).to_contain_text("running → paused")
        expect(events).to_contain_text("paused → running")
        expect(events).to_contain_text("running → completed")
        for action in ("Start", "Pause", "Resume", "Abort"):
            expect(page.get_by_role("button", name=action, exact=True)).to_be_disabled()

        # Downloads: the final table, at the size of a MERL file.
        with page.expect_download(timeout=60_000) as download:
            page.get_by_role("link", name="Reconstructed table (.binary)").click()
        table = tmp_path / download.value.suggested_filename
        download.value.save_as(table)
        assert download.value.suggested_filename == "run-1.binary"
        assert table.stat().st_size == TABLE_BYTES
        for name in ("Readings (CSV)", "Readings (.npz)", "Render (PNG)", "Comparison with the reference (PNG)"):
            assert page.get_by_role("link", name=name).get_attribute("href")
        # The provenance record, and a link per renderer format with its own record.
        with page.expect_download(timeout=60_000) as download:
            page.get_by_role("link", name="Provenance record (JSON)").click()
        assert download.value.suggested_filename == "run-1.provenance.json"
        record = json.loads(Path(download.value.path()).read_text(encoding="utf-8"))
        assert record["format"] == "gonio-provenance" and record["source"]["run"] == 1
        assert record["quantity"]["unit"] == "1/sr" and record["reconstruction"]["final"] is True
        for name in FORMATS:
            assert page.locator(f"a[data-format='{name}']").get_attribute("href").endswith(f"export?format={name}")
            assert page.locator(f"a[data-format-record='{name}']").get_attribute("href").endswith(
                f"provenance?format={name}")

        assert page.evaluate("window.__sameDocument") is True, "the page was reloaded"
        expect(page.locator("#alert")).to_be_empty()  # nothing refused since the token was right
        assert not errors, errors
        ARTIFACTS.mkdir(exist_ok=True)
        shot = ARTIFACTS / "dashboard-run.png"
        page.screenshot(path=str(shot), full_page=True)
        print(f"\nscreenshot of the run page: {shot} ({time.monotonic() - t0:.0f} s in the browser)")
    finally:
        context.close()
