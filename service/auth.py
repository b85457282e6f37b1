"""API keys with roles: viewer (read) < operator (run, cancel) < admin (keys, schedules, promotion).

A key is a high-entropy random token shown once at creation; only its sha256 is stored, so a
leaked database does not leak usable keys (sha256 suffices: the token has 256 bits of entropy,
there is nothing to brute-force). Comparison uses `hmac.compare_digest` over every live key.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.db.models import ApiKey, utcnow
from service.store.audit import audit_event

ROLES = ("viewer", "operator", "admin")
RANK = {role: i for i, role in enumerate(ROLES)}
PREFIX = "bt_"
NAME_PATTERN = re.compile(r"^[A-Za-z0-9_.@-]{1,128}$")


class KeyError_(ValueError):
    """A bad key name, role or a duplicate (the CLI prints it in one line)."""


def hash_key(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def allows(role: str, needed: str) -> bool:
    return RANK.get(role, -1) >= RANK[needed]


def create_key(session: Session, name: str, role: str, by: str | None = None) -> tuple[ApiKey, str]:
    """Store a new key, audited ('key:create' by key `by`; None: from the command line, which reaches
    the database directly); returns the row and the token (the only time the token exists in clear)."""
    if role not in ROLES:
        raise KeyError_(f"unknown role '{role}'; choose one of {', '.join(ROLES)}")
    if not NAME_PATTERN.match(name):
        raise KeyError_(f"key name '{name}' must be 1-128 letters, digits or _ . @ -")
    if session.scalar(select(ApiKey.id).where(ApiKey.name == name)) is not None:
        raise KeyError_(f"a key named '{name}' exists already (revoke it first or choose another name)")
    token = PREFIX + secrets.token_urlsafe(32)
    row = ApiKey(name=name, role=role, key_hash=hash_key(token))
    session.add(row)
    audit_event(session, "key:create", who=by, details={"key": name, "role": role})
    session.commit()
    return row, token


def list_keys(session: Session, include_revoked: bool = True) -> list[ApiKey]:
    query = select(ApiKey).order_by(ApiKey.id)
    if not include_revoked:
        query = query.where(ApiKey.revoked_at.is_(None))
    return list(session.scalars(query).all())


def revoke_key(session: Session, name: str, by: str | None = None) -> ApiKey:
    """Revoke a key, audited ('key:revoke' by key `by`) the first time; revoking it again changes nothing."""
    row = session.scalar(select(ApiKey).where(ApiKey.name == name))
    if row is None:
        raise KeyError_(f"no key named '{name}'")
    if row.revoked_at is None:
        row.revoked_at = utcnow()
        audit_event(session, "key:revoke", who=by, details={"key": name, "role": row.role})
        session.commit()
    return row


def authenticate(session: Session, token: str) -> ApiKey | None:
    """The live key whose hash equals the token's, compared in constant time against every live key."""
    presented = hash_key(token)
    found: ApiKey | None = None
    for row in session.scalars(select(ApiKey).where(ApiKey.revoked_at.is_(None))).all():
        if hmac.compare_digest(presented, row.key_hash):  # no early exit: time does not depend on position
            found = row
    return found
