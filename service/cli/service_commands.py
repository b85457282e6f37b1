"""Server-side commands: `beamtune serve`, `worker`, `scheduler`, `db upgrade` / `db current`."""

from __future__ import annotations

import datetime as dt
import json
import threading
from typing import Annotated

import typer

from service.cli.app import app
from service.db import migrate
from service.db.engine import make_engine
from service.settings import get_settings

db_app = typer.Typer(help="Database schema (Alembic migrations).", no_args_is_help=True)
app.add_typer(db_app, name="db")


def _fail(message: str) -> None:
    typer.echo(f"beamtune: error: {message}", err=True)
    raise typer.Exit(2)


def _checked_engine() -> object:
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
def db_upgrade(revision: Annotated[str, typer.Argument(help="target revision")] = "head") -> None:
    """Migrate the database at BEAMTUNE_DATABASE_URL to the code's schema."""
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


@app.command()
def serve(
    host: Annotated[str, typer.Option(help="Address to listen on.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=1, max=65535)] = 8000,
    log_level: Annotated[str, typer.Option()] = "warning",
) -> None:
    """Run the API (one uvicorn worker). Without BEAMTUNE_REDIS_URL, jobs run in this process."""
    import uvicorn

    from service.api.app import create_app

    _checked_engine()
    application = create_app(get_settings())
    uvicorn.run(application, host=host, port=port, log_level=log_level, access_log=False)


@app.command()
def worker(
    queues: Annotated[str, typer.Option(help="Comma-separated: machine, offline.")] = "machine,offline",
    burst: Annotated[bool, typer.Option(help="Exit when the queues are empty.")] = False,
    name: Annotated[str | None, typer.Option(help="Worker name (default host:pid).")] = None,
) -> None:
    """Run an RQ worker for the service's queues (jobs run in this process, one at a time)."""
    from service.worker import run_worker

    settings = get_settings()
    _checked_engine()
    try:
        run_worker(settings, [q.strip() for q in queues.split(",") if q.strip()], burst=burst, name=name)
    except ValueError as exc:
        _fail(str(exc))


@app.command()
def scheduler(
    interval: Annotated[float, typer.Option(min=0.1, help="Seconds between ticks.")] = 5.0,
    once: Annotated[bool, typer.Option(help="One tick, print what it did, exit.")] = False,
) -> None:
    """Fire due cron schedules and drive their train -> verify -> promote pipelines; fail dead runs."""
    from service.db.engine import make_sessionmaker
    from service.jobs import make_dispatcher
    from service.scheduler import Scheduler, run_forever

    settings = get_settings()
    engine = _checked_engine()
    sched = Scheduler(make_sessionmaker(engine), make_dispatcher(settings), settings)  # type: ignore[arg-type]
    if once:
        typer.echo(json.dumps(sched.tick(dt.datetime.now(dt.UTC))))
        return
    stop = threading.Event()
    try:
        run_forever(sched, interval, stop)
    except KeyboardInterrupt:
        stop.set()
