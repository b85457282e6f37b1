"""The FastAPI application: versioned under /api/v1, OpenAPI at /docs.

`create_app` refuses a database whose schema is behind the code (one line: run
`beamtune db upgrade`). In embedded mode (no Redis) the same job code runs in threads of
this process; in either mode a background thread fails runs whose heartbeat stopped.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import Depends, FastAPI

from service import metrics
from service.api import errors, robust, web
from service.api.deps import AppState, current_principal
from service.api.polled_views import PolledViews
from service.api.routers import audit, datasets, health, keys, live, machines, policies, runs, schedules
from service.db.deadline import DatabaseDeadline, DatabaseWatch
from service.db.engine import make_engine, make_sessionmaker
from service.db.migrate import check_current
from service.live_machines import MachineSampler, RedisShare, Samplers
from service.locks import redis_client
from service.loops import TickGuard, run_every
from service.runs.lifecycle import engine_for, reap_stale_runs
from service.runs.reconcile import make_dispatcher, reconcile_queued
from service.settings import Settings, get_settings, known_machines

API_PREFIX = "/api/v1"
log = logging.getLogger("beamtune.api")


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    engine = engine_for(settings.database_url)
    check_current(engine)  # raises DatabaseBehind before anything listens
    state = AppState(settings=settings, engine=engine, sessions=make_sessionmaker(engine),
                     dispatcher=make_dispatcher(settings), views=PolledViews(settings.poll_cache_s))
    if engine.dialect.name != "sqlite" and settings.db_deadline_s > 0:  # SQLite is a local file: it answers
        probe = make_engine(settings.database_url, pool_size=1, max_overflow=0, pool_pre_ping=False)
        state.db_watch = DatabaseWatch(engine, probe, settings.db_deadline_s)
    live_redis = redis_client(settings.redis_url, socket_timeout=2) if settings.redis_url else None

    def sampler(name: str) -> MachineSampler:
        # with Redis, one sampler per machine across the API processes (service.live_machines.RedisShare)
        share = None if live_redis is None else RedisShare(live_redis, settings.queue_prefix, name,
                                                           lease_s=3 * settings.live_period_s)
        return MachineSampler(known_machines(settings)[name], engine, state.sessions,
                              period_s=settings.live_period_s, share=share)

    state.samplers = Samplers(sampler)
    # the reaper re-enqueues what an outage stranded: back within half a machine lease of the outage's end
    reaper_period = min(2.0, settings.stale_after_s / 2)
    state.reaper = reaper_ticks = TickGuard("reaper", log, max_backoff_s=max(reaper_period, settings.lock_lease_s / 2))
    stop = threading.Event()

    def reap() -> None:
        reap_stale_runs(state.sessions, settings.stale_after_s)
        reconcile_queued(state.sessions, state.dispatcher)

    def reaper() -> None:
        # a database or Redis outage costs ticks, backed off, never the reaper (service.loops)
        if not stop.wait(reaper_period):
            run_every(reaper_ticks, reap, reaper_period, stop)

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        thread = threading.Thread(target=reaper, name="reaper", daemon=True)
        thread.start()
        if state.db_watch is not None:
            state.db_watch.start()
        yield
        stop.set()
        if state.db_watch is not None:
            state.db_watch.stop()
        thread.join(timeout=5)
        if state.samplers is not None:
            state.samplers.stop()

    app = FastAPI(
        title="Beamtune", version="1.0", lifespan=lifespan,
        description="Train, verify and run accelerator-tuning agents; every real transition is stored in SQL.",
    )
    app.state.beamtune = state
    errors.install(app)
    if state.db_watch is not None:  # innermost of the middlewares: the latency histogram sees its 503s
        app.add_middleware(DatabaseDeadline, watch=state.db_watch, exempt=("/health", f"{API_PREFIX}/health"))
    if settings.auth.disabled:
        log.warning("authentication is DISABLED (BEAMTUNE_AUTH_DISABLED): every caller is an anonymous admin")
    protected = [Depends(current_principal)]  # every route but /health needs a key (roles: deps.required_role)
    app.include_router(health.router, prefix=API_PREFIX)
    for module in (machines, runs, policies, datasets, schedules, keys, live, audit):
        app.include_router(module.router, prefix=API_PREFIX, dependencies=protected)
    app.include_router(health.router)  # /health too, for load balancers
    metrics.install(app, state)
    web.install(app)
    # a dataset upload is the largest body: its file plus the multipart framing and form fields
    robust.install(app, max_json_bytes=settings.max_json_bytes, max_body_bytes=settings.max_upload_bytes + 64 * 1024)
    return app
