"""Policies (trained weights with their metrics): list and get; promotion is under /machines."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import Response

from service.api.deps import SessionDep
from service.api.errors import not_found
from service.api.policy_view import policies_out
from service.api.schemas import DbId, Limit, Offset, Page, PolicyOut
from service.store import get_policy, list_policies

router = APIRouter(prefix="/policies", tags=["policies"])


@router.get("")
def list_all(
    session: SessionDep,
    machine: str | None = None,
    kind: Annotated[str | None, Query(pattern="^(checkpoint|final)$")] = None,
    active: bool | None = None,
    limit: Limit = 50,
    offset: Offset = 0,
) -> Page[PolicyOut]:
    rows, total = list_policies(session, machine=machine, kind=kind, active=active, limit=limit, offset=offset)
    return Page[PolicyOut](items=policies_out(session, rows), total=total, limit=limit, offset=offset)


@router.get("/{policy_id}")
def get_one(policy_id: DbId, session: SessionDep) -> PolicyOut:
    policy = get_policy(session, policy_id)
    if policy is None:
        raise not_found("policy", policy_id)
    return policies_out(session, [policy])[0]


@router.get("/{policy_id}/weights", response_class=Response)
def weights(policy_id: DbId, session: SessionDep) -> Response:
    policy = get_policy(session, policy_id)
    if policy is None:
        raise not_found("policy", policy_id)
    return Response(policy.weights, media_type="application/octet-stream", headers={"X-SHA256": policy.sha256})
