"""A small HTTP client of the Beamtune API, used by the CLI client commands.

`correct_via_api` is the non-local form of `beamtune correct`: it returns the same keys as
`beamtune correct NAME --local --json` (success, steps, initial_intensity, final_intensity).
httpx is imported when a client is made, not with this module: `beamtune --help` stays quick.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import httpx

API = "/api/v1"
DEFAULT_URL = "http://127.0.0.1:8000"
KEY_ENV_VAR = "BEAMTUNE_API_KEY"
FINISHED = ("succeeded", "not_reached", "not_verified", "failed", "cancelled")  # service.db.models.FINISHED_STATUSES


class ApiError(RuntimeError):
    """The server answered with an error (its `detail` is the message), or could not be reached (`status` None)."""

    def __init__(self, message: str, status: int | None = None, detail: str | None = None) -> None:
        super().__init__(message)
        self.status, self.detail = status, detail if detail is not None else message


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
        import httpx

        self.url = url.rstrip("/")
        self.key = key or os.environ.get(KEY_ENV_VAR) or None
        headers = {"X-API-Key": self.key} if self.key else {}
        # A plain-http URL never negotiates TLS (paths are relative, redirects are not followed): not loading
        # the CA bundle for it saves ~60 ms of every command's start. An https URL is verified as usual.
        tls = self.url.startswith("https:")
        self.http = httpx.Client(base_url=self.url, timeout=timeout, headers=headers, verify=tls)

    def request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        import httpx

        try:
            response = self.http.request(method, f"{API}{path}", **kwargs)
        except httpx.HTTPError as exc:
            raise ApiError(f"cannot reach the Beamtune API at {self.url}: {exc}") from None
        if response.status_code == 401:
            # Said in the user's terms (the option and the variable), not in HTTP headers.
            if self.key is None:
                raise ApiError(f"the API at {self.url} needs a key: set {KEY_ENV_VAR} or pass --api-key "
                               "(an admin makes one with `beamtune keys create NAME --role operator`)", 401)
            raise ApiError(f"the API at {self.url} refused the key ({_detail(response)}): check {KEY_ENV_VAR} "
                           "or --api-key", 401)
        if response.status_code >= 400:
            detail = _detail(response)
            raise ApiError(f"{response.status_code}: {detail}", response.status_code, detail)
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


def run_progress(run: dict[str, Any]) -> str:
    """'120/500 steps' (training, correction) or '14 steps of 20 episodes' (verification), from its progress."""
    p = run.get("progress") or {}
    if run["kind"] == "verify":
        return f"{int(p.get('machine_steps', 0))} steps of {run['budget']} episodes"
    return f"{int(p.get('steps', p.get('machine_steps', 0)))}/{run['budget']} steps"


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
    key: str | None = None,
    queue: bool = False,
    preempt: bool = False,
    on_queued: Callable[[str], None] | None = None,
    hand_over_after: int | None = None,
) -> dict[str, Any]:
    """Ask the service to correct `machine` now; with `wait`, block (optionally with a rich progress bar).

    A busy machine is refused (409 naming the run in the way) unless `queue` (wait behind it) or
    `preempt` (an operator pauses a training for the correction). While the correction waits,
    `on_queued` (and the progress bar) get one line naming the run it waits behind."""
    client = Client(url, key=key)
    body = {"optimizer": optimizer, "policy": policy, "max_steps": max_steps, "seed": seed} | (
        {"hand_over_after": hand_over_after} if hand_over_after is not None else {})
    params = {"queue": "true" if queue else "false"} | ({"preempt": "true"} if preempt else {})
    answer = client.json("POST", f"/machines/{machine}/correct", json=body, params=params)
    run = answer["run"]
    if not wait:
        return correction_result(run)
    behind = _QueuedNotice(on_queued)
    if not progress:
        return correction_result(client.wait_run(run["id"], on_update=behind))
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total} steps"),
               TextColumn("I={task.fields[intensity]}"), TimeElapsedColumn())
    with Progress(*columns, transient=False) as bar:
        task = bar.add_task(f"run {run['id']} {machine}", total=max_steps, intensity="-")
        behind.say = bar.console.print

        def update(current: dict[str, Any]) -> None:
            behind(current)
            p = current.get("progress") or {}
            intensity = f"{p['intensity']:.3f}" if "intensity" in p else "-"
            ahead = current.get("queued_behind")
            status = ahead["text"] if ahead else current["status"]
            bar.update(task, completed=min(int(p.get("machine_steps", 0)), max_steps), intensity=intensity,
                       description=f"run {current['id']} {status}")

        final = client.wait_run(run["id"], on_update=update)
    return correction_result(final)


class _QueuedNotice:
    """While a run waits, say behind which run, in the server's words (`queued_behind.text` of the run
    summary), each time that line changes.

    A queued run with nobody ahead waits for a worker: said only after `patience` s, so that a run a
    worker takes at once says nothing."""

    def __init__(self, say: Callable[[str], None] | None, patience: float = 1.0) -> None:
        self.say, self.patience = say, patience
        self.since = time.monotonic()
        self.last_line = ""

    def __call__(self, run: dict[str, Any]) -> None:
        ahead = run.get("queued_behind")
        if ahead:
            line = f"run {run['id']} is {ahead['text']}"
        elif run["status"] == "queued" and time.monotonic() - self.since >= self.patience:
            line = f"run {run['id']} is queued: waiting for a worker"
        else:
            return
        if self.say is not None and line != self.last_line:
            self.say(line)
        self.last_line = line
