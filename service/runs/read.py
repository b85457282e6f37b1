"""Runs in words, for the API, the page and the CLI: what a run is doing, and whom a queued run waits for.

No HTTP here: the routers turn these into schemas and status codes.
"""

from __future__ import annotations

import datetime as dt
from typing import Any, Literal

from sqlalchemy.orm import Session

from service.db.models import ACTIVE_STATUSES, MachineLease, Run, RunStatus
from service.runs.line import machine_line, uses_machine


def progress_text(run: Run) -> str:
    """How far a run is, in the unit of its kind (training steps, verification episodes, correction steps)."""
    p = run.progress or {}
    if run.kind == "train":
        if p.get("phase") == "verifying":
            return f"verifying ({p.get('verify_episodes', '?')} episodes)"
        return f"{int(p.get('steps', 0))}/{run.budget} steps" if "steps" in p else "not started"
    if run.kind == "verify":
        if "success_rate" in p:
            return f"success {float(p['success_rate']):.2f}"
        return f"{run.budget} episodes" + ("" if p.get("phase") == "running" else ", not started")
    if "machine_steps" in p:
        return f"{int(p['machine_steps'])}/{run.budget} steps"
    return "not started"


def _utc(value: dt.datetime | None) -> dt.datetime | None:
    return value.replace(tzinfo=dt.UTC) if value is not None and value.tzinfo is None else value


def preempted_by(run: Run) -> int | None:
    """The correction a paused training gave the machine to (POST /machines/{name}/correct?preempt=true)."""
    if run.status != RunStatus.PAUSED:
        return None
    value = (run.progress or {}).get("preempted_by")
    return int(value) if value is not None else None


def waiting(session: Session, run: Run) -> bool:
    """Queued, or claimed by a worker that does not hold the machine yet (it waits for the machine lock);
    a training paused for a pre-empting correction is not waiting in line (it keeps its place).

    The machine lease says who holds it, at once; the run's progress phase reaches the row only with
    the next heartbeat. A lease this run claimed in an earlier attempt (before a resume) does not count."""
    if not uses_machine(run) or run.status not in ACTIVE_STATUSES or preempted_by(run) is not None:
        return False
    if run.status == RunStatus.QUEUED:
        return True
    lease = session.get(MachineLease, run.machine)
    claimed, started = (_utc(lease.claimed_at), _utc(run.started_at)) if lease is not None else (None, None)
    return lease is None or lease.holder_run_id != run.id or (
        claimed is not None and started is not None and claimed < started)


def describe(session: Session, run: Run) -> str:
    """`run 12 (train naf2, running, 40/500 steps)`: what an operator needs to decide whether to wait."""
    status = RunStatus.QUEUED if waiting(session, run) else run.status
    return f"run {run.id} ({run.kind} {run.algorithm}, {status}, {progress_text(run)})"


def queued_behind(session: Session, run: Run) -> Run | None:
    """The run a waiting machine run is behind: the one holding the machine, else the one before it in the
    machine's line (service.runs.line); offline training waits for no machine, and a run that is not
    waiting waits for nothing."""
    if not waiting(session, run):
        return None
    line = machine_line(session, run.machine)
    holding = [r for r in line if r.id != run.id and not waiting(session, r)]
    if holding:
        return holding[0]
    position = next((i for i, r in enumerate(line) if r.id == run.id), None)
    return line[position - 1] if position else None


def busy_detail(session: Session, machine: str, busy: Run, hint: str | None = None) -> str:
    """A 409 on a busy machine: the run in the way, and (`hint`) what the caller can do instead."""
    paused_for = preempted_by(busy)
    how = (f"is paused for run {paused_for}, which pre-empts it" if paused_for is not None
           else "is queued for it" if waiting(session, busy) else "holds it")
    return f"machine '{machine}' is busy: {describe(session, busy)} {how}" + (f"; {hint}" if hint else "")


Tone = Literal["good", "warn", "bad", "neutral"]


def _rate(value: Any) -> str:
    return f"{float(value):.2f}"


def outcome(run: Run) -> tuple[str, Tone] | None:
    """A finished run's result in words that mean what they say, and its tone (the page's colour).

    The status (`succeeded`, service.runs.lifecycle.final_status) is the same for a training that only used
    its budget, a verification at 90 % and a confirmed correction; these words say which. None while the
    run is not finished."""
    m = run.metrics or {}
    if run.status == RunStatus.FAILED:
        return f"failed: {(run.error or 'no reason recorded').splitlines()[0]}", "bad"
    if run.status == RunStatus.CANCELLED:
        return "cancelled", "neutral"
    if run.status == RunStatus.NOT_VERIFIED:
        return (f"budget used ({int(m.get('steps', run.budget))} updates on dataset {run.dataset_id}), not verified "
                "on the machine: verify the policy before promoting it"), "warn"
    if run.status not in (RunStatus.SUCCEEDED, RunStatus.NOT_REACHED):
        return None
    reached = run.status == RunStatus.SUCCEEDED
    if run.kind == "correct":
        from agents.correction import correction_verdict

        words = m.get("summary") or correction_verdict(m)
        after = f" after {int(m['steps'])} steps" if m.get("steps") is not None else ""
        return f"{words}{after}", ("good" if reached else "warn")
    if run.kind == "verify":
        rate, target = m.get("success_rate"), m.get("target")
        if rate is None:
            return ("verification met its target" if reached else "verification missed its target"), "neutral"
        target_words = f" of target {_rate(target)}" if target is not None else ""
        return f"verification success {_rate(rate)}{target_words}", ("good" if reached else "warn")
    steps = int(m.get("steps", run.budget))
    verification = m.get("verification")
    if verification is None:
        return f"budget used ({steps} steps), not verified", "neutral"
    rate, target = verification.get("success_rate"), verification.get("target")
    if reached:
        return f"solved at {steps} steps (verification {_rate(rate)} of target {_rate(target)})", "good"
    return f"budget used ({steps} steps), best verification {_rate(rate)} of target {_rate(target)}", "warn"
