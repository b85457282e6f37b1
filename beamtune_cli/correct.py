"""`beamtune correct NAME`: one correction through the service, or in-process with --local; the
control-room button in one line.

Only typer is imported at module level: numpy, the agents and SQLAlchemy come with --local, so
`beamtune correct --help` and a correction through the API start quickly.
"""

from __future__ import annotations

import getpass
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from beamtune_cli.app import app, machines_path
from beamtune_cli.client_commands import ApiKey, console
from service.client import DEFAULT_URL, ApiError, correct_via_api

if TYPE_CHECKING:
    from agents.correction import CorrectionResult
    from machine_interface.env import MachineEnv
    from machine_interface.safety import SafeMachine
    from service.settings import Settings

# agents.optimizers.OPTIMIZERS and DEFAULT_METHOD, spelt out so that help and validation need no numpy or
# SciPy import (tests/test_cli.py checks they agree).
OPTIMIZER_NAMES: tuple[str, ...] = ("cobyla", "nelder-mead", "powell", "peak-model")
DEFAULT_OPTIMIZER = "peak-model"
BUSY_EXIT_CODE = 3
ONLY_WRITER_FLAG = "--no-lock-i-am-the-only-writer"


def result_json(result: CorrectionResult) -> dict[str, Any]:
    """The keys every form of `correct --json` prints (local and, later, through the API).

    `success` is true only for a confirmed success (or, with the success rule off, a single
    reading above the threshold: `success_rule` says which); `writes` and `readings` are the
    machine time of the correction."""
    data = result.to_dict()
    data["trace"] = [{"step": s.step, "state": s.state, "intensity": s.intensity} for s in result.trace]
    return data


def print_result(result: CorrectionResult) -> None:
    text = result.summary
    colour = "green" if result.success else "red"
    console().print(
        f"{result.method}: [{colour}]{text}[/] after {result.steps} steps ({result.writes} writes, "
        f"{result.readings} readings), intensity {result.initial_intensity:.3f} -> {result.final_intensity:.3f}"
        f" (best {result.best_intensity:.3f})"
    )


@app.command()
def correct(
    ctx: typer.Context,
    machine: str = typer.Argument(..., help="Machine name from the machines file, e.g. fermi-sim."),
    local: bool = typer.Option(False, "--local", help="Run in this process, without a server."),
    optimizer: str | None = typer.Option(
        None, "--optimizer", help=f"One of: {', '.join(OPTIMIZER_NAMES)} (default {DEFAULT_OPTIMIZER}). Through the "
        "API the default is the active policy."
    ),
    policy: int | None = typer.Option(None, "--policy", help="Policy id to correct with (API only)."),
    max_steps: int = typer.Option(100, "--max-steps", min=1, help="Maximal machine evaluations."),
    hand_over_after: int | None = typer.Option(
        None, "--hand-over-after", min=0, help="Through the API, a policy's correction: if the policy has not "
        "confirmed a success after this many steps, the default optimiser goes on for the rest of --max-steps "
        "(the API's default: 10; 0: the policy for all of them)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the optimiser's restarts."),
    detune: int | None = typer.Option(
        None, "--detune", help="--local on a simulator without a service: first put it at the setting this seed "
        "draws (a fault injection; with a service use `beamtune fault NAME setting --seed N`)."),
    queue: bool = typer.Option(
        False, "--queue", help="Through the API, on a busy machine: wait behind the run that holds it (without "
        f"--queue or --preempt a busy machine is refused with exit code {BUSY_EXIT_CODE})."),
    preempt: bool = typer.Option(
        False, "--preempt", help="Through the API, on a machine that is training: pause the training at its next "
        "step, correct, then let it resume (operator key; the correction's steps are not learned from)."),
    wait: bool = typer.Option(False, "--wait", help="Through the API: block with a live progress bar until done "
                              "(while queued it says behind which run)."),
    url: str = typer.Option(DEFAULT_URL, "--url", envvar="BEAMTUNE_URL", help="Beamtune API base URL."),
    api_key: ApiKey = None,
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
    only_writer: bool = typer.Option(
        False, ONLY_WRITER_FLAG, help="--local on a real machine with no service database configured: write "
        "without the one-writer lock (refused otherwise). Every step's read-back must then be this process's own "
        "command within the machine's read-back tolerance, or the correction stops where the machine is. "
        "Ignored beside a service database: the correction takes the lock there."),
) -> None:
    """Correct a machine from its present setting: through the service, or in-process with --local."""
    if optimizer is not None and optimizer not in OPTIMIZER_NAMES:
        raise typer.BadParameter(f"unknown optimiser '{optimizer}'; choose one of {', '.join(OPTIMIZER_NAMES)}")
    if queue and preempt:
        raise typer.BadParameter("give --queue (wait behind the run) or --preempt (pause it), not both")
    if not local:
        _correct_via_service(url, api_key, machine, optimizer, policy, max_steps, seed, wait, as_json,
                             queue=queue, preempt=preempt, hand_over_after=hand_over_after)
        return
    if policy is not None:
        raise typer.BadParameter("--policy needs the service (policies live in its database)", param_hint="--policy")
    if hand_over_after is not None:
        raise typer.BadParameter("only through the service (a policy's correction)",
                                 param_hint="--hand-over-after")
    import numpy as np
    from rich.table import Table

    from agents.correction import CorrectionStep
    from agents.optimizers import correct_with_optimizer
    from machine_interface.config import get_machine_config, make_env
    from machine_interface.errors import MovedFromOutside
    from service.machine_state import is_simulated
    from service.settings import get_settings

    config = get_machine_config(machine, machines_path(ctx))
    settings = get_settings()
    if service_database_exists(settings.database_url):
        if detune is not None:
            raise typer.BadParameter("beside a service the machine is shared: inject the fault with "
                                     f"`beamtune fault {machine} setting --seed {detune}`", param_hint="--detune")
        # A service may drive this machine: take its lock and fencing token like any run, or wait for them.
        _correct_as_a_run(settings.model_copy(update={"machines": machines_path(ctx) or settings.machines}),
                          machine, optimizer or DEFAULT_OPTIMIZER, max_steps, seed, as_json)
        return
    if not is_simulated(config) and not only_writer:
        typer.echo(unlocked_refusal(machine, config.backend), err=True)
        raise typer.Exit(2)
    env = make_env(config)
    if not is_simulated(config):
        strict_readbacks(env.machine)
    try:
        if detune is not None:
            # An explicit fault, not part of the correction: the simulator starts at a seeded random setting.
            detune_simulator(env, detune)
        table = Table("step", "state (normalised)", "intensity")

        def show(step: CorrectionStep) -> None:
            if not as_json:
                state = np.array2string(np.asarray(step.state), precision=3)
                table.add_row(str(step.step), state, f"{step.intensity:.4f}")

        try:
            result = correct_with_optimizer(env, optimizer or DEFAULT_OPTIMIZER, max_evals=max_steps, seed=seed,
                                            on_step=show)
        except MovedFromOutside as exc:
            typer.echo(f"beamtune: error: {exc}; the correction stopped and left the machine where it is "
                       f"({env.machine.writes} writes of its own)", err=True)
            raise typer.Exit(2) from None
    finally:
        env.machine.close()
    if as_json:
        typer.echo(json.dumps(result_json(result)))
    else:
        console().print(table)
        print_result(result)
    if not result.success:
        raise typer.Exit(1)


def unlocked_refusal(machine: str, backend: str) -> str:
    """One line: why `--local` does not write a real machine without a service database, and the two ways on."""
    return (f"beamtune: error: '{machine}' is a real machine ({backend}) and no service database is configured, so "
            "--local would write it without the one-writer lock; set BEAMTUNE_DATABASE_URL to the service's "
            f"database (the correction then takes the lock), or pass {ONLY_WRITER_FLAG} if nothing else writes it")


def strict_readbacks(machine: SafeMachine) -> None:
    """Without the lock the read-back check is the only guard against another writer: a read-back may differ from
    this process's recent commands by the machine's read-back tolerance only, not by the tenth of a step the
    safety layer allows a piezo still moving under the lock (machine_interface.safety: `moved_tolerance`)."""
    import numpy as np

    tolerance = machine.policy.readback_tolerance
    fraction = min(max(tolerance / float(np.max(machine.max_step)), 1e-12), 1.0)  # times max_step: <= tolerance
    machine.policy = machine.policy.model_copy(update={"moved_tolerance": fraction})


def detune_simulator(env: MachineEnv, seed: int) -> None:
    """Put a private simulator at a seeded uniform setting in its window, as if it had drifted there."""
    import numpy as np

    inner = env.machine.inner
    if not hasattr(inner, "inject_setting"):
        raise typer.BadParameter("--detune needs a simulated machine", param_hint="--detune")
    inner.inject_setting(env.window.to_raw(np.random.default_rng(seed).uniform(0.0, 1.0, len(env.window.reference))))
    env.machine.last_command = None  # the safety layer re-reads where the machine now is


def service_database_exists(url: str) -> bool:
    """Does a Beamtune service keep its state in `url`? (An SQLite file that is not there: no.)"""
    from sqlalchemy import make_url

    if url.startswith("sqlite"):
        path = make_url(url).database
        return path is not None and path not in ("", ":memory:") and Path(path).exists()
    return True


def _correct_as_a_run(settings: Settings, machine: str, optimizer: str, max_steps: int, seed: int,
                      as_json: bool) -> None:
    """`--local` beside a service: the correction is a run of the service's database, executed here by
    the service's own job code, so it takes the machine's lock and fencing token like any other run."""
    import numpy as np
    from rich.table import Table
    from sqlalchemy import update

    from agents.correction import CorrectionResult
    from service.db.engine import make_sessionmaker
    from service.db.migrate import DatabaseBehind, check_current
    from service.db.models import Run, RunStatus, utcnow
    from service.runs.create import create_run
    from service.runs.handlers import hand_on, handler_for
    from service.runs.lifecycle import engine_for, reap_stale_runs, run_claimed, worker_name
    from service.runs.line import claim_turn
    from service.runs.read import describe, queued_behind
    from service.runs.requests import CorrectRun, RunSpecError

    engine = engine_for(settings.database_url)
    try:
        check_current(engine)
    except DatabaseBehind as exc:
        typer.echo(f"beamtune: error: {exc}", err=True)
        raise typer.Exit(2) from None
    sessions = make_sessionmaker(engine)
    reap_stale_runs(sessions, settings.stale_after_s)  # a dead service's runs must not hold the machine for ever
    with sessions() as session:
        try:
            me = worker_name()
            request = CorrectRun(machine=machine, algorithm=optimizer, budget=max_steps, seed=seed, run_by=me)
            run = create_run(session, settings, request, created_by=f"cli --local ({getpass.getuser()})")
        except RunSpecError as exc:
            typer.echo(f"beamtune: error: {exc}", err=True)
            raise typer.Exit(2) from None
        session.commit()
        run_id = run.id
        ahead = queued_behind(session, run)
        behind = f"queued behind {describe(session, ahead)}" if ahead is not None else None
    if behind is not None and not as_json:
        console().print(f"waiting for the machine: {behind}")  # the API's words (queued_behind.text)
    # in the machine's line like any run (service.runs.line), claimed by this process only when its turn comes
    while (claim := claim_turn(engine, run_id, me, only=True)) is None:
        with sessions() as session:
            # alive: the reaper leaves a waiting run whose process still beats
            waited = session.execute(update(Run).where(Run.id == run_id, Run.status == RunStatus.QUEUED)
                                     .values(heartbeat_at=utcnow())).rowcount  # type: ignore[attr-defined]
            session.commit()
            if not waited:
                row = session.get_one(Run, run_id)
                typer.echo(f"beamtune: error: run {run_id} is {row.status} before its turn came", err=True)
                raise typer.Exit(2)
        time.sleep(0.2)
    status = run_claimed(claim, engine, settings, handler_for)
    hand_on(engine, settings, machine, None)
    with sessions() as session:
        row = session.get_one(Run, run_id)
        metrics, error = dict(row.metrics), row.error
    if status in (RunStatus.FAILED, RunStatus.CANCELLED):
        typer.echo(f"beamtune: error: run {run_id} {status}: {error}", err=True)
        raise typer.Exit(2)
    if as_json:
        typer.echo(json.dumps({**metrics, "run_id": run_id}))
    else:
        table = Table("step", "state (normalised)", "intensity")
        for step in metrics.get("trace", []):
            table.add_row(str(step["step"]), np.array2string(np.asarray(step["state"]), precision=3),
                          f"{step['intensity']:.4f}")
        console().print(table)
        print_result(CorrectionResult(**{k: v for k, v in metrics.items() if k not in ("safety", "trace")}))
        console().print(f"(run {run_id} of the service database: lock, fencing token and audit as any run)")
    if status != RunStatus.SUCCEEDED:
        raise typer.Exit(1)


def _correct_via_service(
    url: str, key: str | None, machine: str, optimizer: str | None, policy: int | None, max_steps: int, seed: int,
    wait: bool, as_json: bool, *, queue: bool, preempt: bool, hand_over_after: int | None = None,
) -> None:
    """The control-room button in one line: ask the API to correct now, optionally wait for it.

    A busy machine (409: its detail names the run in the way) is one line and exit code 3, so that a
    script can tell "busy" from a bad request."""
    def say(line: str) -> None:
        typer.echo(line, err=True)

    try:
        result = correct_via_api(url, machine, optimizer=optimizer, policy=policy, max_steps=max_steps, wait=wait,
                                 seed=seed, progress=wait and not as_json, key=key, queue=queue, preempt=preempt,
                                 on_queued=say, hand_over_after=hand_over_after)
    except ApiError as exc:
        if exc.status == 409:
            typer.echo(f"beamtune: error: {exc.detail}; --queue waits behind it, --preempt pauses a training",
                       err=True)
            raise typer.Exit(BUSY_EXIT_CODE) from None
        typer.echo(f"beamtune: error: {exc}", err=True)
        raise typer.Exit(2) from None
    if as_json:
        typer.echo(json.dumps(result))
    elif not wait:
        console().print(f"correction queued as run {result.get('run_id')} ({result.get('status')})")
    else:
        text = result.get("summary") or ("reached the target" if result.get("success") else "did not reach it")
        verdict = f"[green]{text}[/]" if result.get("success") else f"[red]{text} ({result.get('status')})[/]"
        console().print(
            f"run {result.get('run_id')} {result.get('method')}: {verdict} after {result.get('steps')} steps "
            f"({result.get('writes')} writes, {result.get('readings')} readings), intensity "
            f"{_num(result.get('initial_intensity'))} -> {_num(result.get('final_intensity'))}"
            + (f" ({result['error']})" if result.get("error") else "")
        )
    if wait and not result.get("success"):
        raise typer.Exit(1)


def _num(value: Any) -> str:
    return "-" if value is None else f"{float(value):.3f}"
