"""`beamtune keys create|list|revoke`: API keys, written straight to the database (BEAMTUNE_DATABASE_URL).

Direct database access (not HTTP) so the first admin key can be made before any key exists.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Annotated

import typer

from beamtune_cli.app import app
from beamtune_cli.service_commands import _checked_engine

if TYPE_CHECKING:
    from sqlalchemy.orm import Session, sessionmaker

keys_app = typer.Typer(help="API keys and their roles (viewer, operator, admin).", no_args_is_help=True)
app.add_typer(keys_app, name="keys")
AsJson = Annotated[bool, typer.Option("--json", help="Print JSON.")]


def _sessions() -> sessionmaker[Session]:
    from service.db.engine import make_sessionmaker

    return make_sessionmaker(_checked_engine())


def _fail(message: str) -> None:
    typer.echo(f"beamtune: error: {message}", err=True)
    raise typer.Exit(2)


@keys_app.command("create")
def create(
    name: Annotated[str, typer.Argument(help="Who or what uses the key; it names the key in the audit log.")],
    role: Annotated[str, typer.Option(help="viewer, operator or admin.")] = "viewer",
    as_json: AsJson = False,
) -> None:
    """Create a key and print it once (only its sha256 is stored: it cannot be shown again)."""
    from service import auth

    with _sessions()() as session:
        try:
            row, token = auth.create_key(session, name, role)
        except auth.KeyError_ as exc:
            _fail(str(exc))
            return
    if as_json:
        typer.echo(json.dumps({"name": row.name, "role": row.role, "key": token}))
    else:
        typer.echo(token)
        typer.echo(f"key '{row.name}' ({row.role}) created; store it now, it is not shown again", err=True)


@keys_app.command("list")
def list_(as_json: AsJson = False) -> None:
    """List keys (names, roles, dates; never the keys)."""
    from rich.console import Console
    from rich.table import Table

    from service import auth

    with _sessions()() as session:
        rows = auth.list_keys(session)
    items = [{"name": r.name, "role": r.role, "created_at": r.created_at.isoformat(),
              "revoked_at": r.revoked_at.isoformat() if r.revoked_at else None} for r in rows]
    if as_json:
        typer.echo(json.dumps(items))
        return
    table = Table("name", "role", "created", "revoked")
    for item in items:
        created, revoked_at = str(item["created_at"])[:19], str(item["revoked_at"] or "")[:19]
        table.add_row(str(item["name"]), str(item["role"]), created, revoked_at)
    Console().print(table)


@keys_app.command("revoke")
def revoke(name: Annotated[str, typer.Argument(help="The key's name.")]) -> None:
    """Revoke a key: it is refused (401) from the next request on; the row stays for the audit trail."""
    from service import auth

    with _sessions()() as session:
        try:
            row = auth.revoke_key(session, name)
        except auth.KeyError_ as exc:
            _fail(str(exc))
            return
    typer.echo(f"key '{row.name}' revoked")
