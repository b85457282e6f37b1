"""Server-side commands: `beamtune serve`, `worker`, `scheduler`, `db upgrade` / `db current`.

Each long-running command says in one line when it is ready and what it serves (URL, database,
queues), with passwords hidden. Heavy imports (SQLAlchemy, uvicorn, the app) wait for the command.
"""

from __future__ import annotations

import datetime as dt
import json
import threading
import time
import urllib.parse
from typing import TYPE_CHECKING, Annotated

import typer

from beamtune_cli.app import app

if TYPE_CHECKING:
    from sqlalchemy import Engine

    from service.settings import Settings

db_app = typer.Typer(help="Database schema (Alembic migrations).", no_args_is_help=True)
app.add_typer(db_app, name="db")


def _fail(message: str) -> None:
    typer.echo(f"beamtune: error: {message}", err=True)
    raise typer.Exit(2)


def hide_password(url: str) -> str:
    """The URL as it may be printed: 'postgresql://beamtune:***@db/beamtune'."""
    parts = urllib.parse.urlsplit(url)
    if parts.password is None:
        return url
    netloc = parts.netloc.rsplit("@", 1)
    user = netloc[0].split(":", 1)[0]
    return urllib.parse.urlunsplit(parts._replace(netloc=f"{user}:***@{netloc[1]}"))


def _jobs_line(settings: Settings) -> str:
    if settings.redis_url is None:
        return "jobs in this process (embedded mode, no BEAMTUNE_REDIS_URL)"
    return f"jobs on {hide_password(settings.redis_url)} queues {settings.machine_queue}, {settings.offline_queue}"


def _ready(line: str) -> None:
    typer.echo(f"beamtune: {line}", err=True)


def _checked_engine() -> Engine:
    from service.db import migrate
    from service.db.engine import make_engine
    from service.settings import get_settings

    settings = get_settings()
    engine = make_engine(settings.database_url)
    try:
        migrate.check_current(engine)
    except migrate.DatabaseBehind as exc:
        _fail(str(exc))
    except Exception as exc:
        _fail(f"cannot open the database {engine.url.render_as_string(hide_password=True)}: {str(exc).splitlines()[0]}")
    return engine


@db_app.command("upgrade")
def db_upgrade(revision: Annotated[str, typer.Argument(help="Target revision (default: newest).")] = "head") -> None:
    """Migrate the database at BEAMTUNE_DATABASE_URL to the code's schema."""
    from service.db import migrate
    from service.db.engine import make_engine
    from service.settings import get_settings

    url = get_settings().database_url
    try:
        migrate.upgrade(url, revision)
    except Exception as exc:
        _fail(f"migration failed: {str(exc).splitlines()[0]}")
    engine = make_engine(url)
    typer.echo(f"database at revision {migrate.current_revision(engine)} (head {migrate.head_revision(url)})")


@db_app.command("current")
def db_current() -> None:
    """Show the database's schema revision and whether it is current."""
    from service.db import migrate
    from service.db.engine import make_engine
    from service.settings import get_settings

    url = get_settings().database_url
    engine = make_engine(url)
    try:
        current = migrate.current_revision(engine)
    except Exception as exc:
        _fail(f"cannot open the database: {str(exc).splitlines()[0]}")
        return
    head = migrate.head_revision(url)
    state = "up to date" if current == head else "behind: run `beamtune db upgrade`"
    typer.echo(f"{current or 'empty'} (head {head}): {state}")
    if current != head:
        raise typer.Exit(1)


def _say_when_healthy(base: str, line: str, timeout: float = 120.0) -> None:
    """Print `line` once GET {base}/health answers 200 (from a daemon thread: uvicorn owns the main one)."""
    import urllib.request

    def probe() -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(f"{base}/health", timeout=1) as answer:
                    if answer.status == 200:
                        _ready(line)
                        return
            except OSError:
                pass
            time.sleep(0.1)

    threading.Thread(target=probe, name="ready-line", daemon=True).start()


@app.command()
def serve(
    host: Annotated[str, typer.Option(help="Address to listen on.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=1, max=65535, help="TCP port to listen on.")] = 8000,
    workers: Annotated[int, typer.Option(
        min=1, max=64, help="uvicorn worker processes (more than 1 needs BEAMTUNE_REDIS_URL: embedded jobs run "
        "in the one API process).")] = 1,
    log_level: Annotated[str, typer.Option(help="uvicorn's log level: critical, error, warning, info, debug.")]
    = "warning",
) -> None:
    """Run the API. Without BEAMTUNE_REDIS_URL, jobs run in this process."""
    import uvicorn

    from service.settings import get_settings

    settings = get_settings()
    engine = _checked_engine()
    if workers > 1 and settings.redis_url is None:
        _fail("--workers above 1 needs BEAMTUNE_REDIS_URL: without Redis the jobs run inside the API process, "
              "and there must be one of it")
    probe_host = "127.0.0.1" if host in ("0.0.0.0", "::", "") else host
    shown = f"[{host}]" if ":" in host else host
    _say_when_healthy(f"http://{probe_host}:{port}",
                      f"API ready at http://{shown}:{port} ({workers} worker{'s' if workers > 1 else ''}; database "
                      f"{engine.url.render_as_string(hide_password=True)}; {_jobs_line(settings)})")
    engine.dispose()
    if workers == 1:
        from service.api.app import create_app

        uvicorn.run(create_app(settings), host=host, port=port, log_level=log_level, access_log=False)
    else:  # each worker process builds its app from the same environment
        uvicorn.run("service.api.app:create_app", factory=True, workers=workers, host=host, port=port,
                    log_level=log_level, access_log=False)


@app.command()
def worker(
    queues: Annotated[str, typer.Option(help="Comma-separated: machine, offline.")] = "machine,offline",
    burst: Annotated[bool, typer.Option(help="Exit when the queues are empty.")] = False,
    name: Annotated[str | None, typer.Option(help="Worker name (default host:pid).")] = None,
) -> None:
    """Run an RQ worker for the service's queues (jobs run in this process, one at a time)."""
    from service.settings import get_settings
    from service.worker import run_worker

    settings = get_settings()
    engine = _checked_engine()
    database = engine.url.render_as_string(hide_password=True)
    engine.dispose()

    def ready(worker_name: str, queue_names: list[str]) -> None:
        assert settings.redis_url is not None  # run_worker refuses to start without it
        _ready(f"worker {worker_name} ready: queues {', '.join(queue_names)} on {hide_password(settings.redis_url)}; "
               f"database {database}")

    try:
        run_worker(settings, [q.strip() for q in queues.split(",") if q.strip()], burst=burst, name=name,
                   on_ready=ready)
    except ValueError as exc:
        _fail(str(exc))


@app.command()
def scheduler(
    interval: Annotated[float, typer.Option(min=0.1, help="Seconds between ticks.")] = 5.0,
    once: Annotated[bool, typer.Option(help="One tick, print what it did, exit.")] = False,
) -> None:
    """Fire due cron schedules and drive their train -> verify -> promote pipelines; fail dead runs."""
    from service.db.engine import make_sessionmaker
    from service.locks import redis_client
    from service.runs.reconcile import make_dispatcher
    from service.scheduler import Scheduler, SchedulerHeartbeat, run_forever
    from service.settings import get_settings

    settings = get_settings()
    engine = _checked_engine()
    sched = Scheduler(make_sessionmaker(engine), make_dispatcher(settings), settings)
    if once:
        typer.echo(json.dumps(sched.tick(dt.datetime.now(dt.UTC))))
        return
    _ready(f"scheduler ready: a tick every {interval:g} s; database {engine.url.render_as_string(hide_password=True)}; "
           f"{_jobs_line(settings)}")
    heartbeat = None if settings.redis_url is None else SchedulerHeartbeat(
        redis_client(settings.redis_url, socket_timeout=2, socket_connect_timeout=2), settings.queue_prefix)
    stop = threading.Event()
    try:
        run_forever(sched, interval, stop, heartbeat=heartbeat)
    except KeyboardInterrupt:
        stop.set()


