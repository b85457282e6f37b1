"""Dispatch: how a run's ticket reaches a worker (RQ on Redis; without Redis, service.runs.embedded runs
it in a thread of this process). What the ticket makes a worker do is decided in SQL (service.runs.line);
service.runs.reconcile hands out the tickets the queue lost."""

from __future__ import annotations

from typing import Protocol

from service.db.models import Run, utcnow
from service.locks import redis_client
from service.runs.line import uses_machine
from service.settings import Settings


class Dispatcher(Protocol):
    def enqueue(self, run: Run) -> None: ...

    def job_state(self, run: Run) -> str | None:
        """What the queue knows of the run's job: None (nothing: lost), "pending" or "failed: why"."""
        ...


EXECUTE_RUN = "service.runs.handlers.execute_run"  # what a worker imports by name; nothing else travels


class RQDispatcher:
    """Workers elsewhere: Redis carries only the run id, on the machine or the offline queue."""

    def __init__(self, settings: Settings) -> None:
        from rq import Queue

        assert settings.redis_url
        self.settings = settings
        self.redis = redis_client(settings.redis_url)
        names = (settings.machine_queue, settings.offline_queue)
        self.queues = {name: Queue(name, connection=self.redis) for name in names}

    def job_id(self, run: Run) -> str:
        return f"{self.settings.queue_prefix}-run-{run.id}-{run.attempts}"

    def enqueue(self, run: Run) -> None:
        queue = self.settings.machine_queue if uses_machine(run) else self.settings.offline_queue
        self.queues[queue].enqueue(
            EXECUTE_RUN, run.id, job_id=self.job_id(run),
            job_timeout=-1, result_ttl=3600, failure_ttl=86400,
        )

    def job_state(self, run: Run) -> str | None:
        from rq.exceptions import NoSuchJobError
        from rq.job import Job, JobStatus

        try:
            job = Job.fetch(self.job_id(run), connection=self.redis)
        except NoSuchJobError:
            return None
        status = job.get_status(refresh=False)
        if status == JobStatus.FINISHED:
            return None  # the ticket was used: whatever it could do is done
        if status == JobStatus.QUEUED and job.get_position() is None:
            return None  # taken off the queue by a worker that died before it could start it
        if status == JobStatus.STARTED and job.started_at is not None and (
                utcnow() - job.started_at).total_seconds() > self.settings.stale_after_s:
            return None  # started by a worker that died before it claimed the run (the claim comes first)
        if status in (JobStatus.FAILED, JobStatus.STOPPED, JobStatus.CANCELED):
            info = (job.latest_result().exc_string if job.latest_result() else None) or str(status)  # type: ignore[union-attr]
            return f"failed: {info.strip().splitlines()[-1]}"
        return "pending"
