"""A small HTTP client of the Beamtune API, used by the CLI client commands.

`correct_via_api` is the non-local form of `beamtune correct`: it returns the same keys as
`beamtune correct NAME --local --json` (success, steps, initial_intensity, final_intensity).
"""

from __future__ import annotations

import os
import time
from typing import Any

import httpx

API = "/api/v1"
DEFAULT_URL = "http://127.0.0.1:8000"
FINISHED = ("succeeded", "not_reached", "failed", "cancelled")  # service.db.models.FINISHED_STATUSES


class ApiError(RuntimeError):
    """The server answered with an error (its `detail` is the message), or could not be reached."""


def _detail(response: httpx.Response) -> str:
    try:
        detail = response.json().get("detail")
    except ValueError:
        return response.text[:200]
    if isinstance(detail, list) and detail and isinstance(detail[0], dict):
        first = detail[0]
        where = ".".join(str(p) for p in first.get("loc", [])[1:])
        return f"{where}: {first.get('msg')}" if where else str(first.get("msg"))
    return str(detail)


class Client:
    def __init__(self, url: str = DEFAULT_URL, timeout: float = 30.0, key: str | None = None) -> None:
        """`key`: the API key (default env BEAMTUNE_API_KEY), sent as X-API-Key."""
        self.url = url.rstrip("/")
        key = key or os.environ.get("BEAMTUNE_API_KEY")
        headers = {"X-API-Key": key} if key else {}
        self.http = httpx.Client(base_url=self.url, timeout=timeout, headers=headers)

    def request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        try:
            response = self.http.request(method, f"{API}{path}", **kwargs)
        except httpx.HTTPError as exc:
            raise ApiError(f"cannot reach the Beamtune API at {self.url}: {exc}") from None
        if response.status_code >= 400:
            raise ApiError(f"{response.status_code}: {_detail(response)}")
        return response

    def json(self, method: str, path: str, **kwargs: Any) -> Any:
        return self.request(method, path, **kwargs).json()

    def wait_run(self, run_id: int, timeout: float | None = None, on_update: Any = None) -> dict[str, Any]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            run: dict[str, Any] = self.json("GET", f"/runs/{run_id}")
            if on_update is not None:
                on_update(run)
            if run["status"] in FINISHED or (deadline is not None and time.monotonic() > deadline):
                return run
            time.sleep(0.25)


def correction_result(run: dict[str, Any]) -> dict[str, Any]:
    metrics = run.get("metrics") or {}
    return {
        "success": metrics.get("success"), "steps": metrics.get("steps"),
        "initial_intensity": metrics.get("initial_intensity"), "final_intensity": metrics.get("final_intensity"),
        "method": metrics.get("method", run.get("algorithm")), "run_id": run["id"], "status": run["status"],
        "error": run.get("error"), "confirmed": metrics.get("confirmed"), "writes": metrics.get("writes"),
        "readings": metrics.get("readings"), "summary": metrics.get("summary"),
        "true_final_intensity": metrics.get("true_final_intensity"),
    }


def correct_via_api(
    url: str,
    machine: str,
    optimizer: str | None = None,
    policy: int | None = None,
    max_steps: int = 100,
    wait: bool = True,
    *,
    seed: int | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Ask the service to correct `machine` now; with `wait`, block (optionally with a rich progress bar)."""
    client = Client(url)
    body = {"optimizer": optimizer, "policy": policy, "max_steps": max_steps, "seed": seed}
    answer = client.json("POST", f"/machines/{machine}/correct", json=body)
    run = answer["run"]
    if not wait:
        return correction_result(run)
    if not progress:
        return correction_result(client.wait_run(run["id"]))
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total} steps"),
               TextColumn("I={task.fields[intensity]}"), TimeElapsedColumn())
    with Progress(*columns, transient=False) as bar:
        task = bar.add_task(f"run {run['id']} {machine}", total=max_steps, intensity="-")

        def update(current: dict[str, Any]) -> None:
            p = current.get("progress") or {}
            intensity = f"{p['intensity']:.3f}" if "intensity" in p else "-"
            bar.update(task, completed=min(int(p.get("machine_steps", 0)), max_steps), intensity=intensity,
                       description=f"run {current['id']} {current['status']}")

        final = client.wait_run(run["id"], on_update=update)
    return correction_result(final)
