"""Service configuration from the environment (prefix BEAMTUNE_), so every process agrees.

The API, the workers and the scheduler are separate processes, possibly on separate
hosts; they share nothing but these settings, the database and Redis.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class AuthSettings(BaseSettings):
    """API keys (service/auth.py). On by default; off only by BEAMTUNE_AUTH_DISABLED=1, which logs a warning."""

    model_config = SettingsConfigDict(env_prefix="BEAMTUNE_AUTH_", extra="ignore")

    disabled: bool = False  # true: every caller is an anonymous admin (a laptop, never a control room)


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="BEAMTUNE_", extra="ignore")

    database_url: str = "sqlite:///beamtune.db"  # relative: a file in the working directory
    redis_url: str | None = None  # unset: embedded mode, jobs run in threads of the API process
    machines: Path | None = None  # machines file (TOML); unset: the built-in fermi-sim
    queue_prefix: str = Field("beamtune", min_length=1)  # RQ queue names and Redis keys start with it
    heartbeat_s: float = Field(1.0, gt=0)  # how often a running job writes its heartbeat and progress
    stale_after_s: float = Field(10.0, gt=0)  # a running run without heartbeat for this long is failed
    lock_lease_s: float = Field(10.0, gt=0)  # machine lock lease, renewed by the job's heartbeat
    # True: each transition's commit waits for the disk flush (PostgreSQL synchronous_commit=on);
    # False: the commit is visible and atomic at once, the flush follows within ~0.6 s (server crash window).
    durable_commits: bool = True
    # Bounds on what one request may cost (tests/service/test_bounds.py): uploads in bytes and in decoded
    # numbers (checked before anything is decoded in full: a small file must not expand to gigabytes), JSON
    # bodies in bytes, live event streams per API key and in all (each costs a database read per tick).
    max_upload_bytes: int = Field(64 * 1024 * 1024, ge=1)  # a dataset file, as uploaded
    max_upload_values: int = Field(10_000_000, ge=1)  # numbers in a dataset once decoded (8 bytes each)
    max_json_bytes: int = Field(1024 * 1024, ge=1)  # a JSON request body
    max_streams_per_key: int = Field(10, ge=1)  # open GET /runs/{id}/events streams per API key
    max_streams: int = Field(100, ge=1)  # open event streams in this API process
    operator_streams: int = Field(10, ge=0)  # of those, kept for operators and admins (viewers get the rest)
    # The live machines view (service.live_machines): one sample per machine every live_period_s while watched.
    live_period_s: float = Field(1.0, gt=0, le=60)
    # GET /runs/{id} and GET /machines/{name}/state answers shared by one API process's requests for this
    # long (service.api.polled_views); 0: every request reads anew.
    poll_cache_s: float = Field(0.25, ge=0, le=5)
    # Database deadlines (PostgreSQL; service.db.engine, service.db.deadline): waits to connect and for a pooled
    # connection, a statement timeout (0: none), and the API's client-side deadline: once the database has not
    # answered for db_deadline_s, each unanswered request gets a 503 with the reason (0: off). It is below 2 s
    # so that every route answers within 2 s whatever the database does.
    db_connect_timeout_s: float = Field(2.0, gt=0)
    db_pool_timeout_s: float = Field(5.0, gt=0)
    db_statement_timeout_s: float = Field(60.0, ge=0)
    db_deadline_s: float = Field(1.5, ge=0)
    auth: AuthSettings = Field(default_factory=AuthSettings)

    @property
    def machine_queue(self) -> str:
        return f"{self.queue_prefix}-machine"

    @property
    def offline_queue(self) -> str:
        return f"{self.queue_prefix}-offline"


def get_settings() -> Settings:
    """Fresh settings from the current environment (cheap; tests change the environment)."""
    return Settings()


def known_machines(settings: Settings) -> dict[str, Any]:
    """The machines these settings serve: the built-in ones, or those of the machines file."""
    from machine_interface.config import load_machines

    return dict(load_machines(settings.machines))
