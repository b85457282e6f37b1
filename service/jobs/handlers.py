"""Which handler runs a run: one per kind, and for trainings one per way of starting."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar, Protocol

from service.db.models import Run
from service.jobs.correct import Correct
from service.jobs.training import Resume, ScheduledRetrain, TrainOffline, TrainOnline
from service.jobs.verify import Verify
from service.store import latest_checkpoint

if TYPE_CHECKING:
    from service.jobs.lifecycle import RunJob


class Handler(Protocol):
    """Does a run's work between claim and finish; returns the run's metrics."""

    name: ClassVar[str]

    def handle(self, job: RunJob, run: Run) -> dict[str, Any]: ...


def handler_for(run: Run, job: RunJob) -> Handler:
    """verify, correct; a training on a dataset, one that ran before (a checkpoint or recorded steps), a
    schedule's (`use_stored_data`), or a fresh one."""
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
    if run.options.get("use_stored_data"):
        return ScheduledRetrain()
    return TrainOnline()
