"""The control-room page in a real headless Chromium (Debian's package), driven by playwright-python.

A uvicorn server (embedded mode: SQLite, jobs in-process, auth on) on a free loopback port;
the test enters an operator key, presses "Correct now" on fermi-sim, and watches the chart
fill from server-sent events until the run ends as succeeded. Screenshots go to the test's
tmp dir (and to $BEAMTUNE_SCREENSHOTS if set, for a person to look at).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from service import auth
from service.db import migrate
from service.db.engine import make_engine, make_sessionmaker

CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)
ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no Chromium found (apt-get install chromium)")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def server(tmp_path: Path) -> Iterator[tuple[str, dict[str, str]]]:
    url = f"sqlite:///{tmp_path / 'beamtune.db'}"
    migrate.upgrade(url)
    with make_sessionmaker(make_engine(url))() as session:
        tokens = {role: auth.create_key(session, f"{role}-key", role)[1] for role in ("viewer", "operator")}
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("BEAMTUNE_")}
    env.update(PYTHONPATH=str(ROOT), BEAMTUNE_DATABASE_URL=url, OMP_NUM_THREADS="1")
    log = (tmp_path / "server.log").open("wb")
    proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "--factory", "service.api.app:create_app",
                             "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
                            cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        for _ in range(150):
            try:
                if httpx.get(f"{base}/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        else:
            raise RuntimeError((tmp_path / "server.log").read_text())
        yield base, tokens
    finally:
        proc.terminate()
        proc.wait(10)


def test_correct_now_in_the_browser(server: tuple[str, dict[str, str]], tmp_path: Path) -> None:
    from playwright.sync_api import expect, sync_playwright

    base, tokens = server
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
        n_points = page.evaluate("chart.data.datasets[0].data.length")
        last = page.evaluate("chart.data.datasets[0].data.at(-1).y")
        run_row = page.locator("#runs tbody tr").first
        expect(run_row).to_contain_text("succeeded")
        expect(run_row).to_contain_text("operator-key")
        assert page.evaluate("sessionStorage.getItem('beamtune-key')") == tokens["operator"]
        browser.close()
    headers = {"X-API-Key": tokens["viewer"]}
    run = httpx.get(f"{base}/api/v1/runs", headers=headers).json()["items"][0]
    assert run["status"] == "succeeded" and run["metrics"]["success"]
    assert n_points == run["metrics"]["steps"] and last == pytest.approx(run["metrics"]["final_intensity"])
    assert not errors, errors
