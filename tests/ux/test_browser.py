"""The control-room page in a real headless Chromium (Debian's package), driven by playwright-python.

A uvicorn server (embedded mode: SQLite, jobs in-process, auth on) on a free loopback port;
the test detunes the simulated fermi-sim (an audited fault), checks the page shows that state, enters
an operator key, presses "Correct now", and watches the chart
fill from server-sent events until the run ends as succeeded. Screenshots go to the test's
tmp dir (and to $BEAMTUNE_SCREENSHOTS if set, for a person to look at).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.ux.conftest import serve_api

CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no Chromium found (apt-get install chromium)")
GREEN, AMBER = "rgb(21, 127, 59)", "rgb(181, 71, 8)"  # style.css .tone-good, .tone-warn
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]


@pytest.fixture
def server(tmp_path: Path) -> Iterator[tuple[str, dict[str, str]]]:
    roles = ("viewer", "operator")
    with serve_api(tmp_path, {f"{role}-key": role for role in roles}) as (base, tokens):
        yield base, {role: tokens[f"{role}-key"] for role in roles}


def test_correct_now_in_the_browser(server: tuple[str, dict[str, str]], tmp_path: Path) -> None:
    from playwright.sync_api import expect, sync_playwright

    base, tokens = server
    # the simulated machine has drifted off (an explicit, audited fault): the page must show where it is
    fault = httpx.post(f"{base}/api/v1/machines/fermi-sim/faults", json={"kind": "setting", "seed": 3},
                       headers={"X-API-Key": tokens["operator"]})
    assert fault.status_code == 200, fault.text
    state = httpx.get(f"{base}/api/v1/machines/fermi-sim/state", headers={"X-API-Key": tokens["viewer"]}).json()
    shots = Path(os.environ.get("BEAMTUNE_SCREENSHOTS", tmp_path))
    shots.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 1100})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(base + "/")
        expect(page.locator("#key-status")).to_contain_text("enter a key")
        # a viewer key sees the machines but may not correct: 403 shown, nothing started
        page.fill("#key", tokens["viewer"])
        page.click("#key-save")
        row = page.locator("#machines tr[data-machine='fermi-sim']")
        expect(row.locator(".intensity")).not_to_have_text("…")
        shown = row.locator(".intensity").inner_text()
        assert float(shown) == pytest.approx(state["intensity"], abs=1e-3) and state["intensity"] < 0.95, shown
        row.locator("button[data-action=correct]").click()
        expect(page.locator("#message")).to_contain_text("not allowed for this key")
        page.screenshot(path=str(shots / "01-viewer-refused.png"))
        # the operator key, entered once for the browser session
        page.click("#key-forget")
        page.fill("#key", tokens["operator"])
        page.click("#key-save")
        expect(page.locator("#key-status")).to_contain_text("kept for this browser session")
        row.locator("button[data-action=correct]").click()
        expect(page.locator("#run-section")).to_be_visible()
        expect(page.locator("#run-title")).to_have_attribute("data-status", "succeeded", timeout=60_000)
        page.wait_for_timeout(300)
        page.screenshot(path=str(shots / "02-correction-succeeded.png"), full_page=True)
        # the outcome in words, coloured by what it means: a confirmed correction is green
        expect(page.locator("#run-outcome")).to_contain_text("reached the target (confirmed by")
        assert page.locator("#run-outcome").evaluate("e => getComputedStyle(e).color") == GREEN
        n_points = page.evaluate("chart.data.datasets[0].data.length")
        last = page.evaluate("chart.data.datasets[0].data.at(-1).y")
        run_row = page.locator("#runs tbody tr").first
        expect(run_row).to_contain_text("succeeded")
        expect(run_row).to_contain_text("operator-key")
        expect(run_row.locator(".outcome")).to_contain_text("reached the target")
        assert page.evaluate("sessionStorage.getItem('beamtune-key')") == tokens["operator"]
        # a correction that missed: its words say so, in amber, not green
        op = {"X-API-Key": tokens["operator"]}
        assert httpx.post(f"{base}/api/v1/machines/fermi-sim/faults", json={"kind": "setting", "seed": 3},
                          headers=op).status_code == 200
        missed = httpx.post(f"{base}/api/v1/machines/fermi-sim/correct", params={"wait": 30}, headers=op, timeout=40,
                            json={"optimizer": "cobyla", "max_steps": 1}).json()["run"]
        assert missed["status"] == "not_reached", missed
        page.evaluate("loadRuns()")
        page.locator(f"#runs tr[data-run='{missed['id']}'] button", has_text="view").click()
        expect(page.locator("#run-outcome")).to_have_text("did not reach it after 1 steps")
        assert page.locator("#run-outcome").evaluate("e => getComputedStyle(e).color") == AMBER
        assert page.locator("#run-title .status").evaluate("e => getComputedStyle(e).color") == AMBER
        browser.close()
    headers = {"X-API-Key": tokens["viewer"]}
    run = httpx.get(f"{base}/api/v1/runs", params={"status": "succeeded"}, headers=headers).json()["items"][0]
    assert run["status"] == "succeeded" and run["metrics"]["success"]
    assert n_points == run["metrics"]["steps"] and last == pytest.approx(run["metrics"]["final_intensity"])
    assert not errors, errors
