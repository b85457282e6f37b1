"""Pydantic schemas of the API: what goes over HTTP (never the ORM rows or the weights themselves)."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Generic, Literal, TypeVar

from fastapi import Query
from pydantic import BaseModel, ConfigDict, Field, model_validator

from service.db.models import RunStatus
from service.runs.requests import (
    DEFAULT_BUDGET,
    DEFAULT_PROMOTION_ALPHA,
    DEFAULT_VERIFY_EPISODES,
    DEFAULT_WARM_START,
    HAND_OVER_AFTER,
    Count,
    DbId,
    Seed,
    WarmStart,
)
from service.runs.view import RunOut

T = TypeVar("T")


class Page(BaseModel, Generic[T]):
    items: list[T]
    total: int
    limit: int
    offset: int


# Every id a request carries (path, query or body) is a `DbId` (service.runs.requests: the bounds of the
# database's INTEGER columns; a larger value made PostgreSQL fail with a 500). Episode, transition and
# audit ids are BIGINT, but no route takes one.
INT64_MAX = 2**63 - 1
# OFFSET is a bigint on PostgreSQL and a 64-bit integer on SQLite (beyond it, the driver's OverflowError).
Offset = Annotated[int, Query(ge=0, le=INT64_MAX, description="rows to skip")]
Limit = Annotated[int, Query(ge=1, le=1000)]




class CorrectRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    policy: DbId | None = Field(None, description="policy id; default: the optimiser, or the active policy")
    optimizer: str | None = Field(None, description="cobyla, nelder-mead, powell")
    max_steps: int = Field(DEFAULT_BUDGET["correct"], ge=1, le=10_000)
    seed: Seed | None = None
    hand_over_after: int = Field(
        HAND_OVER_AFTER, ge=0, le=10_000,
        description="a policy's correction: if the policy has not confirmed a success after this many steps, the "
                    "default optimiser goes on from there for the rest of max_steps; 0: the policy for all of them")


class CorrectionOut(BaseModel):
    """The keys of `beamtune correct --local --json`, plus the run behind it."""

    run: RunOut
    done: bool
    success: bool | None = Field(None, description="a confirmed success at the setting left on the machine")
    steps: int | None = None
    initial_intensity: float | None = None
    final_intensity: float | None = None
    confirmed: bool | None = Field(None, description="the success rule confirmed it (false when the rule is off)")
    writes: int | None = Field(None, description="actuator writes of the correction (steps, ramps, dial-in)")
    readings: int | None = Field(None, description="objective readings (start, steps, confirmation, dial-in)")
    true_final_intensity: float | None = Field(None, description="simulators only: the noise-free final intensity")
    success_rule: str | None = None
    summary: str | None = Field(
        None, description='"reached the target (confirmed by N readings)" or "did not reach it"'
    )


class EpisodeOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    run_id: int
    index: int
    length: int
    success: bool | None
    initial_intensity: float | None
    final_intensity: float | None
    started_at: dt.datetime
    ended_at: dt.datetime | None


class TransitionOut(BaseModel):
    id: int
    run_id: int | None
    episode_id: int | None
    dataset_id: int | None
    step: int
    obs: list[float]
    action: list[float]
    reward: float
    next_obs: list[float]
    terminated: bool
    truncated: bool
    raw_actuators: list[float] | None
    intensity: float | None
    shots: list[float] | None
    source: str
    time: dt.datetime


class VerificationOut(BaseModel):
    """A policy's standing for promotion: its best verification run on its machine since its training ended
    (one run's episodes, never pooled across runs)."""

    verified: bool = Field(description="`needed` confirmed episodes in one verification run: promotion needs no force")
    confirmed: int = Field(description="episodes of that run whose success the success rule confirmed")
    episodes: int = Field(description="episodes of that run")
    needed: int
    success_rate: float | None = Field(description="confirmed / episodes of that run")
    run: int | None = Field(None, description="that run: the finished verification with the most confirmed episodes")
    runs: list[int] = Field(description="every finished verification run since the training ended")
    text: str


class PolicyOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    machine: str
    algorithm: str
    run_id: int | None
    kind: str
    steps: int
    sha256: str
    metrics: dict[str, Any]
    active: bool
    created_at: dt.datetime
    verification: VerificationOut | None = Field(None, description="what promotion checks (see POST "
                                                                   "/machines/{name}/active-policy)")


class PromoteRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    policy: DbId
    force: bool = Field(False, description="promote a policy that is not verified (admin; audited as forced)")


class DatasetOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    name: str
    machine: str | None
    format: str
    n_transitions: int
    sha256: str
    created_at: dt.datetime


class ScheduleCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=128)
    machine: str = Field(min_length=1)
    cron: str = Field(max_length=128, description="five-field cron expression, UTC, e.g. '0 2 * * *'")
    algorithm: str
    budget: Count
    params: dict[str, Any] = Field(default_factory=dict)
    verify_episodes: int = Field(DEFAULT_VERIFY_EPISODES, ge=1, le=1000,
                                 description="episodes of the pipeline's verification; fewer than 20 confirmed "
                                             "ones never promote")
    warm_start: WarmStart = Field(
        DEFAULT_WARM_START, description="how each re-training starts: 'none' (from scratch), 'data' (stored "
                                        "transitions, fresh weights) or 'data+policy' (and the active policy's "
                                        "weights)")
    stored_data_last: Count | None = Field(None, description="re-train on only the most recent N stored transitions")
    promotion_alpha: float = Field(
        DEFAULT_PROMOTION_ALPHA, gt=0, le=0.5,
        description="significance of the paired test that must show the new policy better than the active one on "
                    "the same starts (service.promotion)")
    seed: Seed | None = Field(None, description="seed of each re-training run (its agent, its random starts)")
    trigger_corrections: int | None = Field(
        None, ge=1, le=1000, description="also re-train when the median machine time of the machine's last N "
                                         "corrections (since the last re-training) is above trigger_machine_time")
    trigger_machine_time: float | None = Field(None, gt=0, description="writes + readings per correction")
    enabled: bool = True

    @model_validator(mode="after")
    def _trigger_whole(self) -> ScheduleCreate:
        if (self.trigger_corrections is None) != (self.trigger_machine_time is None):
            raise ValueError("give trigger_corrections and trigger_machine_time together")
        return self


class ScheduleOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    name: str
    machine: str
    cron: str
    algorithm: str
    budget: int
    params: dict[str, Any]
    options: dict[str, Any]
    enabled: bool
    last_fired_at: dt.datetime | None
    next_due_at: dt.datetime | None
    created_at: dt.datetime
    problem: str | None = Field(None, description="why the scheduler skips it, if it does: "
                                "\"machine 'x' is not in the machines file; the schedule is skipped\"")


class MachineOut(BaseModel):
    name: str
    backend: str
    busy: bool
    running_run: int | None = Field(description="the run that holds the machine or is queued first for it")
    busy_with: str | None = Field(None, description="that run in words: 'run 12 (train naf2, running, 40/500 steps)'")
    active_policy: int | None


class FaultOut(BaseModel):
    """An injected fault: where the machine was and is (raw, and normalised to the window)."""

    machine: str
    kind: str
    old_raw: list[float]
    new_raw: list[float]
    state: list[float]
    events: int | None = None


class MachineState(BaseModel):
    """What the machine shows now; a simulated one is its one shared state (what runs and faults left)."""

    name: str
    state: list[float]
    raw_actuators: list[float]
    intensity: float | None = Field(description="intensity / reference intensity; null while the beam is off")
    beam_available: bool


class LiveSample(BaseModel):
    time: float = Field(description="epoch seconds of the reading")
    raw: list[float] = Field(description="actuator read-back")
    state: list[float] = Field(description="normalised to the window [0, 1]")
    intensity: float | None = Field(description="intensity / reference intensity; null while the beam is off")
    bound: float | None = Field(description="the success rule's lower confidence bound of this one reading (/ "
                                            "reference); above the threshold it would be confirmed")
    source: Literal["run", "sampler"] = Field(description="run: the holding run's own transition; sampler: read "
                                                          "while no run held the machine")
    run_id: int | None = None


class LiveHolder(BaseModel):
    id: int
    kind: str
    algorithm: str
    status: RunStatus
    text: str = Field(description="'run 12 (train naf2, running, 40/500 steps)'")


class MachineLive(BaseModel):
    """A machine's live view: its recent readings (last minutes), who holds it, and whether the view is fresh."""

    name: str
    threshold: float = Field(description="success threshold, intensity / reference")
    holder: LiveHolder | None = Field(description="the run that holds the machine now, if any")
    latest: LiveSample | None
    age_s: float | None = Field(description="seconds since the newest reading")
    stale: bool = Field(description="no reading within stale_after_s: what the view shows may be out of date")
    stale_after_s: float
    period_s: float
    sampled_at: float | None = Field(description="epoch seconds of the sampler's last tick")
    error: str | None = Field(description="why the last tick failed, if it did")
    samples: list[LiveSample] = Field(description="readings after `since` (all kept ones without it)")
    machine_reads: int = Field(description="reads the sampler made itself in this process (none beside a run)")
