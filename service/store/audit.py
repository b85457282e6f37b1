"""Audit rows of what is not an actuator write: promotions, schedules, key changes.

Written in the caller's session, so the change and its audit row commit together (or neither does).
Actuator writes are audited by the fencing guard (service.fencing), faults by service.machine_state.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from service.db.models import AuditEvent, utcnow


def audit_event(session: Session, event: str, *, who: str | None, machine: str | None = None,
                run_id: int | None = None, details: dict[str, Any] | None = None) -> AuditEvent:
    """Add the audit row of `event` (e.g. 'promote', 'schedule:create', 'key:revoke') by key `who`."""
    row = AuditEvent(time=utcnow(), event=event, api_key_name=who, machine=machine, run_id=run_id,
                     old_raw=None, new_raw=None, details=details or {})
    session.add(row)
    return row
