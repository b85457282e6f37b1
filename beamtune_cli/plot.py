"""`beamtune plot RUN_ID --out FILE`: save a run's figure (the API's /runs/{id}/plot.png, same bytes).

The server draws it: the CLI imports no matplotlib, so it takes as long as one HTTP request.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from beamtune_cli.app import app
from beamtune_cli.client_commands import ApiKey, Url, _api
from service.client import DEFAULT_URL


@app.command()
def plot(
    run_id: Annotated[int, typer.Argument(help="The run.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="PNG file to write.")] = Path("run.png"),
    url: Url = DEFAULT_URL,
    api_key: ApiKey = None,
) -> None:
    """Save a run's learning curve (training) or intensity trace (correction, verification) as PNG."""
    with _api(url, api_key) as client:
        png = client.request("GET", f"/runs/{run_id}/plot.png").content
    out.write_bytes(png)
    typer.echo(f"wrote {out} ({len(png)} bytes)")
