"""The verification handler: a policy's episodes on the machine from seeded starts, and its verdict."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

from agents.base import Agent
from agents.evaluation import FINAL_SEED, EvaluationResult, evaluate
from agents.registry import load_agent
from service.db.models import Policy as PolicyRow
from service.db.models import Run
from service.runs.requests import verify_options
from service.store import active_policy, get_policy

if TYPE_CHECKING:
    from service.runs.lifecycle import RunJob


def policy_for(job: RunJob, run: Run) -> tuple[PolicyRow, Agent[Any]]:
    """The run's policy (or the machine's active one) and its agent."""
    with job.sessions() as session:
        row = get_policy(session, run.policy_id) if run.policy_id else active_policy(session, run.machine)
    if row is None:
        raise ValueError(f"machine '{run.machine}' has no active policy; give a policy id")
    return row, load_agent(row.algorithm, row.weights)


class Verify:
    name: ClassVar[str] = "verify"

    def handle(self, job: RunJob, run: Run) -> dict[str, Any]:
        row, agent = policy_for(job, run)
        env = job.machine_env(run)
        episodes = run.budget
        options = verify_options(run)
        # the scheduler's pipeline: a candidate that can no longer be verified stops (service.scheduler)
        stop_after = options.stop_after_failures
        job.set_progress(policy_id=row.id, episodes=episodes)
        try:
            with env.machine.run():
                result = evaluate(agent, env, n_episodes=episodes,
                                  seed=options.seed if options.seed is not None else FINAL_SEED,
                                  stop_after_failures=stop_after)
                job.leave_as_found(run, env)  # verification starts from seeded random settings: undo them
            safety = job.safety_report(env)
        finally:
            env.machine.close()
        summary: dict[str, Any] = dict(result.summary())
        summary.update(policy_id=row.id, n_episodes=len(result.episodes),
                       target=options.target_success_rate)
        if len(result.episodes) < episodes:
            summary["stopped_early"] = f"after {len(result.episodes)} of {episodes} episodes: {stop_after} without " \
                                       "a confirmed success, too many to be verified"
        with job.sessions() as session:
            policy = session.get_one(PolicyRow, row.id)
            policy.metrics = {**policy.metrics, "verification": {**summary, "run_id": run.id}}
            session.commit()
        job.set_progress(success_rate=summary["success_rate"], mean_episode_length=summary["mean_episode_length"])
        return {**summary, "per_episode": per_episode(result), "safety": safety}


def per_episode(result: EvaluationResult) -> dict[str, list[Any]]:
    """Each episode's outcome, in start order (episode i of two verifications with the same seed starts
    from the same state): what the promotion's paired comparison (service.promotion) needs."""
    episodes = result.episodes
    return {
        "success": [bool(e.success) for e in episodes],
        "confirmed": [bool(e.measured_success) for e in episodes],
        "length": [int(e.length) for e in episodes],
        # writes + readings; the episode's steps where the env does not count them
        "machine_time": [e.writes + e.readings if e.writes is not None and e.readings is not None else e.length
                         for e in episodes],
    }
