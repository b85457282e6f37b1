"""Machines: list, live state, "correct now", fault injection (simulators) and the active policy."""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Response
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.api.deps import AppState, PrincipalDep, SessionDep, StateDep
from service.api.errors import not_found
from service.api.policy_view import policies_out
from service.api.schemas import (
    CorrectionOut,
    CorrectRequest,
    FaultOut,
    MachineLive,
    MachineOut,
    MachineState,
    PolicyOut,
    PromoteRequest,
)
from service.db.models import ACTIVE_STATUSES, FINISHED_STATUSES, Policy, Run, RunStatus
from service.machine_state import FaultRequest, NotSimulated, inject_fault, read_machine
from service.runs.correction import correction_summary
from service.runs.create import create_run, machine_busy, submit
from service.runs.line import uses_machine
from service.runs.read import busy_detail, describe, waiting
from service.runs.requests import CorrectRun, preempted_run
from service.runs.view import run_out
from service.settings import known_machines
from service.store import activate_policy, active_policy, audit_event, verification

router = APIRouter(prefix="/machines", tags=["machines"])
FINISHED = FINISHED_STATUSES


@router.get("")
def list_machines(state: StateDep, session: SessionDep) -> list[MachineOut]:
    out = []
    for name, config in sorted(known_machines(state.settings).items()):
        busy = machine_busy(session, name)
        policy = active_policy(session, name)
        out.append(MachineOut(name=name, backend=config.backend, busy=busy is not None,
                              running_run=busy.id if busy else None,
                              busy_with=describe(session, busy) if busy else None,
                              active_policy=policy.id if policy else None))
    return out


@router.get("/live")
def live_machines(
    state: StateDep,
    since: Annotated[float | None, Query(description="epoch seconds: only readings after it (the page's last)")] = None,
) -> list[MachineLive]:
    """Every machine's live view, for the page's refresh every second: memory reads only, whatever the
    number of viewers (one sampler per machine, service.live_machines); a machine nobody watches is
    not read."""
    assert state.samplers is not None
    return [MachineLive.model_validate(state.samplers.get(name).view(since))
            for name in sorted(known_machines(state.settings))]


@router.get("/{name}/state", response_model=MachineState)
async def machine_state(name: str, state: StateDep) -> Response:
    """Read-only: actuators (raw and normalised), intensity and beam; nothing is written. A simulated
    machine is its one shared state (service.machine_state): what the last run or fault left, looked at
    with one SELECT that neither waits for a run's step nor moves the machine (no lock, no write, its
    own noise: machine_interface.shared); a real one is read. The requests of one API process within
    `poll_cache_s` share one look (service.api.polled_views): a real machine is read once, not per screen."""
    body = state.views.get(("machine", name))
    if body is None:
        read_at = time.monotonic()
        body = await run_in_threadpool(_machine_state_json, state, name)
        state.views.put(("machine", name), body, read_at)
    return Response(body, media_type="application/json")


def _machine_state_json(state: AppState, name: str) -> bytes:
    machines = known_machines(state.settings)
    if name not in machines:
        raise not_found("machine", name)
    config = machines[name]
    readout = read_machine(config, state.engine)
    raw = readout.raw
    intensity = None if readout.reading is None else float(readout.reading.value / config.reference_intensity)
    window = config.window()
    return MachineState(
        name=name, state=[float(v) for v in window.to_state(raw)], raw_actuators=[float(v) for v in raw],
        intensity=intensity, beam_available=bool(readout.beam) and intensity is not None,
    ).model_dump_json().encode()


@router.post("/{name}/correct", status_code=202, responses={
    200: {"model": CorrectionOut, "description": "finished within `wait`"},
    409: {"description": "the machine is busy: `detail` names the run in the way (id, kind, algorithm, progress)"}})
def correct_now(
    name: str,
    body: CorrectRequest,
    state: StateDep,
    session: SessionDep,
    principal: PrincipalDep,
    response: Response,
    wait: Annotated[float, Query(ge=0, le=600, description="seconds to block for the result")] = 0,
    queue: Annotated[bool, Query(description="true: on a busy machine, queue the correction behind the run in the "
                                             "way (202) instead of answering 409")] = False,
    preempt: Annotated[bool, Query(description="true: a training that holds the machine pauses at its next step, "
                                               "the correction runs, the training resumes (its episode ends there; "
                                               "it never learns from the correction's steps)")] = False,
) -> CorrectionOut:
    """Correct the machine now. "Now" is the point: on a machine that a run holds or waits for, the
    correction would silently wait behind it (a training: minutes), so it is refused with 409 naming
    that run, unless the caller asks to queue, or to pre-empt a training (operator)."""
    if name not in known_machines(state.settings):
        raise not_found("machine", name)
    algorithm = body.optimizer if body.optimizer else ("policy" if body.policy is not None else None)
    if body.policy is None and body.optimizer is None and active_policy(session, name) is not None:
        algorithm = "policy"
    if "hand_over_after" in body.model_fields_set and body.hand_over_after and algorithm != "policy":
        raise HTTPException(422, detail="hand_over_after applies to a policy's correction; this one uses "
                                        f"{algorithm or 'the default optimiser (the machine has no active policy)'}")
    busy = machine_busy(session, name) if preempt or not queue else None
    preempts: int | None = None
    if busy is not None and preempt:
        preempts = preemptable(session, name, busy).id
    elif busy is not None and not queue:
        hint = "ask again with queue=true to run the correction after it" + (
            ", or with preempt=true to pause the training for it" if busy.kind == "train" else "")
        raise HTTPException(409, detail=busy_detail(session, name, busy, hint))
    request = CorrectRun(machine=name, algorithm=algorithm, budget=body.max_steps, policy=body.policy, seed=body.seed,
                         hand_over_after=body.hand_over_after if algorithm == "policy" else None, preempts=preempts)
    run = create_run(session, state.settings, request, created_by=principal.name)
    submit(session, state.dispatcher, run)
    deadline = time.monotonic() + wait
    while wait and time.monotonic() < deadline:
        session.expire_all()
        if session.get_one(Run, run.id).status in FINISHED:
            break
        time.sleep(0.05)
    session.expire_all()
    run = session.get_one(Run, run.id)
    done = run.status in FINISHED
    state.views.forget(("machine", name))  # this caller asks again next: it sees what the correction did
    if preempts is not None:
        state.views.forget(("run", preempts))
    if done:
        response.status_code = 200
    summary = correction_summary(run.metrics) if run.status in (RunStatus.SUCCEEDED, RunStatus.NOT_REACHED) else {}
    return CorrectionOut(run=run_out(session, run), done=done, **summary)


def preemptable(session: Session, name: str, busy: Run) -> Run:
    """The training a correction may pre-empt: the one holding the machine, with no other correction
    pre-empting it; anything else answers 409 (a verification or correction is short and must not be skewed)."""
    active = session.scalars(select(Run).where(Run.machine == name, Run.kind == "correct",
                                               Run.status.in_(ACTIVE_STATUSES))).all()
    other = next((r for r in active if preempted_run(r) == busy.id), None)
    if other is not None:
        raise HTTPException(409, detail=f"run {other.id} pre-empts run {busy.id} already; ask with queue=true to "
                                        "run after it")
    if busy.kind != "train" or not uses_machine(busy) or waiting(session, busy):
        raise HTTPException(409, detail=busy_detail(session, name, busy, "only a training that holds the machine "
                                                                         "can be pre-empted; ask with queue=true"))
    return busy


@router.post("/{name}/faults")
def inject(name: str, body: FaultRequest, state: StateDep, session: SessionDep, principal: PrincipalDep) -> FaultOut:
    """Fault injection on a simulated machine, audited (event 'fault:<kind>', the key's name): knock the
    beam off for `events` writes or polls, or put the machine at a setting (seeded, or given) from outside.
    A setting is refused (409) while a run drives or waits for the machine: it would be a move from outside."""
    machines = known_machines(state.settings)
    if name not in machines:
        raise not_found("machine", name)
    if body.kind == "setting":
        busy = machine_busy(session, name)
        if busy is not None:
            raise HTTPException(409, detail=busy_detail(session, name, busy,
                                                        "a setting now would move it under that run"))
    try:
        result = inject_fault(state.engine, machines[name], body, principal.name)
    except NotSimulated as exc:
        raise HTTPException(409, detail=str(exc)) from None
    except ValueError as exc:
        raise HTTPException(422, detail=[{"loc": ["body", "state"], "msg": str(exc), "type": "value_error"}]) from None
    state.views.forget(("machine", name))  # the caller looks next: it sees the fault
    return FaultOut(**result)


@router.post("/{name}/active-policy", responses={
    409: {"description": "the policy is not verified (and `force` was not given): `detail` says what it lacks"}})
def promote(name: str, body: PromoteRequest, state: StateDep, session: SessionDep,
            principal: PrincipalDep) -> PolicyOut:
    """Make a policy the machine's active one (admin). Only a verified policy (VERIFIED_EPISODES
    confirmed episodes in one verification run on this machine since its training ended) is promoted unless
    the body says `"force": true`; every promotion, forced or not, is audited."""
    if name not in known_machines(state.settings):
        raise not_found("machine", name)
    policy = session.get(Policy, body.policy)
    if policy is None:
        raise HTTPException(422, detail=[{"loc": ["body", "policy"], "msg": f"no policy with id {body.policy}",
                                          "type": "value_error"}])
    if policy.machine != name:
        raise HTTPException(422, detail=[{"loc": ["body", "policy"], "type": "value_error",
                                          "msg": f"policy {policy.id} belongs to machine '{policy.machine}'"}])
    checked = verification(session, policy)
    if not checked.verified and not body.force:
        raise HTTPException(409, detail=(
            f"policy {policy.id} is {checked.words()} on machine '{name}'; verify it first (a verification run "
            f"of at least {checked.needed} episodes) or, as an admin, promote it with \"force\": true"))
    previous = active_policy(session, name)
    activate_policy(session, policy)
    audit_event(session, "promote:forced" if body.force and not checked.verified else "promote", who=principal.name,
                machine=name, details={"policy": policy.id, "previous": previous.id if previous else None,
                                       "verified": checked.verified, "confirmed": checked.confirmed,
                                       "episodes": checked.episodes, "verification_runs": list(checked.runs)})
    session.commit()
    return policies_out(session, [policy])[0]

