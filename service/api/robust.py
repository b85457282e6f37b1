"""Fixes from fuzzing the API with schemathesis (tests/ux/test_fuzz.py) and from the bounded-input tests
(tests/service/test_bounds.py).

- Integers beyond 64 bits in a path or query (`offset=10**30`) made the database driver raise
  OverflowError -> 500; they are a 422 now, naming the problem. (Ids and offsets are bounded to the
  columns' ranges by `schemas.DbId` / `schemas.Offset` first; this is the backstop.)
- Content errors (a rejected pickle, an unknown file format) answer 422 with a string detail,
  while FastAPI documents 422 as a list of field errors: the schema now says either.
- Non-finite numbers in a JSON body (`NaN`, `Infinity`, `1e999`): Python's json module reads them,
  PostgreSQL's JSON type refuses them when the row is written (a 500 after validation passed). They are
  refused with a 422 before any route sees the body.
- Request bodies are capped in bytes (JSON ones small, uploads at their setting): a 413 that names the
  setting, before the body is read (declared length) or as soon as it passes the cap (chunked).
- A value the database still refuses (DataError: out of a column's range or length) is a 422, and an
  unreachable database (OperationalError) a 503 with the reason, never a traceback; so are a pool with no
  connection free in time and a database that does not answer at all (service.db.deadline).
"""

from __future__ import annotations

import json
import math
from typing import Any

from fastapi import FastAPI, Request
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DataError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.db.deadline import DatabaseNotAnswering, unavailable


class NonFinite(ValueError):
    """A JSON number that is not a finite float."""


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise NonFinite(text)
    return value


def _refuse_constant(text: str) -> float:
    raise NonFinite(text)


def non_finite_token(body: bytes) -> str | None:
    """The first non-finite number in a JSON document, or None (also for text that is not JSON at all:
    FastAPI answers that with its own 422)."""
    try:
        json.loads(body, parse_float=_finite_float, parse_constant=_refuse_constant)
    except NonFinite as exc:
        return str(exc)
    except ValueError:
        return None
    return None


def _is_json(scope: Scope) -> bool:
    for name, value in scope.get("headers", ()):
        if name == b"content-type":
            media = value.split(b";", 1)[0].strip().lower()
            return media == b"application/json" or media.endswith(b"+json")
    return False


def _error(status: int, loc: list[str], msg: str) -> JSONResponse:
    """FastAPI's shape of a validation error, so clients read one format."""
    return JSONResponse(status_code=status, content={"detail": [{"loc": loc, "msg": msg, "type": "value_error"}]})


class BoundedBodies:
    """ASGI middleware: request bodies capped in bytes, and JSON bodies checked for non-finite numbers.

    A body declared (Content-Length) or found (while read) larger than its cap is answered 413 with a
    JSON detail at once, and the rest is not read. A JSON body (at most `json_bytes`) is read here,
    checked, then handed on unchanged; any other body (uploads are multipart, at most `body_bytes`)
    streams through, counted."""

    def __init__(self, app: ASGIApp, json_bytes: int, body_bytes: int) -> None:
        self.app, self.json_bytes, self.body_bytes = app, json_bytes, body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        is_json = _is_json(scope)
        limit = self.json_bytes if is_json else self.body_bytes
        refusal = JSONResponse(status_code=413, content={"detail": (
            f"a JSON body may have at most {limit} bytes (BEAMTUNE_MAX_JSON_BYTES)" if is_json else
            f"a request body may have at most {limit} bytes (a dataset file: BEAMTUNE_MAX_UPLOAD_BYTES)")})
        declared = next((value for name, value in scope.get("headers", ()) if name == b"content-length"), b"")
        if declared.isdigit() and int(declared) > limit:  # refused before a byte is read
            await refusal(scope, receive, send)
            return
        if is_json:
            await self._json(scope, receive, send, refusal)
        else:
            await self._counted(scope, receive, send, refusal)

    async def _json(self, scope: Scope, receive: Receive, send: Send, refusal: JSONResponse) -> None:
        messages: list[Message] = []
        size = 0
        while True:
            message = await receive()
            messages.append(message)
            if message["type"] != "http.request":
                break
            size += len(message.get("body", b""))
            if size > self.json_bytes:
                await refusal(scope, receive, send)
                return
            if not message.get("more_body", False):
                break
        token = non_finite_token(b"".join(m.get("body", b"") for m in messages if m["type"] == "http.request"))
        if token is not None:
            await _error(422, ["body"], f"'{token}' is not a finite number: JSON numbers must be finite "
                         "(no NaN or Infinity)")(scope, receive, send)
            return
        pending = iter(messages)

        async def replay() -> Message:
            message = next(pending, None)
            return message if message is not None else await receive()

        await self.app(scope, replay, send)

    async def _counted(self, scope: Scope, receive: Receive, send: Send, refusal: JSONResponse) -> None:
        size, started, refused = 0, False, False

        async def counted() -> Message:
            nonlocal size, refused
            if refused:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                size += len(message.get("body", b""))
                if size > self.body_bytes:
                    refused = True
                    if not started:
                        await refusal(scope, receive, send)
                    return {"type": "http.disconnect"}  # the app stops reading; its answer is dropped
            return message

        async def guarded(message: Message) -> None:
            nonlocal started
            if refused:
                return
            started = started or message["type"] == "http.response.start"
            await send(message)

        await self.app(scope, counted, guarded)


def install(app: FastAPI, max_json_bytes: int, max_body_bytes: int) -> None:
    app.add_middleware(BoundedBodies, json_bytes=max_json_bytes, body_bytes=max_body_bytes)

    @app.exception_handler(OverflowError)
    async def _overflow(_: Request, exc: OverflowError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": [
            {"loc": ["request"], "msg": f"a number is out of range: {exc}", "type": "value_error"}]})

    @app.exception_handler(DataError)
    async def _data(_: Request, exc: DataError) -> JSONResponse:
        reason = str(exc.orig).splitlines()[0] if exc.orig is not None else "invalid value"
        return JSONResponse(status_code=422, content={"detail": [
            {"loc": ["request"], "msg": f"a value does not fit the database: {reason}", "type": "value_error"}]})

    @app.exception_handler(OperationalError)
    async def _unavailable(_: Request, exc: OperationalError) -> JSONResponse:
        reason = str(exc.orig).strip().splitlines()[0] if exc.orig is not None else "unreachable"
        return JSONResponse(status_code=503, headers={"Retry-After": "5"},
                            content={"detail": f"the database is unavailable, try again shortly: {reason}"})

    @app.exception_handler(DatabaseNotAnswering)
    async def _not_answering(_: Request, exc: DatabaseNotAnswering) -> JSONResponse:
        return unavailable(str(exc))

    @app.exception_handler(PoolTimeout)
    async def _pool(_: Request, exc: PoolTimeout) -> JSONResponse:
        return unavailable("no database connection came free in time", "BEAMTUNE_DB_POOL_TIMEOUT_S")

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            error = schema.get("components", {}).get("schemas", {}).get("HTTPValidationError")
            if error is not None:
                listed = error["properties"]["detail"]
                error["properties"]["detail"] = {"anyOf": [listed, {"type": "string"}], "title": "Detail"}
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
