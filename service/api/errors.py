"""Bad input is a 4xx with a JSON `detail`, never a 500 with a traceback."""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import IntegrityError

from agents.data import BufferTooLarge, InvalidBufferError, UnsafePickleError
from machine_interface.errors import ConfigError
from machine_interface.suggest import unknown_name
from service.runs.create import QueueUnavailable
from service.runs.requests import RunSpecError
from service.settings import known_machines


class UnknownMachine(HTTPException):
    """A 404 for a machine name that the machines file lacks; its handler (which has the settings) lists
    the known machines and the closest one, so every route's 404 helps the caller who mistyped."""

    def __init__(self, name: str) -> None:
        super().__init__(404, detail=f"no machine '{name}'")
        self.name = name


MAX_DETAIL = 1000  # characters of one error message in an answer


def capped(text: str, limit: int = MAX_DETAIL) -> str:
    """An error message cut to `limit` characters: a message that quotes an upload must not become the upload
    (a 5 MB value made a 26 MB answer)."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text) - limit:,} more characters cut)"


def field_errors(errors: Any) -> list[dict[str, Any]]:
    """FastAPI's 422 list without each error's `input` (the value refused, which may be megabytes of a form
    field or body) and with capped messages: the location, the type and the message name the problem."""
    out = []
    for error in errors:
        item = {key: value for key, value in dict(error).items() if key not in ("input", "url")}
        if len(str(item.get("ctx", ""))) > 200:  # ctx says the bound broken (max_length: 256), briefly or not at all
            del item["ctx"]
        item["msg"] = capped(str(item.get("msg", "")))
        item["loc"] = [capped(str(part), 128) if isinstance(part, str) else part for part in item.get("loc", ())]
        out.append(item)
    return out


def not_found(what: str, key: object) -> HTTPException:
    if what == "machine":
        return UnknownMachine(str(key))
    return HTTPException(404, detail=f"no {what} '{key}'")


def install(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def _fields(_: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": jsonable_encoder(field_errors(exc.errors()))})

    @app.exception_handler(RunSpecError)
    async def _spec(_: Request, exc: RunSpecError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": exc.detail()})

    @app.exception_handler(UnknownMachine)
    async def _unknown_machine(request: Request, exc: UnknownMachine) -> JSONResponse:
        try:
            detail = unknown_name("machine", exc.name, known_machines(request.app.state.beamtune.settings))
        except ConfigError:
            detail = str(exc.detail)
        return JSONResponse(status_code=404, content={"detail": detail})

    @app.exception_handler(UnsafePickleError)
    @app.exception_handler(InvalidBufferError)
    async def _buffer(_: Request, exc: ValueError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": capped(str(exc))})

    @app.exception_handler(BufferTooLarge)
    async def _too_large(_: Request, exc: BufferTooLarge) -> JSONResponse:
        return JSONResponse(status_code=413, content={"detail": f"{capped(str(exc))} (BEAMTUNE_MAX_UPLOAD_VALUES)"})

    @app.exception_handler(ConfigError)
    async def _config(_: Request, exc: ConfigError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": capped(str(exc))})

    @app.exception_handler(QueueUnavailable)
    async def _queue(_: Request, exc: QueueUnavailable) -> JSONResponse:
        return JSONResponse(status_code=503, content={"detail": str(exc)}, headers={"Retry-After": "5"})

    @app.exception_handler(IntegrityError)
    async def _conflict(_: Request, exc: IntegrityError) -> JSONResponse:
        return JSONResponse(status_code=409, content={"detail": f"conflicts with stored data: {exc.orig}"})
