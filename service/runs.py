"""Creating runs: validation shared by the API, the CLI and the scheduler (no HTTP here)."""

from __future__ import annotations

import math
from typing import Any

from pydantic import ValidationError
from sqlalchemy import select, update
from sqlalchemy.orm import Session

from agents.optimizers import DEFAULT_METHOD, OPTIMIZERS
from agents.registry import ALGORITHMS, config_class
from machine_interface.config import load_machines
from machine_interface.errors import ConfigError
from machine_interface.suggest import config_error, unknown_name
from service.db.models import ACTIVE_STATUSES, Dataset, Run, RunStatus, utcnow
from service.db.models import Policy as PolicyRow
from service.jobs import Dispatcher, uses_machine
from service.jobs.training import WARM_STARTS
from service.settings import Settings
from service.store import active_policy, dataset_width

DEFAULT_BUDGET = {"train": 500, "verify": 20, "correct": 100}


class RunSpecError(ValueError):
    """A field of a run request is wrong; `loc` names it the way FastAPI does (('body', 'params', 'lr'))."""

    def __init__(self, loc: tuple[str | int, ...], msg: str) -> None:
        super().__init__(f"{'.'.join(map(str, loc[1:]))}: {msg}")
        self.loc, self.msg = loc, msg

    def detail(self) -> list[dict[str, Any]]:
        return [{"loc": list(self.loc), "msg": self.msg, "type": "value_error"}]


def known_machines(settings: Settings) -> dict[str, Any]:
    return dict(load_machines(settings.machines))


def validate_params(algorithm: str, params: dict[str, Any]) -> dict[str, Any]:
    """The algorithm's config validates the params; the first bad field is named in the error."""
    if algorithm not in ALGORITHMS:
        known = ", ".join(sorted(ALGORITHMS)) or "none installed"
        raise RunSpecError(("body", "algorithm"), f"unknown algorithm '{algorithm}'; known: {known}")
    model = config_class(algorithm)
    try:
        config = model.model_validate(params)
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


def create_run(
    session: Session,
    settings: Settings,
    *,
    kind: str,
    machine: str,
    algorithm: str | None = None,
    budget: int | None = None,
    params: dict[str, Any] | None = None,
    dataset: int | None = None,
    policy: int | None = None,
    seed: int | None = None,
    checkpoint_every: int | None = None,
    verify_episodes: int | None = None,
    target_success_rate: float | None = None,
    created_by: str | None = None,
    schedule_id: int | None = None,
    extra_options: dict[str, Any] | None = None,
    warm_start: str | None = None,
    stored_data_last: int | None = None,
) -> Run:
    """Validate a run request and add the queued run to `session` (the caller commits and enqueues).

    `warm_start` (train on a machine, service.jobs.training): 'none' from scratch, 'data' fresh weights
    on the machine's stored transitions, 'data+policy' the machine's active policy (pinned now) on
    them; `stored_data_last` keeps only the most recent N stored transitions."""
    try:
        machines = known_machines(settings)
    except ConfigError as exc:
        raise RunSpecError(("body", "machine"), str(exc)) from None
    if machine not in machines:
        raise RunSpecError(("body", "machine"), unknown_name("machine", machine, machines))
    params = params or {}
    options: dict[str, Any] = dict(extra_options or {})
    if seed is not None:
        options["seed"] = seed
    if checkpoint_every is not None:
        options["checkpoint_every"] = checkpoint_every
    if verify_episodes is not None:
        if kind != "train":
            raise RunSpecError(("body", "verify_episodes"), "only a training has a closing verification")
        options["verify_episodes"] = verify_episodes
    if target_success_rate is not None:
        if kind == "correct":
            raise RunSpecError(("body", "target_success_rate"), "a correction's target is the machine's threshold")
        options["target_success_rate"] = target_success_rate
    if dataset is not None:
        if kind != "train":
            raise RunSpecError(("body", "dataset"), "a dataset is only used by offline training (kind 'train')")
        if session.get(Dataset, dataset) is None:
            raise RunSpecError(("body", "dataset"), f"no dataset with id {dataset}")
        _check_dataset_fits(session, dataset, machine, len(machines[machine].reference))
    if policy is not None:
        row = session.get(PolicyRow, policy)
        if row is None:
            raise RunSpecError(("body", "policy"), f"no policy with id {policy}")
        if row.machine != machine:
            raise RunSpecError(("body", "policy"), f"policy {policy} belongs to machine '{row.machine}'")
    if kind == "train":
        if not algorithm:
            raise RunSpecError(("body", "algorithm"), "training needs an algorithm")
        params = validate_params(algorithm, params)
        _warm_start_options(session, options, machine, algorithm, dataset, warm_start, stored_data_last)
    elif warm_start is not None or stored_data_last is not None:
        field = "warm_start" if warm_start is not None else "stored_data_last"
        raise RunSpecError(("body", field), "only a training starts warm or from stored data")
    elif kind == "verify":
        row = session.get(PolicyRow, policy) if policy is not None else active_policy(session, machine)
        if row is None:
            raise RunSpecError(("body", "policy"), f"machine '{machine}' has no active policy; give a policy id")
        algorithm, policy = row.algorithm, row.id
        if params:
            raise RunSpecError(("body", "params"), "verification takes no params")
    elif kind == "correct":
        if policy is not None and algorithm not in (None, "policy"):
            raise RunSpecError(("body", "algorithm"), "give either a policy or an optimiser, not both")
        if policy is not None:
            algorithm = "policy"
        algorithm = algorithm or DEFAULT_METHOD
        if algorithm == "policy" and policy is None and active_policy(session, machine) is None:
            raise RunSpecError(("body", "policy"), f"machine '{machine}' has no active policy")
        if algorithm != "policy" and algorithm not in OPTIMIZERS:
            known = ", ".join(OPTIMIZERS)
            raise RunSpecError(("body", "algorithm"), f"unknown optimiser '{algorithm}'; one of {known} or 'policy'")
        if params:
            raise RunSpecError(("body", "params"), "corrections take no params")
    else:
        raise RunSpecError(("body", "kind"), f"unknown kind '{kind}'")
    run = Run(
        kind=kind, machine=machine, algorithm=algorithm, budget=budget or DEFAULT_BUDGET[kind], params=params,
        options=options, dataset_id=dataset, policy_id=policy, created_by=created_by, schedule_id=schedule_id,
    )
    session.add(run)
    session.flush()
    return run


def _warm_start_options(session: Session, options: dict[str, Any], machine: str, algorithm: str,
                        dataset: int | None, warm_start: str | None, stored_data_last: int | None) -> None:
    """Check `warm_start` and `stored_data_last` and put them into the run's options."""
    if warm_start is not None:
        if warm_start not in WARM_STARTS:
            raise RunSpecError(("body", "warm_start"), f"unknown warm start '{warm_start}'; one of "
                                                       f"{', '.join(repr(w) for w in WARM_STARTS)}")
        if dataset is not None:
            raise RunSpecError(("body", "warm_start"), "an offline training on a dataset does not start from the store")
        options["warm_start"] = warm_start
        options["use_stored_data"] = True  # the store's handler (service.jobs.training.ScheduledRetrain) starts it
        if warm_start == "data+policy":
            row = active_policy(session, machine)
            if row is None:
                raise RunSpecError(("body", "warm_start"), f"machine '{machine}' has no active policy to start from")
            if row.algorithm != algorithm:
                raise RunSpecError(("body", "warm_start"), f"the active policy of '{machine}' is {row.algorithm} "
                                                           f"(policy {row.id}), not {algorithm}")
            options["warm_start_policy"] = row.id
    if stored_data_last is not None:
        if stored_data_last < 1:
            raise RunSpecError(("body", "stored_data_last"), "keeps at least one transition")
        if not options.get("use_stored_data") or options.get("warm_start") == "none":
            raise RunSpecError(("body", "stored_data_last"), "only a training from stored data (warm_start 'data' "
                                                             "or 'data+policy') keeps the recent part of it")
        options["stored_data_last"] = stored_data_last


class QueueUnavailable(RuntimeError):
    """The run could not be handed to the queue; it was ended as failed so that it blocks nothing."""


def submit(session: Session, dispatcher: Dispatcher, run: Run) -> Run:
    """Commit the run, then hand its id to the queue (the row exists before any worker looks).

    Either both happen or the run ends `failed` at once with the reason (and the caller answers
    503): a queued row that no worker will ever see would block its machine for ever. A
    process that dies between the commit and the enqueue leaves a queued run that the
    reconciler (`service.jobs.reconcile_queued`) enqueues again."""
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
