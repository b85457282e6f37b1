"""The training handlers: online, offline, resume and scheduled re-training.

Each builds or restores its agent and its data, then trains through the agent contract
(agents.base.Agent) only; the lifecycle (service.runs.lifecycle) claims, locks, beats and
finishes around it. Online kinds end with a closing verification on the machine, which
decides succeeded / not_reached; offline training touches no machine at all.

A training from the store starts one of three ways (its `warm_start` option, for a schedule's
re-training the schedule's):
- ``none``: from scratch, fresh weights and no stored data (what a cold re-train costs);
- ``data``: fresh weights on the machine's stored real transitions, then fresh steps (a
  schedule's default);
- ``data+policy``: the weights of the machine's active policy (pinned when the run is created,
  `warm_start_policy`), fine-tuned on the stored transitions and fresh steps. The policy's own
  data is replaced by the store's selection (`Agent.clear_transitions`), so nothing is learned
  twice and forgotten data stays forgotten; an agent that cannot forget keeps its data and gets
  only the transitions stored after its training.
`stored_data_last` keeps only the most recent N stored transitions (forgetting stale data on a
drifting machine; a count, since the store's wall-clock times mean nothing to a simulated clock).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

from sqlalchemy import func, select

from agents.base import Agent, Policy, Progress
from agents.data import Transitions
from agents.evaluation import FINAL_SEED, evaluate
from agents.registry import load_agent, make_agent
from machine_interface.config import open_machine
from machine_interface.env import MachineEnv
from service.db.models import Policy as PolicyRow
from service.db.models import Run, TransitionRow
from service.runs.preemption import allow_preemption
from service.runs.requests import TrainOptions, train_options
from service.store import Recorder, latest_checkpoint, load_transitions

if TYPE_CHECKING:
    from service.runs.lifecycle import RunJob


COMPUTING_PHASES = ("model_fit", "controller")  # what agents.base.Agent.tick reports between real steps


class TrainingCallback:
    """Progress to the run row, checkpoints every `checkpoint_every` units, and the stop signal."""

    def __init__(self, job: RunJob, run: Run, agent: Agent[Any], steps_done: int, episodes_done: int) -> None:
        self.job, self.run, self.agent = job, run, agent
        self.steps_done, self.episodes_done = steps_done, episodes_done
        self.every = train_options(run).checkpoint_every
        self.last = steps_done

    def __call__(self, agent: Policy, progress: Progress) -> bool:
        steps = self.steps_done + progress.steps
        metrics: dict[str, Any] = {**{k: float(v) for k, v in progress.metrics.items()}, **self.agent.accounting()}
        if self.job.progress.get("phase") in COMPUTING_PHASES:
            metrics["phase"] = "running"  # back from a model fit or a controller's training
        self.job.set_progress(**metrics, steps=steps, budget=self.run.budget,
                              episodes=self.episodes_done + progress.episodes, last_reward=float(progress.last_reward))
        if self.every and steps // self.every > self.last // self.every and steps < self.run.budget:
            self.job.checkpoint(self.run, "checkpoint")
        self.last = steps
        return not self.job.should_stop()


def new_agent(run: Run) -> Agent[Any]:
    return make_agent(run.algorithm, run.params, seed=train_options(run).seed)


def train_on_machine(job: RunJob, run: Run, agent: Agent[Any], env: Recorder, steps_done: int) -> dict[str, Any]:
    """Online training for the rest of the budget, then the closing verification, then the final policy.

    Failure or cancel inside the run applies the machine's on_abort (default: back to the start); its
    end, the machine's on_end (the same by default). A correction may pre-empt it between two steps
    (service.runs.preemption); a training that was pre-empted leaves the machine where it is."""
    job.agent, job.steps_offset = agent, steps_done
    job.interruptible(agent)
    options = train_options(run)
    verify_episodes, target = options.verify_episodes, options.target_success_rate
    allow_preemption(job, run, env)
    remaining = max(0, run.budget - steps_done)
    episodes_done = int(run.progress.get("episodes", 0)) if steps_done else 0
    callback = TrainingCallback(job, run, agent, steps_done, episodes_done)
    verification: dict[str, Any] | None = None
    job.set_progress(steps=steps_done, budget=run.budget)
    try:
        with env.machine.run():
            if remaining:
                agent.learn(env, remaining, callback)
            if job.cancel_requested():
                env.machine.abort("cancelled on request")
            else:
                if verify_episodes and not job.heartbeat.lost:
                    job.set_progress(phase="verifying", verify_episodes=verify_episodes)
                    summary = evaluate(agent, env, n_episodes=verify_episodes, seed=FINAL_SEED).summary()
                    verification = {**summary, "n_episodes": verify_episodes, "target": target}
                    job.set_progress(verification_success_rate=verification["success_rate"])
                job.leave_as_found(run, env)  # not after a pre-emption: the correction's result stays
        safety = job.safety_report(env)
    finally:
        env.machine.close()
    job.check_lease()
    cancelled = job.cancel_requested()
    policy_id = job.checkpoint(run, "checkpoint" if cancelled else "final",
                               {"verification": {**verification, "run_id": run.id}} if verification else None)
    metrics: dict[str, Any] = {"steps": int(job.heartbeat.progress.get("steps", steps_done)), "policy_id": policy_id,
                               "safety": safety, "compute": agent.accounting()}
    if verification is not None:
        metrics["verification"] = verification
    return metrics


def stored_machine_data(job: RunJob, run: Run, until_id: int | None, after_id: int | None = None) -> Transitions:
    """The machine's real, learnable transitions recorded before this run (ids up to `until_id`, after
    `after_id`), only the last `stored_data_last` of them when the run says so."""
    last = train_options(run).stored_data_last
    if last is not None:
        with job.sessions() as session:
            query = (select(TransitionRow.id).where(TransitionRow.machine == run.machine,
                                                    TransitionRow.source == "real", TransitionRow.learnable.is_(True))
                     .order_by(TransitionRow.id.desc()).offset(int(last)).limit(1))
            if until_id is not None:
                query = query.where(TransitionRow.id <= until_id)
            cut = session.scalar(query)  # the newest id left out; None: fewer than `last` stored
        if cut is not None:
            after_id = max(after_id or 0, int(cut))
    return load_transitions(job.engine, machine=run.machine, source="real", learnable_only=True, until_id=until_id,
                            after_id=after_id)


def last_transition_id(job: RunJob, run_id: int | None = None) -> int | None:
    """The newest stored transition's id: of the whole store, or of run `run_id`; None if there is none."""
    query = select(func.max(TransitionRow.id))
    if run_id is not None:
        query = query.where(TransitionRow.run_id == run_id)
    with job.sessions() as session:
        value = session.scalar(query)
    return int(value) if value is not None else None


def warm_started_agent(job: RunJob, run: Run, env: Recorder, until: int) -> Agent[Any]:
    """The agent a re-training from the store starts with (module docstring), its data added; what it
    started from goes to the run's progress."""
    options: TrainOptions = train_options(run)
    warm = options.warm_start
    if warm == "none":
        agent = new_agent(run)
        agent.setup(env.observation_space, env.action_space)
        job.set_progress(warm_start="none", stored_transitions=0, stored_until_id=until)
        return agent
    policy_id = options.warm_start_policy if warm == "data+policy" else None
    after: int | None = None
    kept_own_data = False
    if policy_id is not None:
        with job.sessions() as session:
            row = session.get(PolicyRow, int(policy_id))
            if row is None:
                raise ValueError(f"warm start: policy {policy_id} no longer exists")
            weights, algorithm, policy_run = row.weights, row.algorithm, row.run_id
        agent = load_agent(algorithm, weights)
        agent.setup(env.observation_space, env.action_space)
        try:
            agent.clear_transitions()
        except NotImplementedError:  # it keeps what it learned from: add only what came after it
            after = last_transition_id(job, policy_run) if policy_run is not None else None
            kept_own_data = True
    else:
        agent = new_agent(run)
        agent.setup(env.observation_space, env.action_space)
    stored = stored_machine_data(job, run, until, after)
    agent.add_transitions(stored)
    job.set_progress(warm_start=warm, warm_start_policy=policy_id, stored_transitions=len(stored),
                     stored_until_id=until, policy_data_kept=kept_own_data)
    return agent


class TrainOnline:
    """A fresh agent trained on the machine from its first step."""

    name: ClassVar[str] = "train-online"

    def handle(self, job: RunJob, run: Run) -> dict[str, Any]:
        agent = new_agent(run)
        env = job.machine_env(run)
        agent.setup(env.observation_space, env.action_space)
        return train_on_machine(job, run, agent, env, steps_done=0)


class TrainFromStore:
    """A training from the store (a `warm_start`, as a schedule's re-training has): the agent `warm_started_agent`
    gives (fresh or the pinned policy's weights, on the machine's stored transitions), then fresh
    steps. The stored data's extent is kept in the run's progress, so a resume starts from exactly
    the same data."""

    name: ClassVar[str] = "train-from-store"

    def handle(self, job: RunJob, run: Run) -> dict[str, Any]:
        env = job.machine_env(run)
        agent = warm_started_agent(job, run, env, last_transition_id(job) or 0)
        return train_on_machine(job, run, agent, env, steps_done=0)


class Resume:
    """A training that ran before (failed, cancelled, killed): its last checkpoint (else a fresh agent with
    the schedule's stored data), plus every transition it recorded after that checkpoint, then the rest."""

    name: ClassVar[str] = "resume"

    def handle(self, job: RunJob, run: Run) -> dict[str, Any]:
        with job.sessions() as session:
            checkpoint = latest_checkpoint(session, run.id)
        done = job.recorded_steps()
        env = job.machine_env(run)
        if checkpoint is not None:
            agent, since = load_agent(run.algorithm, checkpoint.weights), checkpoint.steps
            agent.setup(env.observation_space, env.action_space)
        elif train_options(run).from_store:
            until = run.progress.get("stored_until_id")
            agent = warm_started_agent(job, run, env, int(until) if until is not None else last_transition_id(job) or 0)
            since = 0
        else:
            agent, since = new_agent(run), 0
            agent.setup(env.observation_space, env.action_space)
        tail = run_tail(job, run.id, since)
        agent.add_transitions(tail)
        job.set_progress(resumed_from_policy=checkpoint.id if checkpoint else None, resumed_tail=len(tail))
        return train_on_machine(job, run, agent, env, steps_done=done)


def run_tail(job: RunJob, run_id: int, skip: int) -> Transitions:
    """The run's learnable transitions after its first `skip` (those the checkpoint already holds)."""
    last_id = None
    if skip:
        with job.sessions() as session:
            last_id = session.scalar(
                select(TransitionRow.id).where(TransitionRow.run_id == run_id).order_by(TransitionRow.id)
                .offset(skip - 1).limit(1)
            )
    return load_transitions(job.engine, run_ids=[run_id], learnable_only=True, after_id=last_id)


class TrainOffline:
    """`budget` updates on a stored dataset (`learn_offline`); the machine is never opened for I/O. A resumed
    offline run goes on from its checkpoint, which already holds the dataset."""

    name: ClassVar[str] = "train-offline"

    def handle(self, job: RunJob, run: Run) -> dict[str, Any]:
        assert run.dataset_id is not None
        with job.sessions() as session:
            checkpoint: PolicyRow | None = latest_checkpoint(session, run.id)
        config = job.machine_config(run)
        machine = open_machine(config)  # adapters connect lazily: building the env's spaces does no I/O
        try:
            spaces = MachineEnv(machine, config.window())
            observation_space, action_space = spaces.observation_space, spaces.action_space
        finally:
            machine.close()
        if checkpoint is not None:
            agent, done = load_agent(run.algorithm, checkpoint.weights), checkpoint.steps
            data = Transitions.empty(len(config.reference), len(config.reference))
        else:
            agent, done = new_agent(run), 0
            data = load_transitions(job.engine, dataset_ids=[run.dataset_id])
        agent.setup(observation_space, action_space)
        job.agent, job.steps_offset = agent, done
        job.interruptible(agent)
        job.set_progress(steps=done, budget=run.budget, dataset_transitions=len(data) if checkpoint is None else None)
        remaining = max(0, run.budget - done)
        if remaining:
            agent.learn_offline(data, remaining, TrainingCallback(job, run, agent, done, 0))
        job.check_lease()
        cancelled = job.cancel_requested()
        policy_id = job.checkpoint(run, "checkpoint" if cancelled else "final")
        return {"steps": int(job.heartbeat.progress.get("steps", done)), "policy_id": policy_id,
                "compute": agent.accounting()}
