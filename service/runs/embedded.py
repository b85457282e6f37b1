"""Embedded dispatch: no Redis, so the API process runs each run in a thread of its own, with the
same job code an RQ worker runs (a laptop, the demo, the tests of the job code)."""

from __future__ import annotations

import threading
from collections.abc import Callable

from service.db.models import Run
from service.runs.handlers import execute_run
from service.settings import Settings


class EmbeddedDispatcher:
    """No Redis: the same job code in a thread of this process (a laptop, the demo)."""

    def __init__(self, settings: Settings, on_done: Callable[[int, str], None] | None = None) -> None:
        self.settings = settings
        self.threads: list[threading.Thread] = []
        self.on_done = on_done

    def enqueue(self, run: Run) -> None:
        def target() -> None:
            status = execute_run(run.id, self.settings.database_url, self.settings)
            if self.on_done:
                self.on_done(run.id, status)

        thread = threading.Thread(target=target, name=f"run-{run.id}", daemon=True)
        self.threads = [t for t in self.threads if t.is_alive()] + [thread]
        thread.start()

    def job_state(self, run: Run) -> str | None:
        alive = any(t.name == f"run-{run.id}" and t.is_alive() for t in self.threads)
        return "pending" if alive else None
