"""Which handler runs a run (one per kind, and for trainings one per way of starting), and
`execute_run`, the entry point: a ticket for a run, the claim of its machine's next run, the lifecycle
with the handler chosen, and the machine handed to the next in line."""

from __future__ import annotations

import logging

from sqlalchemy import Engine, select
from sqlalchemy.exc import DBAPIError

from service.db.engine import make_sessionmaker
from service.db.models import Run
from service.runs.correction import Correct
from service.runs.dispatch import Dispatcher, RQDispatcher
from service.runs.lifecycle import Handler, RunJob, engine_for, run_claimed, worker_name
from service.runs.line import Claim, claim_turn, first_in_line, uses_machine
from service.runs.requests import train_options
from service.runs.training import Resume, TrainFromStore, TrainOffline, TrainOnline
from service.runs.verification import Verify
from service.settings import Settings, get_settings
from service.store import latest_checkpoint

log = logging.getLogger("beamtune.jobs")


def handler_for(run: Run, job: RunJob) -> Handler:
    """verify, correct; a training on a dataset, one that ran before (a checkpoint or recorded steps), one
    from the machine's store (a `warm_start`, as a schedule's), or a fresh one."""
    if run.kind == "verify":
        return Verify()
    if run.kind == "correct":
        return Correct()
    if run.kind != "train":
        raise ValueError(f"unknown run kind '{run.kind}'")
    if run.dataset_id is not None:
        return TrainOffline()
    with job.sessions() as session:
        has_checkpoint = latest_checkpoint(session, run.id) is not None
    if has_checkpoint or job.recorded_steps() > 0:
        return Resume()
    if train_options(run).from_store:
        return TrainFromStore()
    return TrainOnline()


def execute_run(run_id: int, database_url: str | None = None, settings: Settings | None = None) -> str:
    """Take a ticket for run `run_id`: run whichever run of its machine's line is next (service.runs.line)
    to its end, and the next, for as long as one is next when the machine is let go. Returns the status of
    run `run_id` (its final one when this job ran it; `queued` when it was not its turn). RQ and embedded
    mode both call this.

    RQ workers read their settings from the environment; embedded mode passes the API's own (so a machines
    file given to the app is the one its jobs drive). A database that does not answer the claim leaves the
    line as it is: the ticket is spent, and the reconciler hands out another."""
    settings = settings or get_settings()
    if database_url:
        settings = settings.model_copy(update={"database_url": database_url})
    engine = engine_for(settings.database_url)
    me = worker_name()
    try:
        claim = claim_turn(engine, run_id, me)
    except DBAPIError as exc:
        log.warning("run %s: the database did not answer the claim (%s); left in line", run_id, type(exc).__name__)
        return "queued"
    if claim is None:
        with make_sessionmaker(engine)() as session:
            status = session.scalar(select(Run.status).where(Run.id == run_id))
        log.info("run %s: not its machine's turn, left in line (%s)", run_id, status)
        return str(status) if status is not None else "missing"
    ended: dict[int, str] = {}
    while claim is not None:  # the machine's line, for as long as a run is next when this worker frees it
        ended[claim.run_id] = run_claimed(claim, engine, settings, handler_for)
        claim = _claim_next(engine, claim.run_id, me)
    if run_id in ended:
        return ended[run_id]
    with make_sessionmaker(engine)() as session:
        return str(session.scalar(select(Run.status).where(Run.id == run_id)))


def _claim_next(engine: Engine, ended_run: int, worker: str) -> Claim | None:
    """The worker that let a machine go claims the next run in its line itself: no ticket to lose, and a
    run never waits for a free worker while this one is idle. Offline runs free no machine."""
    try:
        with make_sessionmaker(engine)() as session:
            run = session.get(Run, ended_run)
            turn = first_in_line(session, run.machine) if run is not None and uses_machine(run) else None
            turn_id = int(turn.id) if turn is not None else None
        return claim_turn(engine, turn_id, worker) if turn_id is not None else None
    except DBAPIError as exc:  # the next run keeps its place; the reconciler gives it a ticket
        log.warning("after run %s: the database did not answer the next claim (%s)", ended_run, type(exc).__name__)
        return None


def hand_on(engine: Engine, settings: Settings, machine: str, dispatcher: Dispatcher | None) -> int | None:
    """Give the next run in the machine's line a ticket (its id, or None). Best effort: a ticket lost
    here (the queue is down) is handed out again by the reconciler."""
    with make_sessionmaker(engine)() as session:
        turn = first_in_line(session, machine)
        if turn is None:
            return None
        try:
            if dispatcher is None:
                if not settings.redis_url:
                    return None  # no queue here (`correct --local` beside an embedded API): its reconciler hands on
                dispatcher = RQDispatcher(settings)
            dispatcher.enqueue(turn)
        except Exception as exc:
            log.warning("could not hand machine '%s' to run %s: %s", machine, turn.id, exc)
            return None
        return int(turn.id)
