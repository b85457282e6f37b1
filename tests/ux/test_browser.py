"""The control-room page in a real headless Chromium (Debian's package), driven by playwright-python.

A uvicorn server (embedded mode: SQLite, jobs in-process, auth on) on a free loopback port;
the test detunes the simulated fermi-sim (an audited fault), checks the page shows that state, enters
an operator key, presses "Correct now", and watches the chart
fill from server-sent events until the run ends as succeeded. Screenshots go to the test's
tmp dir (and to $BEAMTUNE_SCREENSHOTS if set, for a person to look at).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.ux.conftest import serve_api

CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(CHROMIUM is None, reason="no Chromium found (apt-get install chromium)")]
GREEN, AMBER = "rgb(21, 127, 59)", "rgb(181, 71, 8)"  # style.css .tone-good, .tone-warn
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]


@pytest.fixture
def server(tmp_path: Path) -> Iterator[tuple[str, dict[str, str]]]:
    roles = ("viewer", "operator", "admin")
    with serve_api(tmp_path, {f"{role}-key": role for role in roles}) as (base, tokens):
        yield base, {role: tokens[f"{role}-key"] for role in roles}


CLIENT_TIMEOUT_S = 30  # httpx's 5 s default timed out a POST /runs on a loaded 2-core CI machine
SMALL_NAF2 = {"hidden_sizes": [16, 16], "gradient_steps": 1, "batch_size": 16, "warmup_steps": 10}


def _train(base: str, key: str, budget: int, **extra: Any) -> dict[str, Any]:
    """A real NAF2 training through the API (the server process has no test agents)."""
    r = httpx.post(f"{base}/api/v1/runs", headers={"X-API-Key": key}, timeout=CLIENT_TIMEOUT_S, json={
        "kind": "train", "machine": "fermi-sim", "algorithm": "naf2", "budget": budget, "params": SMALL_NAF2,
        "seed": 0, "verify_episodes": 0, **extra})
    assert r.status_code == 202, r.text
    run: dict[str, Any] = r.json()
    return run


def _wait(base: str, key: str, run_id: int, until: tuple[str, ...], timeout: float = 60) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        run: dict[str, Any] = httpx.get(f"{base}/api/v1/runs/{run_id}", headers={"X-API-Key": key},
                                        timeout=CLIENT_TIMEOUT_S).json()
        if run["status"] in until and (run["status"] != "running" or run["progress"].get("machine_steps")):
            return run
        time.sleep(0.1)
    raise AssertionError(f"run {run_id} not {until}: {run}")


@contextlib.contextmanager
def _page(base: str, key: str) -> Iterator[tuple[Any, list[str]]]:
    from playwright.sync_api import expect, sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 1100})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(base + "/")
        page.fill("#key", key)
        page.click("#key-save")
        expect(page.locator("#key-status")).to_contain_text("kept for this browser session")
        yield page, errors
        browser.close()


def _setting_text(raw: list[float]) -> str:
    return ", ".join(f"{v:.0f}" for v in raw)


def test_machine_row_follows_the_machine_within_3_s(server: tuple[str, dict[str, str]]) -> None:
    """The live view: a move from outside and a correction's writes reach the open page within 3 s."""
    from playwright.sync_api import expect

    base, tokens = server
    op = {"X-API-Key": tokens["operator"]}
    with _page(base, tokens["viewer"]) as (page, errors):
        row = page.locator("#machines tr[data-machine='fermi-sim']")
        expect(row.locator(".setting")).to_have_text(_setting_text([131072.0] * 4))
        moved = httpx.post(f"{base}/api/v1/machines/fermi-sim/faults", json={"kind": "setting", "seed": 3},
                           headers=op).json()
        expect(row.locator(".setting")).to_have_text(_setting_text(moved["new_raw"]), timeout=3000)
        expect(row.locator(".machine-state")).to_have_text("idle")
        r = httpx.post(f"{base}/api/v1/machines/fermi-sim/correct", params={"wait": 30}, timeout=40, headers=op,
                       json={"optimizer": "cobyla", "max_steps": 60, "seed": 1})
        # its last write is behind us now (whether it reached the target is not this test's concern: the
        # simulator's noise decides that, and viewers no longer draw from the machine's noise stream)
        assert r.status_code == 200 and r.json()["run"]["status"] in ("succeeded", "not_reached"), r.text
        after = httpx.get(f"{base}/api/v1/machines/fermi-sim/state", headers=op).json()["raw_actuators"]
        assert after != moved["new_raw"]
        expect(row.locator(".setting")).to_have_text(_setting_text(after), timeout=3000)
        expect(row.locator(".intensity")).not_to_contain_text("stale")
        assert row.get_attribute("data-stale") == "no"
        # the strip chart holds the readings, with the threshold across it
        assert page.evaluate("live['fermi-sim'].chart.data.datasets[0].data.length") >= 2
        assert page.evaluate("live['fermi-sim'].chart.data.datasets[2].data[0].y") == 0.95
        assert not errors, errors


def test_busy_machine_409_is_shown_next_to_the_button_and_can_queue(server: tuple[str, dict[str, str]]) -> None:
    from playwright.sync_api import expect

    base, tokens = server
    train = _train(base, tokens["operator"], 5000)
    _wait(base, tokens["operator"], train["id"], ("running",))
    with _page(base, tokens["operator"]) as (page, errors):
        row = page.locator("#machines tr[data-machine='fermi-sim']")
        expect(row.locator(".machine-state")).to_contain_text(f"busy: run {train['id']} (train naf2")
        row.locator("button[data-action=correct]").click()
        beside = row.locator(".machine-actions .note.error")  # in the button's own cell, not at the page's top
        expect(beside).to_contain_text(f"machine 'fermi-sim' is busy: run {train['id']} (train naf2, running, ")
        expect(beside).to_contain_text("holds it")
        assert page.locator("#message").inner_text() == ""
        beside.locator("button[data-action=queue]").click()
        expect(row.locator(".machine-actions .note.info")).to_contain_text(f"queued behind run {train['id']}")
        expect(page.locator("#run-outcome")).to_contain_text(f"queued behind run {train['id']}")
        queued = httpx.get(f"{base}/api/v1/runs", params={"kind": "correct"},
                           headers={"X-API-Key": tokens["viewer"]}).json()["items"]
        assert len(queued) == 1 and queued[0]["queued_behind"]["id"] == train["id"], queued
        assert httpx.post(f"{base}/api/v1/runs/{train['id']}/cancel",
                          headers={"X-API-Key": tokens["operator"]}).status_code == 202
        # the correction runs once the training has stopped; the page's run view follows it to its end
        expect(page.locator("#run-title")).to_have_attribute("data-status", re.compile("succeeded|not_reached"),
                                                             timeout=60_000)
        assert not errors, errors


def test_preempting_a_training_from_the_page(server: tuple[str, dict[str, str]]) -> None:
    from playwright.sync_api import expect

    base, tokens = server
    train = _train(base, tokens["operator"], 5000)
    _wait(base, tokens["operator"], train["id"], ("running",))
    with _page(base, tokens["operator"]) as (page, errors):
        row = page.locator("#machines tr[data-machine='fermi-sim']")
        row.locator("button[data-action=correct]").click()
        row.locator(".machine-actions .note.error button[data-action=preempt]").click()
        expect(page.locator("#run-title")).to_have_attribute("data-status", re.compile("succeeded|not_reached"),
                                                             timeout=60_000)
        # the training paused for it and goes on
        deadline = time.monotonic() + 30
        while True:
            run = httpx.get(f"{base}/api/v1/runs/{train['id']}", headers={"X-API-Key": tokens["viewer"]}).json()
            if run["progress"].get("preemptions") == 1 and run["status"] == "running":
                break
            assert time.monotonic() < deadline, run
            time.sleep(0.1)
        expect(row.locator(".machine-state")).to_contain_text(f"busy: run {train['id']} (train naf2, running")
        assert httpx.post(f"{base}/api/v1/runs/{train['id']}/cancel",
                          headers={"X-API-Key": tokens["operator"]}).status_code == 202
        assert not errors, errors


def test_promotion_asks_and_refuses_an_unverified_policy_without_force(server: tuple[str, dict[str, str]]) -> None:
    from playwright.sync_api import expect

    base, tokens = server
    admin = {"X-API-Key": tokens["admin"]}
    # 35 steps of 10-step episodes: checkpoints at 10, 20, 30, and a last episode that the budget cuts short
    train = _wait(base, tokens["admin"], _train(base, tokens["admin"], 35, checkpoint_every=10)["id"],
                  ("succeeded", "not_reached", "failed"))
    assert train["status"] == "succeeded", train
    final = train["result_policy_id"]
    with _page(base, tokens["admin"]) as (page, errors):
        rows = page.locator("#policies tbody tr")
        expect(rows).to_have_count(1)  # the final policy; its three checkpoints are folded away
        toggle = page.locator("#checkpoints-toggle")
        expect(toggle).to_have_text("show checkpoints (3)")
        toggle.click()
        expect(rows).to_have_count(4)
        toggle.click()
        expect(rows).to_have_count(1)
        row = page.locator(f"#policies tr[data-policy='{final}']")
        expect(row.locator(".verification")).to_have_text("not verified (0/20 confirmed in one run)")
        # promote asks first; cancelling changes nothing
        row.locator("button[data-action=promote]").click()
        dialog = page.locator("#promote-dialog")
        expect(dialog).to_be_visible()
        expect(dialog.locator("#promote-new")).to_contain_text(f"policy {final}: not verified")
        expect(dialog.locator("#promote-old")).to_contain_text("fermi-sim has no active policy now")
        page.click("#promote-cancel")
        expect(dialog).to_be_hidden()
        # confirmed without force: the server refuses it, and the dialog says why beside its button
        row.locator("button[data-action=promote]").click()
        page.click("#promote-confirm")
        expect(dialog.locator(".note.error")).to_contain_text(f"refused: policy {final} is not verified")
        assert not httpx.get(f"{base}/api/v1/policies/{final}", headers=admin).json()["active"]
        # with force (the admin's explicit choice): promoted, and audited as forced under the admin's key
        dialog.locator("#promote-force").check()
        page.click("#promote-confirm")
        expect(dialog).to_be_hidden()
        expect(row).to_contain_text("active")
        expect(row.locator(".note.ok")).to_have_text(f"policy {final} is active on fermi-sim")
        # the training's chart: finished episodes only (the one its budget cut short is not an episode of length n)
        page.evaluate(f"openRun({train['id']})")
        expect(page.locator("#run-title")).to_have_attribute("data-status", "succeeded")
        episodes = httpx.get(f"{base}/api/v1/runs/{train['id']}/episodes", headers=admin).json()["items"]
        ended = [e for e in episodes if e["length"] > 0 and e["ended_at"] is not None]
        assert len(ended) < len([e for e in episodes if e["length"] > 0]), episodes  # one was cut short
        page.wait_for_function(f"chart.data.datasets[1].data.length === {len(ended)}")
        assert page.evaluate("chart.data.datasets[1].data.map((p) => p.y)") == [e["length"] for e in ended]
        assert not errors, errors
    assert httpx.get(f"{base}/api/v1/policies/{final}", headers=admin).json()["active"]
    events = httpx.get(f"{base}/api/v1/audit", params={"event": "promote"}, headers=admin).json()["items"]
    assert [(e["event"], e["api_key_name"], e["details"]["policy"]) for e in events] == [
        ("promote:forced", "admin-key", final)]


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
        missing: list[str] = []  # the favicon was one
        page.on("response", lambda r: missing.append(r.url) if r.status == 404 else None)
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
        expect(row.locator(".machine-actions .note.error")).to_contain_text("not allowed for this key")  # beside it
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
        first = page.evaluate("chart.data.datasets[0].data[0]")
        last = page.evaluate("chart.data.datasets[0].data.at(-1).y")
        ticks = page.evaluate("chart.scales.x.ticks.map((t) => t.value)")
        assert ticks and all(float(t).is_integer() for t in ticks), ticks  # steps are whole numbers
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
    # one point per step, plus the starting point (where the machine was before the first step)
    assert n_points == run["metrics"]["steps"] + 1 and last == pytest.approx(run["metrics"]["final_intensity"])
    assert first["x"] == 0 and first["start"] and first["y"] == pytest.approx(run["metrics"]["initial_intensity"])
    assert not errors, errors
    assert not missing, missing
    assert httpx.get(f"{base}/favicon.ico").headers["content-type"].startswith("image/svg+xml")
