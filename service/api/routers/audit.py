"""The audit log: every actuator write, by which run and API key, from which raw setting to which,
every fault injected into a simulated machine (`event` 'fault:<kind>', no run), and every promotion,
schedule change and key change (with `details`, no setting).

Viewer role (deps.required_role: a GET): the control room must be able to see who moved the
machine; rows hold key *names*, never keys. Rows are written by `service.store.AuditListener`,
a write listener of the job's `SafeMachine`, so ramps and restores on abort are logged too.
"""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query
from pydantic import BaseModel, ConfigDict, field_validator
from sqlalchemy import func, or_, select

from service.api.deps import SessionDep
from service.api.schemas import DbId, Limit, Offset, Page
from service.db.models import AuditEvent

router = APIRouter(prefix="/audit", tags=["audit"])


class AuditOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    time: dt.datetime
    machine: str | None  # None: a key change
    run_id: int | None
    api_key_name: str | None
    old_raw: list[float] | None  # None: not an actuator event
    new_raw: list[float] | None
    # a run's 'write', 'fault:<kind>' for an injected fault (simulators), 'promote', 'promote:forced',
    # 'schedule:create', 'schedule:delete', 'key:create', 'key:revoke'
    event: str = "write"
    details: dict[str, Any] | None = None  # what a promotion, schedule or key change changed

    @field_validator("time")
    @classmethod
    def _utc_time(cls, value: dt.datetime) -> dt.datetime:
        """SQLite returns naive datetimes; they were stored in UTC, and RFC 3339 needs the offset."""
        return value.replace(tzinfo=dt.UTC) if value.tzinfo is None else value


def _utc(value: dt.datetime | None) -> dt.datetime | None:
    """A time without offset is read as UTC (rows are stored in UTC)."""
    if value is not None and value.tzinfo is None:
        return value.replace(tzinfo=dt.UTC)
    return value


@router.get("")
def list_audit(
    session: SessionDep,
    machine: str | None = None,
    run: Annotated[DbId | None, Query(description="run id")] = None,
    key: Annotated[str | None, Query(description="API key name")] = None,
    event: Annotated[str | None, Query(description="'promote' matches promote and promote:forced, 'key' every key "
                                                   "change; 'key:revoke' only that")] = None,
    since: Annotated[dt.datetime | None, Query(description="ISO time, inclusive")] = None,
    until: Annotated[dt.datetime | None, Query(description="ISO time, exclusive")] = None,
    limit: Limit = 100,
    offset: Offset = 0,
) -> Page[AuditOut]:
    """Writes in the order they happened (oldest first), filtered, one page at a time."""
    since, until = _utc(since), _utc(until)
    if since is not None and until is not None and since >= until:
        raise HTTPException(422, detail=f"since ({since.isoformat()}) must be before until ({until.isoformat()})")
    query = select(AuditEvent)
    if machine is not None:
        query = query.where(AuditEvent.machine == machine)
    if run is not None:
        query = query.where(AuditEvent.run_id == run)
    if key is not None:
        query = query.where(AuditEvent.api_key_name == key)
    if event is not None:
        query = query.where(or_(AuditEvent.event == event, AuditEvent.event.startswith(f"{event}:", autoescape=True)))
    if since is not None:
        query = query.where(AuditEvent.time >= since)
    if until is not None:
        query = query.where(AuditEvent.time < until)
    total = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    rows = session.scalars(query.order_by(AuditEvent.id).limit(limit).offset(offset)).all()
    return Page[AuditOut](items=[AuditOut.model_validate(r) for r in rows], total=total, limit=limit, offset=offset)
