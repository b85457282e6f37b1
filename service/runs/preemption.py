"""Pre-emption: a training lends the machine to a correction that asked for it now
(POST /machines/{name}/correct?preempt=true), waits for the correction's end, and takes it back.

The correction waits for no worker: when no other worker has claimed it by the training's next
step (all are busy), the training's own worker claims it and runs it in its thread while the
training waits, then goes on with the training. A correction never waits for the training's end,
only for its next step.

Only a training can be pre-empted (a verification or a correction would be skewed), and only between
two recorded steps outside its closing verification. The training's episode ends at that step (the
recorder returns it truncated), so it never learns from the correction's steps; it goes on from the
setting the correction left. A cancel while the machine is lent ends the training without taking the
machine back: the machine is the correction's, and the training must not write over its result.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from typing import Any, Protocol

from sqlalchemy import Engine, select
from sqlalchemy.orm import Session, sessionmaker

from service.db.models import FINISHED_STATUSES, LIVE_STATUSES, Run, RunStatus
from service.runs.line import Claim, claim_turn
from service.runs.requests import preempted_run
from service.store import Recorder, RunCancelled

log = logging.getLogger("beamtune.jobs")


class MachineHolder(Protocol):
    """What pre-emption needs of the job that holds the machine (service.runs.lifecycle.RunJob)."""

    engine: Engine
    sessions: sessionmaker[Session]
    recorders: list[Recorder]

    @property
    def worker(self) -> str: ...

    def run_here(self, claim: Claim) -> str: ...

    @property
    def progress(self) -> dict[str, Any]: ...

    @property
    def lease_lost(self) -> bool: ...

    def cancel_requested(self) -> bool: ...

    def set_progress(self, **values: Any) -> None: ...

    def set_status(self, status: RunStatus, where: RunStatus) -> None: ...

    def release_machine(self) -> None: ...

    def take_machine_back(self, run: Run) -> None: ...


class Preemption:
    """Called after each recorded step of a training (`Recorder.after_step`): True when the training
    paused there for a correction (its episode ends at this step)."""

    def __init__(self, job: MachineHolder, run: Run, poll_s: float = 0.1) -> None:
        self.job, self.run, self.poll_s = job, run, poll_s

    def __call__(self) -> bool:
        if self.job.progress.get("phase") == "verifying" or self.job.lease_lost:
            return False
        preempting = self._preempting()  # one query per step
        claimed = next((run_id for run_id, status in preempting if status in LIVE_STATUSES), None)
        if claimed is not None:  # another worker claimed it and waits for the machine
            self._lend(claimed)
            return True
        claim = self.claim_waiting([run_id for run_id, status in preempting if status == RunStatus.QUEUED])
        if claim is None:
            return False
        self._lend(claim.run_id, run_here=claim)  # no other worker took it: this one runs it
        return True

    def _preempting(self) -> list[tuple[int, str]]:
        """The corrections that pre-empt this training and have not ended: (id, status), oldest first."""
        with self.job.sessions() as session:
            found: Sequence[Run] = session.scalars(select(Run).where(
                Run.machine == self.run.machine, Run.kind == "correct", Run.id > self.run.id,
                Run.status.in_((RunStatus.QUEUED, *LIVE_STATUSES))).order_by(Run.id)).all()
            return [(int(r.id), str(r.status)) for r in found if preempted_run(r) == self.run.id]

    def claim_waiting(self, queued: list[int]) -> Claim | None:
        """One of these queued corrections, claimed for this training's worker (None: another worker claimed
        it first, and the next step finds it claimed)."""
        for run_id in queued:
            claim = claim_turn(self.job.engine, run_id, self.job.worker, only=True)
            if claim is not None:
                return claim
        return None

    def _lend(self, preemptor: int, run_here: Claim | None = None) -> None:
        job = self.job
        log.info("pausing for run %s, which pre-empts this training%s", preemptor,
                 " (run in this worker)" if run_here else "")
        job.set_progress(phase="paused", paused_reason=f"pre-empted by run {preemptor} (correction)",
                         preempted_by=preemptor)
        job.set_status(RunStatus.PAUSED, RunStatus.RUNNING)
        job.release_machine()
        if run_here is not None:
            job.run_here(run_here)  # to its end: the loop below finds it finished
        while True:
            # a cancel first, even if the correction has just ended: the training ends without taking the machine
            # back, so it never writes over the correction's result
            if job.cancel_requested():
                for recorder in job.recorders:
                    recorder.machine.abort(f"cancelled while run {preemptor} held the machine", on_abort="hold")
                log.info("cancelled while paused for run %s", preemptor)
                raise RunCancelled()
            with job.sessions() as session:
                status = session.scalar(select(Run.status).where(Run.id == preemptor))
            if status is None or status in FINISHED_STATUSES:
                break
            time.sleep(self.poll_s)
        job.take_machine_back(self.run)
        preemptions = int(job.progress.get("preemptions", 0)) + 1
        job.set_progress(phase="running", paused_reason=None, preempted_by=None, preemptions=preemptions)
        job.set_status(RunStatus.RUNNING, RunStatus.PAUSED)
        log.info("resumed after run %s", preemptor)


def allow_preemption(job: MachineHolder, run: Run, env: Recorder) -> None:
    """Let a correction pre-empt this training between two of its recorded steps on `env`."""
    env.after_step = Preemption(job, run)
