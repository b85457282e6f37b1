"""Runs: create (202 + id), list, get, episodes, transitions (JSON pages or CSV), cancel, resume."""

from __future__ import annotations

import time
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import PlainTextResponse
from sqlalchemy import func, select, update

from service.api.deps import AppState, PrincipalDep, SessionDep, StateDep
from service.api.errors import not_found
from service.api.schemas import DbId, EpisodeOut, Limit, Offset, Page, TransitionOut
from service.db.models import ACTIVE_STATUSES, Episode, Run, RunStatus, TransitionRow, utcnow
from service.runs.create import create_run, submit
from service.runs.requests import RunCreate, RunKind
from service.runs.view import RunOut, run_out
from service.store import load_transitions, to_csv, unpack

router = APIRouter(prefix="/runs", tags=["runs"])


def _get(session: Any, run_id: int) -> Run:
    run = session.get(Run, run_id)
    if run is None:
        raise not_found("run", run_id)
    assert isinstance(run, Run)
    return run


@router.post("", status_code=202)
def create(body: RunCreate, state: StateDep, session: SessionDep, principal: PrincipalDep) -> RunOut:
    run = create_run(session, state.settings, body.request(), created_by=principal.name)
    submit(session, state.dispatcher, run)
    return run_out(session, run)


@router.get("")
def list_runs(
    session: SessionDep,
    kind: RunKind | None = None,
    machine: str | None = None,
    status: RunStatus | None = None,
    limit: Limit = 50,
    offset: Offset = 0,
) -> Page[RunOut]:
    query = select(Run)
    if kind:
        query = query.where(Run.kind == kind)
    if machine:
        query = query.where(Run.machine == machine)
    if status:
        query = query.where(Run.status == status)
    total = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    rows = session.scalars(query.order_by(Run.id.desc()).limit(limit).offset(offset)).all()
    return Page[RunOut](items=[run_out(session, r) for r in rows], total=total, limit=limit, offset=offset)


@router.get("/{run_id}", response_model=RunOut)
async def get_run(run_id: DbId, state: StateDep) -> Response:
    """The status poll: answered from this process's shared answer while it is fresh (service.api.polled_views),
    else one primary-key read on a short-lived session in the thread pool."""
    body = state.views.get(("run", run_id))
    if body is None:
        read_at = time.monotonic()
        body = await run_in_threadpool(_run_json, state, run_id)
        state.views.put(("run", run_id), body, read_at)
    return Response(body, media_type="application/json")


def _run_json(state: AppState, run_id: int) -> bytes:
    with state.sessions() as session:
        return run_out(session, _get(session, run_id)).model_dump_json().encode()


@router.get("/{run_id}/episodes")
def episodes(run_id: DbId, session: SessionDep, limit: Limit = 100, offset: Offset = 0) -> Page[EpisodeOut]:
    _get(session, run_id)
    total = session.scalar(select(func.count()).where(Episode.run_id == run_id)) or 0
    rows = session.scalars(
        select(Episode).where(Episode.run_id == run_id).order_by(Episode.id).limit(limit).offset(offset)
    ).all()
    return Page[EpisodeOut](items=[EpisodeOut.model_validate(r) for r in rows], total=total, limit=limit, offset=offset)


def transition_out(row: TransitionRow) -> TransitionOut:
    return TransitionOut(
        id=row.id, run_id=row.run_id, episode_id=row.episode_id, dataset_id=row.dataset_id, step=row.step,
        obs=unpack(row.obs).tolist(), action=unpack(row.action).tolist(), reward=row.reward,
        next_obs=unpack(row.next_obs).tolist(), terminated=row.terminated, truncated=row.truncated,
        raw_actuators=unpack(row.raw_actuators).tolist() if row.raw_actuators is not None else None,
        intensity=row.intensity, shots=unpack(row.shots).tolist() if row.shots is not None else None,
        source=row.source, time=row.time,
    )


@router.get("/{run_id}/transitions", responses={200: {"content": {"text/csv": {}}}})
def transitions(
    run_id: DbId,
    state: StateDep,
    session: SessionDep,
    limit: Limit = 100,
    offset: Offset = 0,
    format: Annotated[str, Query(pattern="^(json|csv)$", description="csv: all of the run's transitions")] = "json",
) -> Any:
    _get(session, run_id)
    if format == "csv":
        body = to_csv(load_transitions(state.engine, run_ids=[run_id]))
        return PlainTextResponse(body, media_type="text/csv",
                                 headers={"Content-Disposition": f'attachment; filename="run-{run_id}.csv"'})
    total = session.scalar(select(func.count()).where(TransitionRow.run_id == run_id)) or 0
    query = select(TransitionRow).where(TransitionRow.run_id == run_id).order_by(TransitionRow.id)
    rows = session.scalars(query.limit(limit).offset(offset)).all()
    return Page[TransitionOut](items=[transition_out(r) for r in rows], total=total, limit=limit, offset=offset)


@router.post("/{run_id}/cancel", status_code=202)
def cancel(run_id: DbId, state: StateDep, session: SessionDep, _: PrincipalDep) -> RunOut:
    """Queued: cancelled at once. Running: the job stops before its next machine step."""
    run = _get(session, run_id)
    if run.status not in ACTIVE_STATUSES:
        raise HTTPException(409, detail=f"run {run_id} is {run.status}; only queued or running runs can be cancelled")
    session.execute(update(Run).where(Run.id == run_id).values(cancel_requested=True))
    session.execute(update(Run).where(Run.id == run_id, Run.status == RunStatus.QUEUED)
                    .values(status=RunStatus.CANCELLED, finished_at=utcnow()))
    session.commit()
    # after the commit: a poller that read the row before it must not put the old answer back
    state.views.forget(("run", run_id))
    session.refresh(run)
    return run_out(session, run)


@router.post("/{run_id}/resume", status_code=202)
def resume(run_id: DbId, state: StateDep, session: SessionDep, _: PrincipalDep) -> RunOut:
    """Continue a failed or cancelled training from its last checkpoint and its stored transitions."""
    run = _get(session, run_id)
    if run.kind != "train" or run.status not in (RunStatus.FAILED, RunStatus.CANCELLED):
        raise HTTPException(409, detail=f"only failed or cancelled training runs resume; run {run_id} is a "
                                        f"{run.status} {run.kind} run")
    run.status, run.cancel_requested, run.error, run.finished_at = RunStatus.QUEUED, False, None, None
    run.queued_at = utcnow()  # the end of its machine's line: behind what was asked for while it was stopped
    try:
        submit(session, state.dispatcher, run)
    finally:
        state.views.forget(("run", run_id))  # after the commit (submit's, queued or failed), as for a cancel
    return run_out(session, run)
