"""The latency histogram (service/metrics.py's ASGI middleware) labels each request by route template,
method and the status the client got."""

from __future__ import annotations

from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families


def _latency_counts(api: TestClient, key: str) -> dict[tuple[str, str, str], float]:
    text = api.get("/metrics", headers={"X-API-Key": key}).text
    return {(s.labels["method"], s.labels["route"], s.labels["status"]): s.value
            for family in text_string_to_metric_families(text) for s in family.samples
            if s.name == "beamtune_http_request_duration_seconds_count"}


def test_latency_is_labelled_by_template_and_status(api: TestClient, keys: dict[str, str]) -> None:
    headers = {"X-API-Key": keys["viewer"]}
    for _ in range(3):
        assert api.get("/api/v1/runs/12345", headers=headers).status_code == 404
    assert api.get("/api/v1/runs", headers=headers).status_code == 200
    assert api.get("/api/v1/runs").status_code == 401
    counts = _latency_counts(api, keys["viewer"])
    assert counts[("GET", "/api/v1/runs/{run_id}", "404")] == 3  # the template, not /runs/12345
    assert counts[("GET", "/api/v1/runs", "200")] == 1
    assert counts[("GET", "/api/v1/runs", "401")] == 1
    assert not any("12345" in route for _, route, _ in counts)
