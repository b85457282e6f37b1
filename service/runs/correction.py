"""The correction handler: a policy or an optimiser brings the machine back, from where it is."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

from service.db.models import Run
from service.runs.requests import correct_options
from service.runs.verification import policy_for

if TYPE_CHECKING:
    from service.runs.lifecycle import RunJob


class Correct:
    name: ClassVar[str] = "correct"

    def handle(self, job: RunJob, run: Run) -> dict[str, Any]:
        from agents.optimizers import correct, correct_with_policy, correct_with_policy_then_optimizer

        env = job.machine_env(run)
        max_steps = run.budget
        options = correct_options(run)
        seed = options.seed
        try:
            # From where the machine is (a simulated one too: its one shared state, service.machine_state):
            # nothing is written before the first step. Both run inside `env.machine.run()`
            # (agents.optimizers): cancel or failure applies on_abort.
            # `success` in the metrics is a *confirmed* success (machine_interface.success).
            if run.algorithm == "policy":
                _, agent = policy_for(job, run)
                hand_over_after = options.hand_over_after or 0  # 0 or absent: the policy only
                result = correct_with_policy_then_optimizer(
                    env, agent, max_steps=max_steps, hand_over_after=hand_over_after, seed=seed,
                ) if hand_over_after else correct_with_policy(env, agent, max_steps=max_steps)
            else:
                result = correct(env, run.algorithm, max_evals=max_steps, seed=seed)
            safety = job.safety_report(env)
        finally:
            env.machine.close()
        data = result.to_dict()
        data["safety"] = safety
        data["trace"] = [{"step": s["step"], "state": s["state"], "intensity": s["intensity"]} for s in data["trace"]]
        return data


def correction_summary(metrics: dict[str, Any]) -> dict[str, Any]:
    """What the API answers for a finished correction; `success` means a confirmed success."""
    from agents.correction import correction_verdict

    keys = ("success", "steps", "initial_intensity", "final_intensity", "confirmed", "writes", "readings",
            "true_final_intensity", "success_rule")
    summary = {key: metrics.get(key) for key in keys}
    summary["summary"] = metrics.get("summary") or correction_verdict(metrics)
    return summary
