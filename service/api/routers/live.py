"""The live views: a run's series (JSON), its figure (PNG), its server-sent events; advisory mode.

Nothing here writes: the advise endpoint reads the machine and asks the active policy what it
would do, without sending anything to the actuators.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Any

from fastapi import APIRouter, Query
from fastapi.responses import Response, StreamingResponse
from pydantic import BaseModel, Field
from sqlalchemy.orm import Session, sessionmaker

from service.api.deps import AppState, PrincipalDep, SessionDep, StateDep
from service.api.errors import not_found
from service.api.schemas import DbId
from service.api.streams import SlotStream
from service.db.models import FINISHED_STATUSES, Run
from service.machine_state import make_looking_env
from service.plots import run_figure_png
from service.runs import series
from service.runs.view import run_out
from service.settings import known_machines
from service.store import active_policy

router = APIRouter(tags=["live"])
FINISHED = FINISHED_STATUSES


def _run(session: Session, run_id: int) -> Run:
    run = session.get(Run, run_id)
    if run is None:
        raise not_found("run", run_id)
    return run


@router.get("/runs/{run_id}/series")
def run_series(run_id: DbId, session: SessionDep) -> dict[str, Any]:
    """Intensity per real step and the episode table (with real steps and rolling success rate)."""
    return series.run_series(session, _run(session, run_id))


@router.get("/runs/{run_id}/plot.png", response_class=Response, responses={200: {"content": {"image/png": {}}}})
def run_plot(run_id: DbId, session: SessionDep) -> Response:
    """Learning curve (training) or intensity trace (correction, verification), as `beamtune plot` saves;
    the run as GET /runs/{id} shows it (its outcome in words goes in the title)."""
    run = _run(session, run_id)
    png = run_figure_png(run_out(session, run).model_dump(mode="json"), series.run_series(session, run))
    return Response(png, media_type="image/png")


async def event_stream(state: AppState, run_id: int, interval: float) -> AsyncIterator[str]:
    """`run` (status, progress) every tick; `points` and `episodes` when new; `end` when the run ends.

    The streams of one run share its reads (service.api.run_feeds: one read per tick in this process,
    however many follow it). Between ticks a stream holds no database connection and no thread: it
    sleeps on the event loop."""
    async for events in state.feeds.follow(state.sessions, run_id, interval, state.streams.read):
        for event in events:
            yield event


def _exists(sessions: sessionmaker[Session], run_id: int) -> bool:
    with sessions() as session:
        return session.get(Run, run_id) is not None


@router.get("/runs/{run_id}/events", response_class=StreamingResponse,
            responses={200: {"content": {"text/event-stream": {}}},
                       429: {"description": "too many live streams open for this key, or in all"}})
async def run_events(
    run_id: DbId, state: StateDep, principal: PrincipalDep,
    interval: float = Query(0.5, ge=0.1, le=10, description="seconds between database reads"),
) -> StreamingResponse:
    """Server-sent events for a run's live view; the stream ends with `end` when the run does.

    At most BEAMTUNE_MAX_STREAMS_PER_KEY streams per API key and BEAMTUNE_MAX_STREAMS in all, of which
    viewers may take all but BEAMTUNE_OPERATOR_STREAMS (429 beyond)."""
    settings = state.settings
    viewer = principal.role == "viewer"
    state.streams.take(principal.name, settings.max_streams_per_key, settings.max_streams,
                       reserve=settings.operator_streams, viewer=viewer)
    try:
        if not await state.streams.read(lambda: _exists(state.sessions, run_id)):
            raise not_found("run", run_id)
    except BaseException:
        state.streams.give_back(principal.name, viewer)
        raise
    return SlotStream(event_stream(state, run_id, interval),
                      release=lambda: state.streams.give_back(principal.name, viewer), media_type="text/event-stream",
                      headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


class Advice(BaseModel):
    """The active policy's next setting from the present one; nothing of it was sent to the machine."""

    machine: str
    policy: int | None
    algorithm: str | None = None
    message: str
    state: list[float] | None = Field(None, description="present setting, normalised to the window [0, 1]")
    intensity: float | None = Field(None, description="present intensity / reference intensity")
    current_raw: list[float] | None = None
    action: list[float] | None = Field(None, description="the policy's action (normalised delta, clipped to the "
                                                          "machine's max step)")
    proposed_raw: list[float] | None = Field(None, description="the set-point a step would send (limits and max step)")
    proposed_state: list[float] | None = Field(None, description="proposed_raw normalised to the window")


@router.post("/machines/{name}/advise")
def advise(name: str, state: StateDep, session: SessionDep) -> Advice:
    """Advisory mode: what the active policy would do next, computed without writing anything.

    Viewer role (deps.required_role): it reads the machine and the policy, like any GET, and
    the audit log stays unchanged. POST because it does something (measures the machine) and
    is not cacheable. The proposed setting is what the safety layer would send: clipped to
    the hard limits and the maximal step.
    """
    from agents.registry import load_agent

    machines = known_machines(state.settings)
    if name not in machines:
        raise not_found("machine", name)
    policy = active_policy(session, name)
    if policy is None:
        return Advice(machine=name, policy=None, message=f"machine '{name}' has no active policy")
    config = machines[name]
    agent = load_agent(policy.algorithm, policy.weights)
    # the env's own window and action mapping, as a run uses them; on a simulator every read a look (no lock,
    # no write, its own noise: a viewer's question does not move the shared machine or its random streams)
    env = make_looking_env(config, state.engine)
    try:
        obs, info = env.reset(options={"from_current": True})  # writes nothing: reads where the machine is
        predicted, _ = agent.predict(obs, deterministic=True)
        action = env.clip_action(predicted)
        proposed = env.machine.safe_target(env.set_point_for(predicted))
    finally:
        env.machine.close()
    return Advice(
        machine=name, policy=policy.id, algorithm=policy.algorithm, state=[float(v) for v in obs],
        intensity=float(info["intensity"]), action=action.tolist(),
        current_raw=[float(v) for v in info["raw_actuators"]],
        proposed_raw=[float(v) for v in proposed], proposed_state=[float(v) for v in env.window.to_state(proposed)],
        message="advisory only: nothing was sent to the machine",
    )
