"""Schemathesis fuzzes the OpenAPI schema against a running uvicorn server with an admin key:
no 500s, every response conforms to the documented schema and content type.

Bounded (a few examples per operation) so it fits the suite; embedded mode on SQLite. Random
strings almost never name a real machine, so the fuzzer does not start machine jobs. The long run
(`python -m benchmarks.api_fuzz`) calls this file again and again with an operator key and fresh seeds
(BEAMTUNE_FUZZ_ROLE, BEAMTUNE_FUZZ_RANDOM).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import content_type_conformance, not_a_server_error, response_schema_conformance

from tests.databases import migrated_sqlite
from tests.ux.conftest import serve_api

EXAMPLES = int(os.environ.get("BEAMTUNE_FUZZ_EXAMPLES", "8"))
ROLE = os.environ.get("BEAMTUNE_FUZZ_ROLE", "admin")
RANDOM = os.environ.get("BEAMTUNE_FUZZ_RANDOM") == "1"  # the seed from --hypothesis-seed, not derandomized


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, str]]:
    with serve_api(tmp_path_factory.mktemp("fuzz"), {"fuzzer-7f3a9c": ROLE}) as (base, tokens):
        yield base, tokens["fuzzer-7f3a9c"]


def _openapi() -> dict:
    """The served schema, from the app itself (collection time; the calls go to the live server)."""
    from service.api.app import create_app
    from service.settings import Settings

    with tempfile.TemporaryDirectory() as tmp:
        url = migrated_sqlite(Path(tmp) / "schema.db")
        document: dict = create_app(Settings(database_url=url)).openapi()
    return document


schema = schemathesis.openapi.from_dict(_openapi())


@pytest.mark.slow
@schema.parametrize()
@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), derandomize=not RANDOM)
def test_api_fuzz(case: schemathesis.Case, live: tuple[str, str]) -> None:
    base, token = live
    if case.path.endswith("/events"):
        case.query = {**(case.query or {}), "interval": 0.1}
    case.call_and_validate(base_url=base, headers={"X-API-Key": token}, timeout=30,
                           checks=[not_a_server_error, response_schema_conformance, content_type_conformance])
