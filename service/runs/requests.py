"""What a run is asked to do, typed: one request per kind (a union keyed by `kind`), and the options
each kind keeps in its run row, parsed here and nowhere else.

The API, the CLI, the scheduler and the benches build a `RunRequest`; `service.runs.create` checks it
against the database and the machines file and stores the run with its kind's options filled in
(defaults included, so a stored run says what it ran with even after a default changes). Handlers and
views read those options through `train_options`, `verify_options` and `correct_options`.

Only pydantic is imported here: the CLI's client commands build requests without SQLAlchemy or torch.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, field_validator

RunKind = Literal["train", "verify", "correct"]
WARM_STARTS = ("none", "data", "data+policy")
WarmStart = Literal["none", "data", "data+policy"]
DEFAULT_WARM_START: WarmStart = "data"  # a schedule's re-training: stored data, fresh weights
DEFAULT_CHECKPOINT_EVERY = 100  # real steps (offline: updates) between stored checkpoints of a training
DEFAULT_VERIFY_EPISODES = 20  # a verification's episodes: its own, a training's closing one, a schedule's pipeline
DEFAULT_BUDGET: dict[str, int] = {"train": 500, "verify": DEFAULT_VERIFY_EPISODES, "correct": 100}
DEFAULT_TARGET_SUCCESS_RATE = 1.0  # the paper's rule: every verification episode succeeds
DEFAULT_PROMOTION_ALPHA = 0.05  # service.promotion
# A policy is verified on 10-step episodes (agents.evaluation); past them it can wander near the top
# without confirming (bench shift: 100-step corrections that never confirmed), so "correct now" hands
# over to the default optimiser after as many steps (benchmarks/decisions/037-shift-early-stop-and-hand-over.md)
HAND_OVER_AFTER = 10

# Bounds of the database's columns, the same on every backend (PostgreSQL's INTEGER refuses more).
INT32_MAX = 2**31 - 1
DbId = Annotated[int, Field(ge=1, le=INT32_MAX, description="an id (1 to 2**31-1)")]
# numpy's legacy seeding (SB3, gymnasium spaces) takes 0 .. 2**32-1; a larger or negative seed failed in the job.
Seed = Annotated[int, Field(ge=0, le=2**32 - 1, description="random seed, 0 to 2**32-1")]
# Counts stored in INTEGER columns (budget) or fed to range() by the jobs.
Count = Annotated[int, Field(ge=1, le=10_000_000)]
VerifyEpisodes = Annotated[int, Field(ge=0, le=1000)]
SuccessRate = Annotated[float, Field(ge=0, le=1)]


class RunSpecError(ValueError):
    """A field of a run request is wrong; `loc` names it the way FastAPI does (('body', 'params', 'lr'))."""

    def __init__(self, loc: tuple[str | int, ...], msg: str) -> None:
        super().__init__(f"{'.'.join(map(str, loc[1:]))}: {msg}")
        self.loc, self.msg = loc, msg

    def detail(self) -> list[dict[str, Any]]:
        return [{"loc": list(self.loc), "msg": self.msg, "type": "value_error"}]


# -- the options a run row keeps --------------------------------------------------------------------
class _Options(BaseModel):
    # ignore: a key a later version no longer knows must not stop an old run from being shown or resumed
    model_config = ConfigDict(extra="ignore", frozen=True)

    def stored(self) -> dict[str, Any]:
        """The JSON the run row keeps: every option with a value (defaults included), none that is unset."""
        return self.model_dump(mode="json", exclude_none=True)


class TriggerRule(BaseModel):
    """A schedule also fires when the median machine time (writes + readings) of its machine's last
    `corrections` corrections is above `median_machine_time_above`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    corrections: int = Field(ge=1, le=1000)
    median_machine_time_above: float = Field(gt=0)


class FiredTrigger(BaseModel):
    """Why a schedule's training fired early: the corrections (run ids) and their median machine time."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    corrections: list[int]
    median_machine_time: float
    median_machine_time_above: float


class TrainOptions(_Options):
    seed: Seed | None = None
    checkpoint_every: Count = DEFAULT_CHECKPOINT_EVERY
    verify_episodes: VerifyEpisodes = DEFAULT_VERIFY_EPISODES
    target_success_rate: SuccessRate = DEFAULT_TARGET_SUCCESS_RATE
    # from the machine's stored transitions (service.runs.training); None: a fresh agent on the machine alone
    warm_start: WarmStart | None = None
    warm_start_policy: int | None = None  # data+policy: the active policy pinned when the run was made
    warm_start_fallback: str | None = None  # a schedule asked data+policy and got data, and why
    stored_data_last: int | None = None  # only the most recent N stored transitions
    trigger: FiredTrigger | None = None  # a schedule's early firing

    @property
    def from_store(self) -> bool:
        return self.warm_start is not None


class PipelineStep(BaseModel):
    """A verification that a schedule's pipeline made for one of its trainings (service.scheduler)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    train_run: int
    role: Literal["candidate", "incumbent"]


class VerifyOptions(_Options):
    seed: Seed | None = None  # None: agents.evaluation.FINAL_SEED, the starts every verification shares
    target_success_rate: SuccessRate = DEFAULT_TARGET_SUCCESS_RATE
    stop_after_failures: int | None = Field(None, ge=1)  # the pipeline's: no longer verifiable, stop
    pipeline: PipelineStep | None = None


class CorrectOptions(_Options):
    seed: Seed | None = None
    hand_over_after: int | None = Field(None, ge=0)  # a policy's correction: the optimiser after N steps (0: never)
    preempts: int | None = None  # the training this correction pauses
    run_by: str | None = None  # the process that runs it itself (`beamtune correct --local`); None: a worker


class _Stored(Protocol):
    kind: str
    options: dict[str, Any]


def train_options(run: _Stored) -> TrainOptions:
    return TrainOptions.model_validate(_of(run, "train"))


def verify_options(run: _Stored) -> VerifyOptions:
    return VerifyOptions.model_validate(_of(run, "verify"))


def correct_options(run: _Stored) -> CorrectOptions:
    return CorrectOptions.model_validate(_of(run, "correct"))


def preempted_run(run: _Stored) -> int | None:
    """The training a correction pauses; None for every other run."""
    return correct_options(run).preempts if run.kind == "correct" else None


def _of(run: _Stored, kind: str) -> dict[str, Any]:
    if run.kind != kind:
        raise TypeError(f"a {run.kind} run has no {kind} options")
    return run.options or {}


class ScheduleOptions(_Options):
    """What a schedule's re-trainings and their pipeline use (service.scheduler)."""

    verify_episodes: Annotated[int, Field(ge=1, le=1000)] = DEFAULT_VERIFY_EPISODES
    warm_start: WarmStart = DEFAULT_WARM_START
    promotion_alpha: float = Field(DEFAULT_PROMOTION_ALPHA, gt=0, le=0.5)
    stored_data_last: int | None = None
    seed: Seed | None = None
    trigger: TriggerRule | None = None


def schedule_options(schedule: Any) -> ScheduleOptions:
    return ScheduleOptions.model_validate(schedule.options or {})


# -- the requests ----------------------------------------------------------------------------------
class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    machine: str = Field(min_length=1)
    budget: Count | None = Field(None, description="steps (train, correct) or episodes (verify)")
    seed: Seed | None = None


class TrainRun(_Request):
    """A training: online on the machine, offline on a dataset, or from the machine's stored data."""

    kind: Literal["train"] = "train"
    algorithm: str = Field(min_length=1)
    params: dict[str, Any] = Field(default_factory=dict, description="the algorithm's config")
    dataset: DbId | None = Field(None, description="train offline on this dataset")
    checkpoint_every: Count | None = None
    verify_episodes: VerifyEpisodes | None = Field(
        None, description=f"episodes of the closing verification on the machine (default {DEFAULT_VERIFY_EPISODES}; "
                          "0: none, the run succeeds by using its budget)")
    target_success_rate: SuccessRate | None = None
    warm_start: str | None = Field(None, description="'none' from scratch; 'data' fresh weights on the machine's "
                                                     "stored transitions; 'data+policy' the active policy on them")
    stored_data_last: Count | None = None
    trigger: FiredTrigger | None = None
    warm_start_fallback: str | None = None

    @field_validator("warm_start")
    @classmethod
    def _known_warm_start(cls, value: str | None) -> str | None:
        if value is not None and value not in WARM_STARTS:
            raise ValueError(f"unknown warm start '{value}'; one of {', '.join(repr(w) for w in WARM_STARTS)}")
        return value

    def options(self, warm_start_policy: int | None = None) -> TrainOptions:
        given = {key: value for key in ("seed", "checkpoint_every", "verify_episodes", "target_success_rate",
                                        "warm_start", "stored_data_last", "trigger", "warm_start_fallback")
                 if (value := getattr(self, key)) is not None}
        return TrainOptions.model_validate({**given, "warm_start_policy": warm_start_policy})


class VerifyRun(_Request):
    """A policy's episodes on the machine from seeded starts (`budget` episodes)."""

    kind: Literal["verify"] = "verify"
    policy: DbId | None = Field(None, description="default: the machine's active policy")
    target_success_rate: SuccessRate | None = None
    stop_after_failures: int | None = Field(None, ge=1)
    pipeline: PipelineStep | None = None

    def options(self) -> VerifyOptions:
        given = {key: value for key in ("seed", "target_success_rate", "stop_after_failures", "pipeline")
                 if (value := getattr(self, key)) is not None}
        return VerifyOptions.model_validate(given)


class CorrectRun(_Request):
    """"Correct now": an optimiser, or a policy (which hands over to the default optimiser if it stalls)."""

    kind: Literal["correct"] = "correct"
    algorithm: str | None = Field(None, description="an optimiser, or 'policy'; default: the default optimiser")
    policy: DbId | None = None
    hand_over_after: int | None = Field(None, ge=0, le=10_000)
    preempts: int | None = None
    run_by: str | None = None

    def options(self) -> CorrectOptions:
        return CorrectOptions(seed=self.seed, hand_over_after=self.hand_over_after, preempts=self.preempts,
                              run_by=self.run_by)


RunRequest = Annotated[TrainRun | VerifyRun | CorrectRun, Field(discriminator="kind")]
_REQUEST: TypeAdapter[TrainRun | VerifyRun | CorrectRun] = TypeAdapter(RunRequest)


# -- the wire format of POST /runs: one flat body for every kind ------------------------------------
class RunCreate(BaseModel):
    """The body of POST /runs (and `beamtune train` / `verify`): one flat shape for every kind, as it has
    always been accepted. `request()` turns it into the kind's typed request and says which field does
    not belong to the kind."""

    model_config = ConfigDict(extra="forbid")

    kind: RunKind
    machine: str = Field(min_length=1)
    algorithm: str | None = Field(None, description="agent (train), or optimiser / 'policy' (correct); a "
                                                    "verification uses its policy's")
    budget: Count | None = Field(None, description="steps (train, correct) or episodes (verify)")
    params: dict[str, Any] = Field(default_factory=dict, description="the algorithm's config (train)")
    dataset: DbId | None = Field(None, description="dataset id: train offline on it")
    policy: DbId | None = Field(None, description="policy id for verify / correct; default the active one")
    seed: Seed | None = None
    checkpoint_every: Count | None = Field(None, description="train: real steps between checkpoints")
    verify_episodes: VerifyEpisodes | None = Field(
        None, description=f"train: episodes of the closing verification on the machine (default "
                          f"{DEFAULT_VERIFY_EPISODES}; 0: none, the run succeeds by using its budget)")
    target_success_rate: SuccessRate | None = Field(
        None, description="train / verify: the success rate that makes the run 'succeeded' (default 1.0); below "
                          "it the run ends 'not_reached'")
    warm_start: WarmStart | None = Field(
        None, description="train: 'none' from scratch; 'data' fresh weights on the machine's stored transitions; "
                          "'data+policy' the machine's active policy fine-tuned on them")
    stored_data_last: Count | None = Field(
        None, description="train from stored data: only the most recent N stored transitions (forget older ones)")

    def request(self) -> TrainRun | VerifyRun | CorrectRun:
        given = self.model_dump(exclude_unset=True)
        return run_request(given)


# fields of the flat body that a kind does not take, and what to say (None: accepted and not used)
_NOT_FOR: dict[str, dict[str, str | None]] = {
    "train": {"policy": None},
    "verify": {"verify_episodes": "only a training has a closing verification",
               "dataset": "a dataset is only used by offline training (kind 'train')",
               "warm_start": "only a training starts warm or from stored data",
               "stored_data_last": "only a training starts warm or from stored data",
               "algorithm": None, "checkpoint_every": None},
    "correct": {"verify_episodes": "only a training has a closing verification",
                "target_success_rate": "a correction's target is the machine's threshold",
                "dataset": "a dataset is only used by offline training (kind 'train')",
                "warm_start": "only a training starts warm or from stored data",
                "stored_data_last": "only a training starts warm or from stored data",
                "checkpoint_every": None},
}
_NO_PARAMS = {"verify": "verification takes no params", "correct": "corrections take no params"}


def run_request(fields: dict[str, Any]) -> TrainRun | VerifyRun | CorrectRun:
    """The typed request of a flat body (`RunCreate`'s fields); a field the kind does not take is named."""
    kind = fields.get("kind")
    if kind not in DEFAULT_BUDGET:
        raise RunSpecError(("body", "kind"), f"unknown kind '{kind}'")
    given = {key: value for key, value in fields.items() if value is not None}
    for key, why in _NOT_FOR[kind].items():
        if key in given:
            if why is not None:
                raise RunSpecError(("body", key), why)
            del given[key]
    if kind in _NO_PARAMS and given.pop("params", None):  # an empty dict is dropped: the kind has no params
        raise RunSpecError(("body", "params"), _NO_PARAMS[kind])
    if kind == "train" and not given.get("algorithm"):
        raise RunSpecError(("body", "algorithm"), "training needs an algorithm")
    from pydantic import ValidationError

    try:
        return _REQUEST.validate_python(given)
    except ValidationError as exc:
        error = exc.errors()[0]
        raise RunSpecError(("body", *error["loc"][1:]), error["msg"]) from None
