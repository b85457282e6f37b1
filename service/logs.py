"""Logging for every process: plain text, or one JSON object per line (`beamtune --log-json ...`).

A job sets its run id and machine in context variables (`job_context`); a filter copies
them onto every record logged under it, so each line of a job names its run and machine.
"""

from __future__ import annotations

import contextvars
import datetime as dt
import json
import logging
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

RUN_ID: contextvars.ContextVar[int | None] = contextvars.ContextVar("beamtune_run_id", default=None)
MACHINE: contextvars.ContextVar[str | None] = contextvars.ContextVar("beamtune_machine", default=None)
_STANDARD = set(logging.makeLogRecord({}).__dict__) | {"message", "asctime"}


class ContextFilter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        if getattr(record, "run_id", None) is None:
            record.run_id = RUN_ID.get()
        if getattr(record, "machine", None) is None:
            record.machine = MACHINE.get()
        return True


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message, run_id, machine, and any `extra=` fields."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "time": dt.datetime.fromtimestamp(record.created, dt.UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname.lower(), "logger": record.name, "message": record.getMessage(),
            "run_id": getattr(record, "run_id", None), "machine": getattr(record, "machine", None),
        }
        for key, value in record.__dict__.items():
            if key not in _STANDARD and key not in out:
                out[key] = value if isinstance(value, str | int | float | bool | type(None)) else repr(value)
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out)


class TextFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        line = super().format(record)
        tags = [f"{k}={getattr(record, k)}" for k in ("run_id", "machine") if getattr(record, k, None) is not None]
        return f"{line} [{' '.join(tags)}]" if tags else line


def configure(json_lines: bool = False, level: str = "INFO") -> None:
    """One stderr handler for beamtune, uvicorn and rq loggers; `level` is beamtune's own (others: warning)."""
    handler = logging.StreamHandler()
    handler.addFilter(ContextFilter())
    text = TextFormatter("%(asctime)s %(levelname)s %(name)s: %(message)s")
    handler.setFormatter(JsonFormatter() if json_lines else text)
    root = logging.getLogger()
    root.handlers = [handler]
    root.setLevel(logging.WARNING)
    logging.getLogger("beamtune").setLevel(level.upper())
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access", "rq.worker"):
        logging.getLogger(name).handlers = []
        logging.getLogger(name).propagate = True


@contextmanager
def job_context(run_id: int, machine: str | None) -> Iterator[None]:
    run_token, machine_token = RUN_ID.set(run_id), MACHINE.set(machine)
    try:
        yield
    finally:
        RUN_ID.reset(run_token)
        MACHINE.reset(machine_token)
