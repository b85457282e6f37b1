"""Fixes from fuzzing the API with schemathesis (tests/ux/test_fuzz.py).

- Integers beyond 64 bits in a path or query (`offset=10**30`) made the database driver raise
  OverflowError -> 500; they are a 422 now, naming the problem.
- Content errors (a rejected pickle, an unknown file format) answer 422 with a string detail,
  while FastAPI documents 422 as a list of field errors: the schema now says either.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI, Request
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse


def install(app: FastAPI) -> None:
    @app.exception_handler(OverflowError)
    async def _overflow(_: Request, exc: OverflowError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": [
            {"loc": ["request"], "msg": f"a number is out of range: {exc}", "type": "value_error"}]})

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
