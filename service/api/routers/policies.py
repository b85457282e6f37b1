"""Policies (trained weights with their metrics): list and get; promotion is under /machines."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import Response
from sqlalchemy import func, select

from service.api.deps import SessionDep
from service.api.errors import not_found
from service.api.schemas import DbId, Limit, Offset, Page, PolicyOut
from service.db.models import Policy

router = APIRouter(prefix="/policies", tags=["policies"])


@router.get("")
def list_policies(
    session: SessionDep,
    machine: str | None = None,
    kind: Annotated[str | None, Query(pattern="^(checkpoint|final)$")] = None,
    active: bool | None = None,
    limit: Limit = 50,
    offset: Offset = 0,
) -> Page[PolicyOut]:
    query = select(Policy)
    if machine:
        query = query.where(Policy.machine == machine)
    if kind:
        query = query.where(Policy.kind == kind)
    if active is not None:
        query = query.where(Policy.active.is_(active))
    total = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    rows = session.scalars(query.order_by(Policy.id.desc()).limit(limit).offset(offset)).all()
    return Page[PolicyOut](items=[PolicyOut.model_validate(r) for r in rows], total=total, limit=limit, offset=offset)


@router.get("/{policy_id}")
def get_policy(policy_id: DbId, session: SessionDep) -> PolicyOut:
    policy = session.get(Policy, policy_id)
    if policy is None:
        raise not_found("policy", policy_id)
    return PolicyOut.model_validate(policy)


@router.get("/{policy_id}/weights", response_class=Response)
def weights(policy_id: DbId, session: SessionDep) -> Response:
    policy = session.get(Policy, policy_id)
    if policy is None:
        raise not_found("policy", policy_id)
    return Response(policy.weights, media_type="application/octet-stream", headers={"X-SHA256": policy.sha256})
