"""Dependencies shared by the routers: the app state, a database session, the caller."""

from __future__ import annotations

import asyncio
import contextvars
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import Engine
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from service import auth
from service.api.polled_views import PolledViews
from service.api.run_feeds import RunFeeds
from service.api.streams import StreamSlots
from service.db.deadline import CURRENT, DatabaseNotAnswering, DatabaseWatch
from service.live_machines import Samplers
from service.loops import TickGuard
from service.runs.dispatch import Dispatcher
from service.settings import Settings


@dataclass
class AppState:
    settings: Settings
    engine: Engine
    sessions: sessionmaker[Session]
    dispatcher: Dispatcher
    machines: dict[str, object] = field(default_factory=dict)
    # sha256 of a presented key -> (principal, valid until): saves the keys-table read on every
    # poll; a revoked key stops working within KEY_CACHE_S.
    key_cache: dict[str, tuple[Principal, float]] = field(default_factory=dict)
    key_lookups: dict[str, asyncio.Task[Principal]] = field(default_factory=dict)  # reads under way, by digest
    streams: StreamSlots = field(default_factory=StreamSlots)  # open live event streams, per key
    feeds: RunFeeds = field(default_factory=RunFeeds)  # the streams' shared reads, per run (service.api.run_feeds)
    samplers: Samplers | None = None  # the live machines view's one sampler per machine (service.live_machines)
    views: PolledViews = field(default_factory=lambda: PolledViews(0.0))  # the polled GETs' shared answers
    reaper: TickGuard | None = None  # the background reaper's ticks, for /health (service.api.app)
    db_watch: DatabaseWatch | None = None  # when the database last answered (service.db.deadline); None: SQLite

    def database_down(self) -> str | None:
        """Why the database counts as not answering now, or None (also when nothing watches it)."""
        return None if self.db_watch is None else self.db_watch.down_reason()


KEY_CACHE_S = 2.0
OUTAGE_KEY_S = 600.0  # how long a checked key stays good while the database is unreachable


@dataclass(frozen=True)
class Principal:
    """Who is calling. `name` goes into runs and audit rows; `role` is viewer | operator | admin."""

    name: str
    role: str


async def get_state(request: Request) -> AppState:
    """`async` on purpose: FastAPI runs plain `def` dependencies in its thread pool, a hop per request."""
    state: AppState = request.app.state.beamtune
    return state


def get_session(state: Annotated[AppState, Depends(get_state)]) -> Iterator[Session]:
    with state.sessions() as session:
        yield session


ADMIN_PREFIXES = ("/api/v1/keys", "/api/v1/schedules")


def required_role(method: str, path: str) -> str:
    """Least role a route needs: reads and advise viewer; keys, schedules, promotion admin; other writes operator.

    One table instead of a decorator per route, so a new route is protected by default
    (a new write is operator until listed here).
    """
    if path.startswith(ADMIN_PREFIXES) and (method not in ("GET", "HEAD") or path.startswith("/api/v1/keys")):
        return "admin"
    if method in ("GET", "HEAD", "OPTIONS") or (method == "POST" and path.endswith("/advise")):
        return "viewer"  # advisory mode writes nothing: a viewer may ask what the policy would do
    if path.endswith("/active-policy"):
        return "admin"
    return "operator"


def presented_key(request: Request) -> str | None:
    key = request.headers.get("x-api-key")
    if key:
        return key.strip()
    scheme, _, token = request.headers.get("authorization", "").partition(" ")
    if scheme.lower() == "bearer" and token.strip():
        return token.strip()
    return None


UNAUTHORIZED = {"WWW-Authenticate": 'Bearer realm="beamtune", X-API-Key'}


async def current_principal(request: Request) -> Principal:
    """The caller's key, checked against the role the route needs: 401 without a valid key, 403 if too weak.

    `async` with a thread only on a cache miss: a key checked within KEY_CACHE_S is answered on the
    event loop (a thread-pool hop per request cost ~0.2 ms of CPU in the bench service profile); the
    keys-table read runs in FastAPI's thread pool."""
    state: AppState = request.app.state.beamtune
    if state.settings.auth.disabled:
        return Principal(name="anonymous", role="admin")
    token = presented_key(request)
    if token is None:
        raise HTTPException(401, detail="an API key is required (X-API-Key header or Authorization: Bearer)",
                            headers=UNAUTHORIZED)
    digest = auth.hash_key(token)
    cached = state.key_cache.get(digest)
    if cached is not None and cached[1] > time.monotonic():
        principal = cached[0]
    elif (down := state.database_down()) is not None:  # no read that would wait on a silent database,
        # and the outage rule of _look_up_key: a key checked within OUTAGE_KEY_S still works
        if cached is None or cached[1] - KEY_CACHE_S + OUTAGE_KEY_S < time.monotonic():
            raise DatabaseNotAnswering(down)
        principal = cached[0]
    else:
        principal = await _shared_look_up(state, token, digest, cached)
    path = request.url.path  # the concrete path: a route's own template lacks its router prefixes
    needed = required_role(request.method, path)
    if not auth.allows(principal.role, needed):
        raise HTTPException(403, detail=f"key '{principal.name}' has role {principal.role}; "
                                        f"{request.method} {path} needs {needed}")
    request.state.principal = principal
    return principal


async def _shared_look_up(state: AppState, token: str, digest: str,
                          cached: tuple[Principal, float] | None) -> Principal:
    """One keys-table read per key at a time: requests that find the key's cache entry expired while a
    read of it is on its way wait for that read instead of starting their own. Without this, every
    request of a busy key in the round trip after its entry expired (each KEY_CACHE_S) took a thread
    for the same read: profiled under the API bench's open-loop load (b), such reads held ~30 % of the API's
    busy thread time and queued the routes' own work behind them
    (benchmarks/decisions/032-event-streams-share-reads.md). A read started before the key was revoked may
    still admit its waiters: they arrived within the KEY_CACHE_S that a revocation takes anyway."""
    loop = asyncio.get_running_loop()
    task = state.key_lookups.get(digest)
    if task is None or task.done() or task.get_loop() is not loop:
        shared = contextvars.copy_context()  # the read is every waiter's: no one request's deadline ticket
        shared.run(CURRENT.set, None)
        task = loop.create_task(run_in_threadpool(_look_up_key, state, token, digest, cached), context=shared)
        state.key_lookups[digest] = task

        def forget(done: asyncio.Task[Principal]) -> None:
            if state.key_lookups.get(digest) is done:
                del state.key_lookups[digest]
            if not done.cancelled():
                done.exception()  # retrieved: its waiters may all have gone

        task.add_done_callback(forget)
    return await asyncio.shield(task)  # a waiter that leaves does not cancel the others' read


def _look_up_key(state: AppState, token: str, digest: str, cached: tuple[Principal, float] | None) -> Principal:
    """The keys-table read behind current_principal (blocking: run in the thread pool)."""
    try:
        with state.sessions() as session:
            row = auth.authenticate(session, token)
    except OperationalError:
        # The database is unreachable: a key this server checked within OUTAGE_KEY_S still works (no key
        # can be revoked meanwhile), so /metrics and the reads keep answering; others get the 503.
        if cached is None or cached[1] - KEY_CACHE_S + OUTAGE_KEY_S < time.monotonic():
            raise
        return cached[0]
    if row is None:
        state.key_cache.pop(digest, None)
        raise HTTPException(401, detail="unknown or revoked API key", headers=UNAUTHORIZED)
    principal = Principal(name=row.name, role=row.role)
    state.key_cache[digest] = (principal, time.monotonic() + KEY_CACHE_S)
    return principal


StateDep = Annotated[AppState, Depends(get_state)]
SessionDep = Annotated[Session, Depends(get_session)]
PrincipalDep = Annotated[Principal, Depends(current_principal)]
