"""Client commands that talk to a running Beamtune API (`--url`, env BEAMTUNE_URL; `--api-key`, env
BEAMTUNE_API_KEY).

`beamtune train`, `verify`, `runs`, `policies`, `promote`, `import`, `export`, `fault`. Errors from
the server (4xx detail) or an unreachable server end with one line and exit code 2. Nothing heavy is
imported here (no numpy, torch, SQLAlchemy): a client command starts in a fraction of a second.
"""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from beamtune_cli.app import app
from service.client import DEFAULT_URL, KEY_ENV_VAR, ApiError, Client, run_progress

if TYPE_CHECKING:
    from rich.console import Console

Url = Annotated[str, typer.Option("--url", envvar="BEAMTUNE_URL", help="Beamtune API base URL.")]
ApiKey = Annotated[str | None, typer.Option(
    "--api-key", envvar=KEY_ENV_VAR, show_envvar=True, show_default=False,
    help="API key (viewer, operator or admin; `beamtune keys create`).")]
AsJson = Annotated[bool, typer.Option("--json", help="Print the server's JSON instead of a summary.")]
Wait = Annotated[bool, typer.Option("--wait", help="Block until the run ends, with a live progress bar.")]
TONE_STYLE = {"good": "green", "warn": "yellow", "bad": "red"}  # the page's colours of an outcome's tone


def console() -> Console:
    """rich's console, made when a command prints (importing rich costs ~0.1 s that --help does not need)."""
    from rich.console import Console

    return Console()


@contextmanager
def _api(url: str, key: str | None = None) -> Iterator[Client]:
    try:
        yield Client(url, key=key)
    except ApiError as exc:
        typer.echo(f"beamtune: error: {exc}", err=True)
        raise typer.Exit(2) from None


def _params(values: list[str]) -> dict[str, Any]:
    """KEY=VALUE pairs; values are JSON where they parse (numbers, booleans, lists), else strings."""
    out: dict[str, Any] = {}
    for item in values:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise typer.BadParameter(f"'{item}' is not KEY=VALUE", param_hint="--param")
        try:
            out[key] = json.loads(raw)
        except ValueError:
            out[key] = raw
    return out


def _follow(client: Client, run: dict[str, Any]) -> dict[str, Any]:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    total = max(1, int(run["budget"]))
    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn()) as bar:
        task = bar.add_task(f"run {run['id']} {run['kind']}", total=total)

        def update(current: dict[str, Any]) -> None:
            p = current.get("progress") or {}
            done = p.get("steps", p.get("machine_steps", 0))
            bar.update(task, completed=min(int(done), total), description=f"run {current['id']} {current['status']}")

        return client.wait_run(run["id"], on_update=update)


def _intensity_line(run: dict[str, Any]) -> str | None:
    """A correction's numbers beside its outcome: the intensity before and after, and what it cost."""
    m = run.get("metrics") or {}
    init, final = m.get("initial_intensity"), m.get("final_intensity")
    if run["kind"] != "correct" or init is None or final is None:
        return None
    return f"{init:.3f} -> {final:.3f} ({m.get('writes')} writes, {m.get('readings')} readings)"


def _when(value: str | None) -> dt.datetime | None:
    return dt.datetime.fromisoformat(value) if value else None


def run_summary(run: dict[str, Any]) -> list[str]:
    """A run for a person: what, where, outcome, progress, times, policies and the error, one fact a line."""
    by = f" (by {run['created_by']})" if run.get("created_by") else ""
    lines = [f"run {run['id']}: {run['kind']} {run['algorithm']} on {run['machine']} — {run['status']}{by}"]
    if run.get("outcome"):  # the server's words (service.runs.read.outcome): one way to say it
        lines.append(f"  outcome:  {run['outcome']}")
    if run.get("queued_behind"):
        lines.append(f"  waiting:  {run['queued_behind']['text']}")
    intensity = _intensity_line(run)
    if intensity:
        lines.append(f"  intensity: {intensity}")
    lines.append(f"  progress: {run_progress(run)}")
    created, started, finished = (_when(run.get(k)) for k in ("created_at", "started_at", "finished_at"))
    times = [f"created {created:%Y-%m-%d %H:%M:%S}"] if created else []
    if started:
        times.append(f"started {started:%H:%M:%S}")
    if finished:
        times.append(f"finished {finished:%H:%M:%S}")
        if started:
            times.append(f"took {(finished - started).total_seconds():.1f} s")
    if times:
        lines.append("  times:    " + ", ".join(times))
    for label, key in (("policy", "policy_id"), ("made policy", "result_policy_id"), ("dataset", "dataset_id"),
                       ("schedule", "schedule_id")):
        if run.get(key) is not None:
            lines.append(f"  {label + ':':<9} {run[key]}")
    if run.get("params"):
        lines.append("  params:   " + ", ".join(f"{k}={json.dumps(v)}" for k, v in sorted(run["params"].items())))
    if run.get("error"):
        lines.append(f"  error:    {run['error']}")
    return lines


def _show_run(run: dict[str, Any], as_json: bool) -> None:
    if as_json:
        typer.echo(json.dumps(run))
        return
    for line in run_summary(run):
        typer.echo(line)


def _submit(url: str, key: str | None, fields: dict[str, Any], wait: bool, as_json: bool) -> None:
    """POST /runs with the body the API takes (service.runs.requests.RunCreate), checked here first: a field
    the kind does not take is one line and exit code 2 before anything is sent."""
    from pydantic import ValidationError

    from service.runs.requests import RunCreate, RunSpecError

    try:
        body = RunCreate.model_validate({k: v for k, v in fields.items() if v is not None})
        body.request()
    except ValidationError as exc:
        error = exc.errors()[0]
        typer.echo(f"beamtune: error: {'.'.join(map(str, error['loc']))}: {error['msg']}", err=True)
        raise typer.Exit(2) from None
    except RunSpecError as exc:
        typer.echo(f"beamtune: error: {exc}", err=True)
        raise typer.Exit(2) from None
    with _api(url, key) as client:
        run = client.json("POST", "/runs", json=body.model_dump(mode="json", exclude_unset=True))
        if wait:
            run = _follow(client, run) if not as_json else client.wait_run(run["id"])
    _show_run(run, as_json)
    if wait and run["status"] != "succeeded":
        raise typer.Exit(1)


@app.command()
def train(
    machine: Annotated[str, typer.Argument(help="Machine name.")],
    algorithm: Annotated[str, typer.Option("--algorithm", "-a", help="e.g. naf2")] = "naf2",
    budget: Annotated[int | None, typer.Option(min=1, help="Real training steps.")] = None,
    param: Annotated[list[str] | None, typer.Option("--param", "-p", help="KEY=VALUE of the algorithm config.")] = None,
    dataset: Annotated[int | None, typer.Option(help="Train offline on this dataset id.")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of the agent and of the machine's random starts.")] = None,
    verify_episodes: Annotated[int | None, typer.Option(
        min=0, help="Episodes of the closing verification on the machine (default 20; 0: none).")] = None,
    target: Annotated[float | None, typer.Option(
        min=0, max=1, help="Success rate the closing verification must reach (default 1.0).")] = None,
    warm_start: Annotated[str | None, typer.Option(
        "--warm-start", help="'none' (from scratch), 'data' (the machine's stored transitions, fresh weights) or "
                             "'data+policy' (and the active policy's weights, fine-tuned).")] = None,
    stored_data_last: Annotated[int | None, typer.Option(
        "--stored-data-last", min=1, help="With --warm-start data or data+policy: only the most recent N stored "
                                          "transitions.")] = None,
    wait: Wait = False,
    as_json: AsJson = False,
    url: Url = DEFAULT_URL,
    api_key: ApiKey = None,
) -> None:
    """Start a training run (online on the machine, or offline on a dataset). It ends 'succeeded' when its
    closing verification reaches the target, 'not_reached' when it does not."""
    if warm_start is not None:
        from service.runs.requests import WARM_STARTS

        if warm_start not in WARM_STARTS:
            raise typer.BadParameter(f"'{warm_start}' is not one of {', '.join(WARM_STARTS)}",
                                     param_hint="--warm-start")
    _submit(url, api_key, {"kind": "train", "machine": machine, "algorithm": algorithm, "budget": budget,
                           "params": _params(param or []), "dataset": dataset, "seed": seed,
                           "verify_episodes": verify_episodes, "target_success_rate": target,
                           "warm_start": warm_start, "stored_data_last": stored_data_last}, wait, as_json)


@app.command()
def verify(
    machine: Annotated[str, typer.Argument(help="Machine name.")],
    policy: Annotated[int | None, typer.Option(help="Policy id (default: the active one).")] = None,
    episodes: Annotated[int | None, typer.Option(min=1, help="Episodes from seeded starts (default 20).")] = None,
    target: Annotated[float | None, typer.Option(
        min=0, max=1, help="Success rate that makes the run 'succeeded' (default 1.0).")] = None,
    wait: Wait = False,
    as_json: AsJson = False,
    url: Url = DEFAULT_URL,
    api_key: ApiKey = None,
) -> None:
    """Verify a policy on the machine (success rate and mean episode length)."""
    _submit(url, api_key, {"kind": "verify", "machine": machine, "policy": policy, "budget": episodes,
                           "target_success_rate": target}, wait, as_json)


@app.command()
def runs(
    run_id: Annotated[int | None, typer.Argument(help="Show one run.")] = None,
    kind: Annotated[str | None, typer.Option(help="Only runs of this kind: train, verify or correct.")] = None,
    machine: Annotated[str | None, typer.Option(help="Only runs on this machine.")] = None,
    status: Annotated[str | None, typer.Option(
        help="Only runs in this status: queued, running, paused, succeeded, not_reached, not_verified, failed, "
             "cancelled.")] = None,
    limit: Annotated[int, typer.Option(min=1, max=1000, help="At most this many runs, newest first.")] = 20,
    cancel: Annotated[bool, typer.Option("--cancel", help="Cancel RUN_ID.")] = False,
    resume: Annotated[bool, typer.Option("--resume", help="Resume RUN_ID (failed or cancelled training).")] = False,
    as_json: AsJson = False,
    url: Url = DEFAULT_URL,
    api_key: ApiKey = None,
) -> None:
    """List runs, show one, or cancel / resume one."""
    with _api(url, api_key) as client:
        if run_id is not None:
            action = "cancel" if cancel else "resume" if resume else None
            run = client.json("POST", f"/runs/{run_id}/{action}") if action else client.json("GET", f"/runs/{run_id}")
            _show_run(run, as_json)
            return
        if cancel or resume:
            raise typer.BadParameter("--cancel and --resume need a RUN_ID")
        query = {k: v for k, v in {"kind": kind, "machine": machine, "status": status, "limit": limit}.items() if v}
        page = client.json("GET", "/runs", params=query)
    if as_json:
        typer.echo(json.dumps(page))
        return
    from rich.markup import escape
    from rich.table import Table

    table = Table("id", "kind", "machine", "algorithm", "status", "progress", "outcome", "created",
                  title=f"{page['total']} runs")
    for r in page["items"]:
        outcome = r.get("outcome") or (r["queued_behind"]["text"] if r.get("queued_behind") else "")
        style = TONE_STYLE.get(r.get("outcome_tone") or "", "")
        table.add_row(str(r["id"]), r["kind"], r["machine"], r["algorithm"], r["status"], run_progress(r),
                      f"[{style}]{escape(outcome)}[/]" if style else escape(outcome), r["created_at"][:19])
    console().print(table)


@app.command()
def policies(
    machine: Annotated[str | None, typer.Option(help="Only this machine's policies.")] = None,
    limit: Annotated[int, typer.Option(min=1, max=1000, help="At most this many policies, newest first.")] = 20,
    as_json: AsJson = False,
    url: Url = DEFAULT_URL,
    api_key: ApiKey = None,
) -> None:
    """List stored policies and their verification metrics."""
    with _api(url, api_key) as client:
        query = {k: v for k, v in {"machine": machine, "limit": limit}.items() if v}
        page = client.json("GET", "/policies", params=query)
    if as_json:
        typer.echo(json.dumps(page))
        return
    from rich.table import Table

    # one figure: the verification run that the promotion rule judges by (the training's own closing check is
    # not counted, and is not shown beside it)
    table = Table("id", "machine", "algorithm", "kind", "steps", "active", "verified (promotable)",
                  "success of that run", "verification run")
    for p in page["items"]:
        v = p.get("verification") or {}
        active = "yes" if p["active"] else ""
        rate = v.get("success_rate")
        table.add_row(str(p["id"]), p["machine"], p["algorithm"], p["kind"], str(p["steps"]), active,
                      _verified(v or None), "" if rate is None else f"{rate:.2f}",
                      "" if v.get("run") is None else str(v["run"]))
    console().print(table)


def _verified(verification: dict[str, Any] | None) -> str:
    """The rule that `promote` applies, from the server: 'yes (20/20 confirmed in one run)', 'no (5/20 ...)'."""
    if not verification:
        return ""
    head = "[green]yes[/]" if verification["verified"] else "[yellow]no[/]"
    return f"{head} ({verification['confirmed']}/{verification['needed']} confirmed in one run)"


@app.command()
def promote(
    machine: Annotated[str, typer.Argument(help="Machine name.")],
    policy: Annotated[int, typer.Argument(help="Policy id to make active.")],
    force: Annotated[bool, typer.Option(
        "--force", help="Promote it even if it is not verified (admin; audited as a forced promotion).")] = False,
    url: Url = DEFAULT_URL,
    api_key: ApiKey = None,
) -> None:
    """Make a policy the machine's active policy (admin key). Only a verified policy is promoted unless
    --force: the refusal (exit 2) says how many confirmed verification episodes it has and needs."""
    body: dict[str, Any] = {"policy": policy} | ({"force": True} if force else {})
    try:
        result = Client(url, key=api_key).json("POST", f"/machines/{machine}/active-policy", json=body)
    except ApiError as exc:
        hint = "; --force promotes it anyway" if exc.status == 409 else ""
        typer.echo(f"beamtune: error: {exc.detail if exc.status == 409 else exc}{hint}", err=True)
        raise typer.Exit(2) from None
    verification = result.get("verification") or {}
    typer.echo(f"policy {result['id']} is now active on {result['machine']}"
               + (f" ({verification['text']})" if verification.get("text") else ""))


@app.command("import")
def import_(
    path: Annotated[Path, typer.Argument(exists=True, dir_okay=False, help=".pkl (FERMI), .npz or .csv")],
    name: Annotated[str | None, typer.Option(help="Dataset name (default: the file name).")] = None,
    machine: Annotated[str | None, typer.Option(help="Machine the data was taken on (checks its width).")] = None,
    as_json: AsJson = False,
    url: Url = DEFAULT_URL,
    api_key: ApiKey = None,
) -> None:
    """Upload a replay buffer as a dataset."""
    with _api(url, api_key) as client, path.open("rb") as f:
        form = {k: v for k, v in {"name": name, "machine": machine}.items() if v}
        dataset = client.json("POST", "/datasets", files={"file": (path.name, f)}, data=form)
    if as_json:
        typer.echo(json.dumps(dataset))
    else:
        typer.echo(f"dataset {dataset['id']} '{dataset['name']}': {dataset['n_transitions']} transitions")


@app.command()
def export(
    out: Annotated[Path, typer.Argument(help="Output file: .npz or .csv")],
    dataset: Annotated[int | None, typer.Option(help="Dataset id.")] = None,
    run: Annotated[int | None, typer.Option(help="Run id (CSV only).")] = None,
    url: Url = DEFAULT_URL,
    api_key: ApiKey = None,
) -> None:
    """Export a dataset (CSV or .npz) or a run's transitions (CSV)."""
    fmt = out.suffix.lstrip(".").lower()
    if fmt not in ("csv", "npz"):
        raise typer.BadParameter("the output file must end in .csv or .npz", param_hint="OUT")
    if (dataset is None) == (run is None):
        raise typer.BadParameter("give exactly one of --dataset and --run")
    with _api(url, api_key) as client:
        if dataset is not None:
            response = client.request("GET", f"/datasets/{dataset}/export", params={"format": fmt})
        else:
            if fmt != "csv":
                raise typer.BadParameter("run transitions export as .csv", param_hint="OUT")
            response = client.request("GET", f"/runs/{run}/transitions", params={"format": "csv"})
    out.write_bytes(response.content)
    typer.echo(f"wrote {out} ({len(response.content)} bytes)")


@app.command()
def fault(
    machine: Annotated[str, typer.Argument(help="A simulated machine (fermi_sim or fermi_twin backend).")],
    kind: Annotated[str, typer.Argument(help="'setting': put the machine at another setting; 'beam-loss': "
                                             "knock the beam off.")],
    seed: Annotated[int | None, typer.Option(help="setting: a seeded uniform setting in the window.")] = None,
    state: Annotated[str | None, typer.Option(help="setting: this normalised setting, e.g. 0.1,0.9,0.5,0.5.")] = None,
    events: Annotated[int, typer.Option(min=1, help="beam-loss: writes or beam polls without beam.")] = 5,
    as_json: AsJson = False,
    url: Url = DEFAULT_URL,
    api_key: ApiKey = None,
) -> None:
    """Inject a fault into a simulated machine, audited under your key: the demo's and benchmarks' way to
    detune a machine (a correction itself never moves it before its first step)."""
    kinds = {"setting": "setting", "beam-loss": "beam_loss", "beam_loss": "beam_loss"}
    if kind not in kinds:
        raise typer.BadParameter("'setting' or 'beam-loss'", param_hint="KIND")
    body: dict[str, Any] = {"kind": kinds[kind], "events": events, "seed": seed}
    if state is not None:
        try:
            body["state"] = [float(v) for v in state.split(",")]
        except ValueError:
            raise typer.BadParameter("comma-separated numbers in [0, 1]", param_hint="--state") from None
    with _api(url, api_key) as client:
        result = client.json("POST", f"/machines/{machine}/faults", json=body)
    if as_json:
        typer.echo(json.dumps(result))
    elif result["kind"] == "beam_loss":
        typer.echo(f"{machine}: beam off for {result['events']} writes or polls")
    else:
        typer.echo(f"{machine}: moved from {result['old_raw']} to {result['new_raw']} (state {result['state']})")
