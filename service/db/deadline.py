"""A client-side deadline on the database for each API request.

A PostgreSQL server whose processes are stopped (SIGSTOP, a frozen VM) keeps its sockets: the kernel
accepts connections and acknowledges every byte, so no connect, statement or keepalive timeout fires and
a request's thread waits as long as the server stays stopped. The API therefore watches the database
from its side: `DatabaseWatch` asks it `SELECT 1` on a connection of its own four times a second, and
any statement of the API's that completes counts as an answer too. Once the database has not answered
for `deadline_s`, `DatabaseDeadline` answers each request still unanswered with a 503 naming the wait,
and marks it abandoned: when the server wakes, the abandoned request's next statement or commit raises
`DatabaseNotAnswering`, so a client told 503 gets no write behind its back (a commit already on its way
when the server stopped may still land: that much no client can know). Its thread, freed then, goes
back to the pool; nothing is cancelled from outside, so sessions close and connections return as usual.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import Callable, Coroutine
from contextvars import ContextVar
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import Engine, event
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

log = logging.getLogger("beamtune.db")


class DatabaseNotAnswering(Exception):
    """Database work refused: the database did not answer in time, or the request was answered 503 already."""


@dataclass
class Ticket:
    """One request's standing with the deadline; the request's threads see it through `CURRENT`."""

    abandoned: bool = False
    answer: asyncio.Task[None] | None = field(default=None, repr=False)


CURRENT: ContextVar[Ticket | None] = ContextVar("beamtune_db_ticket", default=None)


def _refuse_if_abandoned() -> None:
    ticket = CURRENT.get()
    if ticket is not None and ticket.abandoned:
        raise DatabaseNotAnswering("this request was answered 503 (the database did not answer in time); "
                                   "its database work stops here")


def _before_execute(_conn: Any, _cursor: Any, _statement: Any, _params: Any, _context: Any, _many: Any) -> None:
    _refuse_if_abandoned()


def _before_commit(_conn: Any) -> None:
    _refuse_if_abandoned()


def install_refusals(engine: Engine) -> None:
    """An abandoned request's statements and commits raise instead of reaching the database."""
    event.listen(engine, "before_cursor_execute", _before_execute)
    event.listen(engine, "commit", _before_commit)


class DatabaseWatch:
    """When the database last answered, from a probe thread with its own connection and from the engine's
    completed statements; `down_reason` says once that is longer ago than `deadline_s`.

    The probe has an engine of its own (one connection) so that it never queues behind requests for one. A
    probe stuck on a stopped server stays stuck until the server wakes; its silence is the signal."""

    def __init__(self, engine: Engine, probe_engine: Engine, deadline_s: float, period_s: float = 0.25) -> None:
        self.engine, self.probe_engine, self.deadline_s, self.period_s = engine, probe_engine, deadline_s, period_s
        self.last_answer = time.monotonic()
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self.last_answer = time.monotonic()
        event.listen(self.engine, "after_cursor_execute", self._answered)
        self._thread = threading.Thread(target=self._probe, name="db-watch", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        with contextlib.suppress(Exception):  # already removed
            event.remove(self.engine, "after_cursor_execute", self._answered)
        if self._thread is not None:
            self._thread.join(timeout=1)  # a probe stuck on a stopped server is a daemon: left behind
            if not self._thread.is_alive():
                self.probe_engine.dispose()
        self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and not self._stop.is_set()

    def _answered(self, *_: Any) -> None:
        self.last_answer = time.monotonic()

    def _probe(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                with self.probe_engine.connect() as connection:
                    connection.exec_driver_sql("SELECT 1")
            except Exception as exc:
                self.error = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
            else:
                self.last_answer, self.error = time.monotonic(), None

    def silent_s(self) -> float:
        """Seconds since the database last answered (0 while the watch is not running: nothing is known)."""
        return time.monotonic() - self.last_answer if self.running else 0.0

    def down_reason(self) -> str | None:
        """None while the database answers; else one line for a 503 or /health."""
        if not self.running or self.silent_s() < self.deadline_s:
            return None
        if self.error:  # it refuses (connections fail at once): say why, as OperationalError's 503 does
            return f"the database is unavailable: {self.error}"
        return f"the database did not answer within {self.deadline_s:g} s"


def unavailable(reason: str, setting: str = "BEAMTUNE_DB_DEADLINE_S") -> JSONResponse:
    """The 503 of a database that did not answer in time: one line, the reason and the setting that bounds it."""
    return JSONResponse(status_code=503, headers={"Retry-After": "5"},
                        content={"detail": f"{reason}; try again shortly ({setting})"})


@dataclass(eq=False)
class _Unanswered:
    """A request in flight, as the deadline's sweep sees it."""

    ticket: Ticket
    since: float
    answer: Callable[[str], Coroutine[Any, Any, None]]
    started: bool = False


class DatabaseDeadline:
    """ASGI middleware: a request not yet answered while the database is silent past the watch's deadline is
    answered 503 at once, and its ticket is marked abandoned (its later messages to the client are dropped).

    The app runs inline (no task per request). One sweep per event loop looks at the requests in flight
    every `tick_s` and, while the watch says the database is silent, cuts those older than `first_check_s`
    whose answer has not started; a request costs a set entry, not a timer of its own. A response that
    has started (an event stream) is never cut, nor an `exempt` path."""

    def __init__(self, app: ASGIApp, watch: DatabaseWatch, first_check_s: float = 0.2, tick_s: float = 0.1,
                 exempt: tuple[str, ...] = ()) -> None:
        self.app, self.watch, self.first_check_s, self.tick_s = app, watch, first_check_s, tick_s
        self.exempt = exempt  # paths that bound their own waits and answer 200 with what is down (/health)
        self._in_flight: set[_Unanswered] = set()
        self._sweep: asyncio.Task[None] | None = None

    def _ensure_sweep(self, loop: asyncio.AbstractEventLoop) -> None:
        if self._sweep is None or self._sweep.done() or self._sweep.get_loop() is not loop:
            self._sweep = loop.create_task(self._sweep_forever(), name="db-deadline-sweep")

    async def _sweep_forever(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(self.tick_s)
            if not self._in_flight:
                continue
            reason = self.watch.down_reason()
            if reason is None:
                continue
            now = loop.time()
            for request in list(self._in_flight):
                if request.started or request.ticket.abandoned or now - request.since < self.first_check_s:
                    continue
                request.ticket.abandoned = True
                request.ticket.answer = loop.create_task(request.answer(reason))

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] in self.exempt:
            await self.app(scope, receive, send)
            return
        loop = asyncio.get_running_loop()
        self._ensure_sweep(loop)
        ticket = Ticket()

        async def answer(reason: str) -> None:
            async def nothing() -> Message:
                return {"type": "http.disconnect"}

            await unavailable(reason)(scope, nothing, send)

        request = _Unanswered(ticket, loop.time(), answer)

        async def guarded_send(message: Message) -> None:
            if ticket.abandoned:
                return
            if message["type"] == "http.response.start":
                request.started = True
                self._in_flight.discard(request)
            await send(message)

        async def guarded_receive() -> Message:
            if ticket.abandoned:
                return {"type": "http.disconnect"}
            return await receive()

        self._in_flight.add(request)
        token = CURRENT.set(ticket)
        try:
            await self.app(scope, guarded_receive, guarded_send)
        except Exception as exc:
            if not ticket.abandoned:
                raise
            log.info("a request answered 503 at the database deadline ended later with %s", type(exc).__name__)
        finally:
            CURRENT.reset(token)
            self._in_flight.discard(request)
            if ticket.answer is not None:
                with contextlib.suppress(Exception):  # the client may have gone: the 503 had nowhere to go
                    await ticket.answer
