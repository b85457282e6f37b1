"""Prometheus metrics (`GET /metrics`): read from SQL at scrape time, so every API replica agrees.

Runs by kind and status, real machine steps, corrections and their success, the latest
intensity per machine, queue depth (RQ, or queued runs in embedded mode), request latency.
During a database or Redis outage the scrape still answers: `beamtune_up{component}` is 0 and
the families read from that component are left out until it is back.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.exposition import CONTENT_TYPE_LATEST, generate_latest
from redis.exceptions import RedisError
from sqlalchemy import func, select
from sqlalchemy.exc import SQLAlchemyError
from starlette.responses import Response

from service.db.deadline import DatabaseNotAnswering
from service.db.models import FINISHED_STATUSES, Run, RunStatus, TransitionRow


class ServiceCollector:
    def __init__(self, state: Any) -> None:
        self.state = state  # service.api.deps.AppState

    def collect(self) -> Iterator[Metric]:
        runs = GaugeMetricFamily("beamtune_runs", "Runs by kind and status", labels=["kind", "status"])
        steps = CounterMetricFamily("beamtune_machine_steps", "Real transitions recorded per machine",
                                    labels=["machine"])
        corrections = CounterMetricFamily("beamtune_corrections", "Finished corrections by machine and outcome",
                                          labels=["machine", "outcome"])
        intensity = GaugeMetricFamily("beamtune_intensity", "Latest recorded intensity / reference per machine",
                                      labels=["machine"])
        queue = GaugeMetricFamily("beamtune_queue_depth", "Jobs waiting per queue", labels=["queue"])
        up = GaugeMetricFamily("beamtune_up", "Whether the database and Redis answered this scrape (1) or not (0); "
                               "the metrics read from one that did not are left out", labels=["component"])
        sql: tuple[Metric, ...] = (runs, steps, corrections, intensity)
        down = self.state.database_down()
        try:
            if down is not None:  # a silent database: no read that would wait on it
                raise DatabaseNotAnswering(down)
            queued = self._read_sql(runs, steps, corrections, intensity)
        except (SQLAlchemyError, DatabaseNotAnswering):  # an outage is reported, not raised: a 500 would hide the rest
            up.add_metric(["database"], 0)
            sql, queued = (), None
        else:
            up.add_metric(["database"], 1)
        settings = self.state.settings
        if settings.redis_url:
            from rq import Queue

            from service.locks import redis_client

            client = redis_client(settings.redis_url, socket_timeout=2, socket_connect_timeout=2)
            try:
                depths = [(name, len(Queue(name, connection=client)))
                          for name in (settings.machine_queue, settings.offline_queue)]
            except RedisError:
                up.add_metric(["redis"], 0)
            else:
                up.add_metric(["redis"], 1)
                for name, depth in depths:
                    queue.add_metric([name], depth)
            finally:
                client.close()
        elif queued is not None:
            queue.add_metric(["embedded"], queued)
        yield from (*sql, queue, up)

    def _read_sql(self, runs: GaugeMetricFamily, steps: CounterMetricFamily, corrections: CounterMetricFamily,
                  intensity: GaugeMetricFamily) -> int:
        """The SQL-backed families, filled in place; returns the number of queued runs."""
        with self.state.sessions() as session:
            for kind, status, n in session.execute(select(Run.kind, Run.status, func.count()).group_by(Run.kind,
                                                                                                       Run.status)):
                runs.add_metric([kind, status], n)
            for machine, n in session.execute(select(Run.machine, func.count(TransitionRow.id))
                                              .join(Run, Run.id == TransitionRow.run_id)
                                              .where(TransitionRow.source == "real").group_by(Run.machine)):
                steps.add_metric([machine], n)
            outcomes: dict[tuple[str, str], int] = {}
            for machine, status in session.execute(
                select(Run.machine, Run.status).where(Run.kind == "correct",
                                                                   Run.status.in_(FINISHED_STATUSES))
            ):
                outcome = {RunStatus.SUCCEEDED: "success", RunStatus.NOT_REACHED: "no_success"}.get(status, status)
                outcomes[(machine, outcome)] = outcomes.get((machine, outcome), 0) + 1
            for (machine, outcome), n in sorted(outcomes.items()):
                corrections.add_metric([machine, outcome], n)
            last = (select(Run.machine, func.max(TransitionRow.id).label("id"))
                    .join(Run, Run.id == TransitionRow.run_id).where(TransitionRow.intensity.is_not(None))
                    .group_by(Run.machine).subquery())
            for machine, value in session.execute(select(last.c.machine, TransitionRow.intensity)
                                                  .join(TransitionRow, TransitionRow.id == last.c.id)):
                intensity.add_metric([machine], float(value))
            queued = session.scalar(select(func.count()).where(Run.status == RunStatus.QUEUED)) or 0
        return int(queued)


class LatencyMiddleware:
    """Each API request's latency into `latency`, labelled by route template, method and status.

    A plain ASGI middleware rather than `@app.middleware("http")` (Starlette's BaseHTTPMiddleware): that
    one runs every request through an extra task and memory streams, which cost ~10 % of a simple GET's
    CPU in the bench service profile (benchmarks/decisions/030-api-first-cuts-under-load.md)."""

    def __init__(self, app: Any, latency: Histogram) -> None:
        self.app, self.latency = app, latency

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500  # what the client gets if the app raises before it answers

        async def send_status(message: dict[str, Any]) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            route = scope.get("route")
            template = getattr(route, "path_format", None) or "unmatched"  # templates, not raw paths: bounded labels
            if scope["path"].startswith("/api/v1/") and not template.startswith("/api/v1"):
                template = "/api/v1" + template  # an included router's route knows only its own part
            if not template.endswith("/events"):  # a stream's duration is the run's, not a latency
                self.latency.labels(scope["method"], template, str(status)).observe(time.perf_counter() - start)


def install(app: Any, state: Any) -> CollectorRegistry:
    """A registry per app (tests make many apps), the latency middleware and the /metrics route."""
    from fastapi import Depends

    from service.api.deps import current_principal

    registry = CollectorRegistry()
    registry.register(ServiceCollector(state))
    latency = Histogram("beamtune_http_request_duration_seconds", "API request latency", ["method", "route", "status"],
                        registry=registry, buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10))

    app.add_middleware(LatencyMiddleware, latency=latency)

    @app.get("/metrics", tags=["health"], response_class=Response, dependencies=[Depends(current_principal)],
             responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}})
    def metrics() -> Response:
        """Prometheus exposition format (needs a viewer key: scrape with `authorization: bearer`)."""
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)

    return registry
