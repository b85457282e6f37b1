"""The control-room page at `/`: static HTML/JS (no build step) that talks to the same API with a key.

The page and its scripts are public (they hold no data); every call they make needs a key.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

WEB = Path(__file__).resolve().parents[1] / "web"


def install(app: FastAPI) -> None:
    app.mount("/static", StaticFiles(directory=WEB / "static"), name="static")

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(WEB / "index.html", media_type="text/html", headers={"Cache-Control": "no-cache"})

    @app.get("/favicon.ico", include_in_schema=False)
    def favicon() -> FileResponse:
        """What a browser (or a bookmark) asks for without reading the page's <link rel=icon>: not a 404."""
        return FileResponse(WEB / "static" / "favicon.svg", media_type="image/svg+xml")
