"""Dependencies shared by the routers: the app state, a database session, the caller."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from service.jobs import Dispatcher
from service.settings import Settings


@dataclass
class AppState:
    settings: Settings
    engine: Engine
    sessions: sessionmaker[Session]
    dispatcher: Dispatcher
    machines: dict[str, object] = field(default_factory=dict)


@dataclass(frozen=True)
class Principal:
    """Who is calling. `name` goes into runs and audit rows; `role` is viewer | operator | admin."""

    name: str
    role: str


async def get_state(request: Request) -> AppState:
    """`async` on purpose: FastAPI runs plain `def` dependencies in its thread pool, a hop per request."""
    state: AppState = request.app.state.beamtune
    return state


def get_session(state: Annotated[AppState, Depends(get_state)]) -> Iterator[Session]:
    with state.sessions() as session:
        yield session


async def current_principal(request: Request) -> Principal:
    """The hook for authentication (API keys and roles, a later issue): for now everyone is an anonymous admin."""
    return Principal(name="anonymous", role="admin")


StateDep = Annotated[AppState, Depends(get_state)]
SessionDep = Annotated[Session, Depends(get_session)]
PrincipalDep = Annotated[Principal, Depends(current_principal)]
