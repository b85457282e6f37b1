"""API keys over HTTP (admin only): list, create (the token is in the answer, once), revoke; changes audited."""

from __future__ import annotations

import datetime as dt
from typing import Literal

from fastapi import APIRouter, HTTPException
from pydantic import BaseModel, ConfigDict, Field, field_validator

from service import auth
from service.api.deps import PrincipalDep, SessionDep, StateDep

router = APIRouter(prefix="/keys", tags=["keys"])


class KeyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(pattern=auth.NAME_PATTERN.pattern)
    role: Literal["viewer", "operator", "admin"]


class KeyOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    name: str
    role: str
    created_at: dt.datetime
    revoked_at: dt.datetime | None

    @field_validator("created_at", "revoked_at")
    @classmethod
    def _utc(cls, value: dt.datetime | None) -> dt.datetime | None:
        """SQLite returns naive datetimes; they were stored in UTC, and RFC 3339 needs the offset."""
        return value.replace(tzinfo=dt.UTC) if value is not None and value.tzinfo is None else value


class KeyCreated(KeyOut):
    key: str = Field(description="the token; shown only in this answer, only its sha256 is stored")


@router.get("")
def list_keys(session: SessionDep) -> list[KeyOut]:
    return [KeyOut.model_validate(k) for k in auth.list_keys(session)]


@router.post("", status_code=201)
def create_key(body: KeyCreate, session: SessionDep, principal: PrincipalDep) -> KeyCreated:
    try:
        row, token = auth.create_key(session, body.name, body.role, by=principal.name)
    except auth.KeyError_ as exc:
        raise HTTPException(409, detail=str(exc)) from None
    return KeyCreated(**KeyOut.model_validate(row).model_dump(), key=token)


@router.delete("/{name}")
def revoke_key(name: str, session: SessionDep, state: StateDep, principal: PrincipalDep) -> KeyOut:
    try:
        revoked = KeyOut.model_validate(auth.revoke_key(session, name, by=principal.name))
    except auth.KeyError_ as exc:
        raise HTTPException(404, detail=str(exc)) from None
    state.key_cache.clear()  # revoked through this server: effective at once (elsewhere within KEY_CACHE_S)
    return revoked
