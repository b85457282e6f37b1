"""Creating runs: a typed request checked against the database and the machines file, then stored
and handed to the queue. The API, the CLI, the scheduler and the benches all come through here.

Each kind's rules are one function (`_train`, `_verify`, `_correct`, chosen by the request's type);
what they return is the run row's fields, its options filled in (service.runs.requests).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import singledispatch
from typing import Any

from pydantic import ValidationError
from sqlalchemy import select, update
from sqlalchemy.orm import Session

from agents.optimizers import DEFAULT_METHOD, OPTIMIZERS
from agents.registry import ALGORITHMS, config_class
from machine_interface.errors import ConfigError
from machine_interface.suggest import config_error, unknown_name
from service.db.models import ACTIVE_STATUSES, Dataset, Run, RunStatus, utcnow
from service.db.models import Policy as PolicyRow
from service.runs.dispatch import Dispatcher
from service.runs.line import uses_machine
from service.runs.requests import (
    DEFAULT_BUDGET,
    CorrectRun,
    RunSpecError,
    TrainRun,
    VerifyRun,
)
from service.settings import Settings, known_machines
from service.store import active_policy, dataset_width


@dataclass(frozen=True)
class _Context:
    session: Session
    machine: str
    actuators: int


@dataclass(frozen=True)
class _RowFields:
    algorithm: str
    options: dict[str, Any]
    params: dict[str, Any]
    dataset_id: int | None = None
    policy_id: int | None = None


def create_run(session: Session, settings: Settings, request: TrainRun | VerifyRun | CorrectRun, *,
               created_by: str | None = None, schedule_id: int | None = None) -> Run:
    """Check `request` and add the queued run to `session` (the caller commits and enqueues: `submit`)."""
    try:
        machines = known_machines(settings)
    except ConfigError as exc:
        raise RunSpecError(("body", "machine"), str(exc)) from None
    if request.machine not in machines:
        raise RunSpecError(("body", "machine"), unknown_name("machine", request.machine, machines))
    context = _Context(session, request.machine, len(machines[request.machine].reference))
    fields = _checked(request, context)
    run = Run(kind=request.kind, machine=request.machine, algorithm=fields.algorithm,
              budget=request.budget or DEFAULT_BUDGET[request.kind], params=fields.params, options=fields.options,
              dataset_id=fields.dataset_id, policy_id=fields.policy_id, created_by=created_by,
              schedule_id=schedule_id)
    session.add(run)
    session.flush()
    return run


@singledispatch
def _checked(request: Any, context: _Context) -> _RowFields:
    raise TypeError(f"not a run request: {type(request).__name__}")


@_checked.register
def _train(request: TrainRun, context: _Context) -> _RowFields:
    """An algorithm with valid params; a dataset of the machine's width (offline), or a warm start from the
    machine's store (its active policy pinned now for 'data+policy')."""
    session, machine = context.session, context.machine
    if request.dataset is not None:
        if session.get(Dataset, request.dataset) is None:
            raise RunSpecError(("body", "dataset"), f"no dataset with id {request.dataset}")
        _check_dataset_fits(session, request.dataset, machine, context.actuators)
    params = validate_params(request.algorithm, request.params, actuators=context.actuators)
    pinned: int | None = None
    if request.warm_start is not None:
        if request.dataset is not None:
            raise RunSpecError(("body", "warm_start"), "an offline training on a dataset does not start from the store")
        if request.warm_start == "data+policy":
            row = active_policy(session, machine)
            if row is None:
                raise RunSpecError(("body", "warm_start"), f"machine '{machine}' has no active policy to start from")
            if row.algorithm != request.algorithm:
                raise RunSpecError(("body", "warm_start"), f"the active policy of '{machine}' is {row.algorithm} "
                                                           f"(policy {row.id}), not {request.algorithm}")
            pinned = row.id
    if request.stored_data_last is not None and request.warm_start in (None, "none"):
        raise RunSpecError(("body", "stored_data_last"), "only a training from stored data (warm_start 'data' "
                                                         "or 'data+policy') keeps the recent part of it")
    return _RowFields(algorithm=request.algorithm, params=params, dataset_id=request.dataset,
                      options=request.options(warm_start_policy=pinned).stored())


@_checked.register
def _verify(request: VerifyRun, context: _Context) -> _RowFields:
    """The given policy of this machine, or the machine's active one."""
    row = _policy_of(context, request.policy) if request.policy is not None else active_policy(
        context.session, context.machine)
    if row is None:
        raise RunSpecError(("body", "policy"), f"machine '{context.machine}' has no active policy; give a policy id")
    return _RowFields(algorithm=row.algorithm, params={}, policy_id=row.id, options=request.options().stored())


@_checked.register
def _correct(request: CorrectRun, context: _Context) -> _RowFields:
    """A known optimiser (default: the default method), or a policy: the given one or the active one."""
    if request.policy is not None:
        if request.algorithm not in (None, "policy"):
            raise RunSpecError(("body", "algorithm"), "give either a policy or an optimiser, not both")
        _policy_of(context, request.policy)
    algorithm = "policy" if request.policy is not None else request.algorithm or DEFAULT_METHOD
    if algorithm == "policy" and request.policy is None and active_policy(context.session, context.machine) is None:
        raise RunSpecError(("body", "policy"), f"machine '{context.machine}' has no active policy")
    if algorithm != "policy" and algorithm not in OPTIMIZERS:
        known = ", ".join(OPTIMIZERS)
        raise RunSpecError(("body", "algorithm"), f"unknown optimiser '{algorithm}'; one of {known} or 'policy'")
    return _RowFields(algorithm=algorithm, params={}, policy_id=request.policy, options=request.options().stored())


def _policy_of(context: _Context, policy_id: int) -> PolicyRow:
    row = context.session.get(PolicyRow, policy_id)
    if row is None:
        raise RunSpecError(("body", "policy"), f"no policy with id {policy_id}")
    if row.machine != context.machine:
        raise RunSpecError(("body", "policy"), f"policy {policy_id} belongs to machine '{row.machine}'")
    return row


def validate_params(algorithm: str, params: dict[str, Any], actuators: int | None = None) -> dict[str, Any]:
    """The algorithm's config validates the params as a whole (its cross-field checks and its memory bound, sized
    for the machine's `actuators` when known), before any run exists; the first bad field is named in the error."""
    if algorithm not in ALGORITHMS:
        known = ", ".join(sorted(ALGORITHMS)) or "none installed"
        raise RunSpecError(("body", "algorithm"), f"unknown algorithm '{algorithm}'; known: {known}")
    model = config_class(algorithm)
    try:
        config = model.model_validate(params, context={"actuators": actuators} if actuators else None)
    except ValidationError as exc:
        loc, msg = config_error(model, exc.errors())
        raise RunSpecError(("body", "params", *loc), msg) from None
    # Stored as JSON: PostgreSQL's JSON type refuses NaN and Infinity (a 500 after validation), whichever
    # config let them through (the built-in agents' configs refuse them themselves).
    where = _non_finite(config.model_dump(exclude_unset=True))
    if where is not None:
        raise RunSpecError(("body", "params", *where), "must be a finite number")
    dumped: dict[str, Any] = config.model_dump(mode="json", exclude_unset=True)
    return dumped


def _non_finite(value: Any, path: tuple[str | int, ...] = ()) -> tuple[str | int, ...] | None:
    """The path of the first NaN or infinite float in nested dicts and lists, or None."""
    if isinstance(value, float):
        return None if math.isfinite(value) else path
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list | tuple) else ()
    for key, item in items:
        found = _non_finite(item, (*path, key))
        if found is not None:
            return found
    return None


def _check_dataset_fits(session: Session, dataset_id: int, machine: str, actuators: int) -> None:
    """Offline training on a dataset of another width would fail in the job: refuse it here."""
    width = dataset_width(session, dataset_id)
    if width is None:
        raise RunSpecError(("body", "dataset"), f"dataset {dataset_id} holds no transitions")
    if width != (actuators, actuators):
        raise RunSpecError(("body", "dataset"), f"dataset {dataset_id} has {width[0]} observation and {width[1]} "
                                                f"action values per transition; machine '{machine}' has "
                                                f"{actuators} actuators")


class QueueUnavailable(RuntimeError):
    """The run could not be handed to the queue; it was ended as failed so that it blocks nothing."""


def submit(session: Session, dispatcher: Dispatcher, run: Run) -> Run:
    """Commit the run, then hand its id to the queue (the row exists before any worker looks).

    Either both happen or the run ends `failed` at once with the reason (and the caller answers
    503): a queued row that no worker will ever see would block its machine for ever. A
    process that dies between the commit and the enqueue leaves a queued run that the
    reconciler (`service.runs.reconcile.reconcile_queued`) enqueues again."""
    session.commit()
    try:
        dispatcher.enqueue(run)
    except Exception as exc:
        reason = f"the run could not be queued ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"
        session.rollback()
        session.execute(update(Run).where(Run.id == run.id, Run.status == RunStatus.QUEUED).values(
            status=RunStatus.FAILED, error=reason, finished_at=utcnow()))
        session.commit()
        session.refresh(run)
        raise QueueUnavailable(f"{reason}; nothing was started, try again when the queue is back") from None
    return run


def machine_busy(session: Session, machine: str) -> Run | None:
    """The run that drives (or waits for) `machine` now, if any."""
    runs = session.scalars(
        select(Run).where(Run.machine == machine, Run.status.in_(ACTIVE_STATUSES)).order_by(Run.id)
    ).all()
    return next((run for run in runs if uses_machine(run)), None)
