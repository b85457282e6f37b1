"""Which handler runs a run (one per kind, and for trainings one per way of starting), and
`execute_run`, the entry point that gives the lifecycle that choice."""

from __future__ import annotations

import logging

from service.db.models import Run
from service.logs import job_context
from service.runs.correction import Correct
from service.runs.lifecycle import Handler, RunJob, engine_for, worker_name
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
    """Run one run to its end; returns its final status. RQ and embedded mode both call this.

    RQ workers read their settings from the environment; embedded mode passes the API's own
    (so a machines file given to the app is the one its jobs drive)."""
    settings = settings or get_settings()
    if database_url:
        settings = settings.model_copy(update={"database_url": database_url})
    engine = engine_for(settings.database_url)
    job = RunJob(run_id, engine, settings)
    with job.sessions() as session:
        row = session.get(Run, run_id)
        machine, kind = (row.machine, row.kind) if row is not None else (None, None)
    with job_context(run_id, machine):
        log.info("run started", extra={"kind": kind, "worker": worker_name()})
        status = job.execute(handler_for)
        log.info("run ended: %s", status, extra={"kind": kind, "status": status})
        return status
