"""Schedules: cron-driven re-training pipelines (train -> verify -> promote if verified and shown better than the
active policy on the same starts, service.promotion); creating and deleting one is audited."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Response
from sqlalchemy import select, update

from service.api.deps import PrincipalDep, SessionDep, StateDep
from service.api.errors import not_found
from service.api.schemas import DbId, ScheduleCreate, ScheduleOut
from service.db.models import Run, Schedule
from service.runs.create import validate_params
from service.runs.requests import RunSpecError, ScheduleOptions, TriggerRule
from service.scheduler import cron_problem, initial_due, schedule_problems
from service.settings import known_machines
from service.store import audit_event

router = APIRouter(prefix="/schedules", tags=["schedules"])


@router.post("", status_code=201)
def create(body: ScheduleCreate, state: StateDep, session: SessionDep, principal: PrincipalDep) -> ScheduleOut:
    problem = cron_problem(body.cron)
    if problem is not None:
        raise RunSpecError(("body", "cron"), problem)
    machines = known_machines(state.settings)
    if body.machine not in machines:
        raise RunSpecError(("body", "machine"), f"unknown machine '{body.machine}'")
    params = validate_params(body.algorithm, body.params, actuators=len(machines[body.machine].reference))
    if session.scalar(select(Schedule.id).where(Schedule.name == body.name)) is not None:
        raise HTTPException(409, detail=f"a schedule named '{body.name}' exists already")
    if body.stored_data_last is not None and body.warm_start == "none":
        raise RunSpecError(("body", "stored_data_last"), "warm_start 'none' uses no stored data")
    trigger = None if body.trigger_corrections is None or body.trigger_machine_time is None else TriggerRule(
        corrections=body.trigger_corrections, median_machine_time_above=body.trigger_machine_time)
    options = ScheduleOptions(verify_episodes=body.verify_episodes, warm_start=body.warm_start,
                              promotion_alpha=body.promotion_alpha, stored_data_last=body.stored_data_last,
                              seed=body.seed, trigger=trigger).stored()
    schedule = Schedule(
        name=body.name, machine=body.machine, cron=body.cron, algorithm=body.algorithm, budget=body.budget,
        params=params, options=options, enabled=body.enabled, next_due_at=initial_due(body.cron),
    )
    session.add(schedule)
    session.flush()
    audit_event(session, "schedule:create", who=principal.name, machine=body.machine, details={
        "schedule": schedule.id, "name": body.name, "cron": body.cron, "algorithm": body.algorithm,
        "budget": body.budget, "params": params, **options, "enabled": body.enabled})
    session.commit()
    return ScheduleOut.model_validate(schedule)


@router.get("")
def list_schedules(state: StateDep, session: SessionDep) -> list[ScheduleOut]:
    schedules = session.scalars(select(Schedule).order_by(Schedule.id)).all()
    problems = schedule_problems(state.settings, schedules)
    return [ScheduleOut.model_validate(s).model_copy(update={"problem": problems.get(s.id)}) for s in schedules]


@router.delete("/{schedule_id}", status_code=204)
def delete_schedule(schedule_id: DbId, session: SessionDep, principal: PrincipalDep) -> Response:
    schedule = session.get(Schedule, schedule_id)
    if schedule is None:
        raise not_found("schedule", schedule_id)
    audit_event(session, "schedule:delete", who=principal.name, machine=schedule.machine,
                details={"schedule": schedule.id, "name": schedule.name, "cron": schedule.cron})
    # its runs stay (history); they just no longer belong to a schedule, so no pipeline continues them
    session.execute(update(Run).where(Run.schedule_id == schedule_id).values(schedule_id=None))
    session.delete(schedule)
    session.commit()
    return Response(status_code=204)
