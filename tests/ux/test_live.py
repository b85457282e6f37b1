"""Live views: run series, the PNG figure (API and CLI), server-sent events, advice, /metrics, JSON logs."""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Any

import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from service import logs
from service.db.models import FINISHED_STATUSES

API = "/api/v1"


def wait(api: TestClient, headers: dict[str, str], run_id: int) -> dict[str, Any]:
    for _ in range(600):
        run: dict[str, Any] = api.get(f"{API}/runs/{run_id}", headers=headers).json()
        if run["status"] in FINISHED_STATUSES:
            return run
        time.sleep(0.05)
    raise AssertionError(run)


def detune(api: TestClient, keys: dict[str, str], seed: int) -> None:
    """The simulated machine drifts off (an explicit, audited fault): a correction has work to do."""
    r = api.post(f"{API}/machines/fermi-sim/faults", json={"kind": "setting", "seed": seed},
                 headers={"X-API-Key": keys["operator"]})
    assert r.status_code == 200, r.text


@pytest.fixture
def corrected(api: TestClient, keys: dict[str, str]) -> dict[str, Any]:
    detune(api, keys, 2)
    r = api.post(f"{API}/machines/fermi-sim/correct", params={"wait": 60},
                 json={"optimizer": "cobyla", "max_steps": 40, "seed": 2}, headers={"X-API-Key": keys["operator"]})
    assert r.status_code == 200, r.text
    return r.json()


def test_series_plot_and_events(api: TestClient, keys: dict[str, str], corrected: dict[str, Any]) -> None:
    h = {"X-API-Key": keys["viewer"]}
    run_id = corrected["run"]["id"]
    s = api.get(f"{API}/runs/{run_id}/series", headers=h).json()
    assert len(s["points"]) == corrected["steps"] and [p["step"] for p in s["points"]][:3] == [1, 2, 3]
    assert s["points"][-1]["intensity"] == pytest.approx(corrected["final_intensity"], rel=1e-6)
    png = api.get(f"{API}/runs/{run_id}/plot.png", headers=h)
    assert png.headers["content-type"] == "image/png" and png.content[:8] == b"\x89PNG\r\n\x1a\n"
    assert api.get(f"{API}/runs/999/plot.png", headers=h).status_code == 404
    with api.stream("GET", f"{API}/runs/{run_id}/events", headers=h) as r:
        assert r.headers["content-type"].startswith("text/event-stream")
        text = "".join(r.iter_text())
    events = [block.split("\n") for block in text.strip().split("\n\n")]
    names = [lines[0].removeprefix("event: ") for lines in events]
    assert names[0] == "run" and names[-1] == "end" and "points" in names
    points = json.loads(events[names.index("points")][1].removeprefix("data: "))
    assert len(points) == corrected["steps"]


def test_events_follow_a_running_correction(api: TestClient, keys: dict[str, str]) -> None:
    """The stream delivers points while the run is still going, then ends with it."""
    detune(api, keys, 4)
    r = api.post(f"{API}/machines/fermi-sim/correct", json={"optimizer": "nelder-mead", "max_steps": 60, "seed": 4},
                 headers={"X-API-Key": keys["operator"]})
    run_id = r.json()["run"]["id"]
    statuses, batches = [], 0
    with api.stream("GET", f"{API}/runs/{run_id}/events", params={"interval": 0.1},
                    headers={"X-API-Key": keys["viewer"]}) as stream:
        event = None
        for line in stream.iter_lines():
            if line.startswith("event: "):
                event = line[7:]
            elif line.startswith("data: ") and event == "run":
                statuses.append(json.loads(line[6:])["status"])
            elif line.startswith("data: ") and event == "points":
                batches += 1
    assert statuses[-1] in ("succeeded", "not_reached") and batches >= 1  # the stream ends with the run


def test_advice_writes_nothing(api: TestClient, keys: dict[str, str]) -> None:
    h = {"X-API-Key": keys["viewer"]}
    a = api.post(f"{API}/machines/fermi-sim/advise", headers=h).json()
    assert a["policy"] is None and "no active policy" in a["message"]
    assert api.post(f"{API}/machines/nowhere/advise", headers=h).status_code == 404


def test_metrics(api: TestClient, keys: dict[str, str], corrected: dict[str, Any]) -> None:
    assert api.get("/metrics").status_code == 401
    text = api.get("/metrics", headers={"Authorization": f"Bearer {keys['viewer']}"}).text
    samples = {(s.name, tuple(sorted(s.labels.items()))): s.value
               for family in text_string_to_metric_families(text) for s in family.samples}
    assert samples[("beamtune_runs", (("kind", "correct"), ("status", "succeeded")))] == 1
    assert samples[("beamtune_machine_steps_total", (("machine", "fermi-sim"),))] == corrected["steps"]
    outcome = "success" if corrected["success"] else "no_success"
    assert samples[("beamtune_corrections_total", (("machine", "fermi-sim"), ("outcome", outcome)))] == 1
    assert samples[("beamtune_intensity", (("machine", "fermi-sim"),))] == pytest.approx(corrected["final_intensity"])
    assert samples[("beamtune_queue_depth", (("queue", "embedded"),))] == 0
    latency = [k for k in samples if k[0] == "beamtune_http_request_duration_seconds_count"]
    assert any(dict(k[1]).get("route", "").endswith("/correct") for k in latency)


def test_json_logs_carry_run_and_machine(capsys: pytest.CaptureFixture[str]) -> None:
    logs.configure(json_lines=True)
    try:
        logger = logging.getLogger("beamtune.test")
        done = threading.Event()

        def job() -> None:
            with logs.job_context(7, "fermi-sim"):
                logger.info("step %d", 3, extra={"intensity": 0.5})
            done.set()

        threading.Thread(target=job).start()
        done.wait(5)
        logger.info("outside")
    finally:
        logging.getLogger().handlers = []
    lines = [json.loads(x) for x in capsys.readouterr().err.strip().splitlines()]
    assert lines[0]["run_id"] == 7 and lines[0]["machine"] == "fermi-sim" and lines[0]["message"] == "step 3"
    assert lines[0]["intensity"] == 0.5 and lines[1]["run_id"] is None


def test_fuzz_findings_stay_fixed(api: TestClient, keys: dict[str, str]) -> None:
    """Found by schemathesis: a 10**30 offset was a 500 (driver OverflowError); key dates lacked the UTC offset."""
    h = {"X-API-Key": keys["admin"]}
    r = api.get(f"{API}/runs", params={"offset": 10**30}, headers=h)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "offset"]  # bounded (schemas.Offset)
    assert api.get(f"{API}/keys", headers=h).json()[0]["created_at"].endswith(("Z", "+00:00"))
