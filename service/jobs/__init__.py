"""Job functions: everything a worker does, given only a run id (the parameters live in SQL).

- `lifecycle`: claim, heartbeat, machine lock and fencing token, checkpoint, finish;
- `handlers`: which handler runs a run, and `execute_run` (the lifecycle with that choice);
  `training` (online, offline, resume, scheduled re-train), `verify` and `correct` do the work;
- `dispatch`: RQ or embedded threads, and the reconciler of runs the queue lost.
RQ enqueues `service.jobs.execute_run` by name.
"""

from service.jobs.correct import correction_summary
from service.jobs.dispatch import Dispatcher, EmbeddedDispatcher, RQDispatcher, make_dispatcher, reconcile_queued
from service.jobs.handlers import execute_run
from service.jobs.lifecycle import (
    Heartbeat,
    RunJob,
    engine_for,
    outcome,
    reap_stale_runs,
    uses_machine,
    worker_name,
)
from service.jobs.training import (
    DEFAULT_CHECKPOINT_EVERY,
    DEFAULT_TARGET_SUCCESS_RATE,
    DEFAULT_TRAIN_VERIFY_EPISODES,
)

__all__ = [
    "DEFAULT_CHECKPOINT_EVERY", "DEFAULT_TARGET_SUCCESS_RATE", "DEFAULT_TRAIN_VERIFY_EPISODES", "Dispatcher",
    "EmbeddedDispatcher", "Heartbeat", "RQDispatcher", "RunJob", "correction_summary", "engine_for", "execute_run",
    "make_dispatcher", "outcome", "reap_stale_runs", "reconcile_queued", "uses_machine", "worker_name",
]
