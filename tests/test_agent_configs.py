"""Agent configs are validated as a whole: a config that would fail in its first model fit, or exhaust a worker's
memory, is refused when it is validated (before a run exists), naming the field; everything accepted survives set-up
and a first fit. The memory estimate is checked against what the agents and SB3 really allocate: the bytes of every
buffer and network it names, and the peak memory of a first fit where a part's coefficients were measured."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from pydantic import ValidationError

import machine_interface  # noqa: F401  (registers beamtune/FermiSeedLaser-v0)
from agents.ae_dyna import AEDyna
from agents.base import MAX_AGENT_BYTES, Agent
from agents.dynamics import AnchoredEnsemble, EnsembleConfig
from agents.naf import NAF
from agents.registry import config_class, make_agent
from tests.service.test_agents_service import SMALL
from tests.test_ae_dyna import TINY
from tests.test_agent_contract import MLP_MODEL, OFFLINE

BUILT_IN = ("naf", "naf2", "ae-dyna-sac", "me-trpo")
REPO = Path(__file__).resolve().parents[1]


def _refusal(name: str, params: dict[str, Any]) -> tuple[tuple[Any, ...], str]:
    with pytest.raises(ValidationError) as caught:
        make_agent(name, params)
    error = caught.value.errors()[0]
    return tuple(error["loc"]), str(error["msg"])


def test_a_validation_split_that_leaves_no_training_row_is_refused() -> None:
    """Accepted before, this config made its random walk on the machine and then failed in the first fit with
    "range() arg 3 must not be zero" (20 rows, 20 held out)."""
    loc, msg = _refusal("ae-dyna-sac", {"initial_steps": 20, "ensemble": {"validation_fraction": 0.99}})
    assert loc == ("ensemble", "validation_fraction")
    assert "initial_steps = 20" in msg and "no row to train on" in msg and "\n" not in msg
    make_agent("ae-dyna-sac", {"initial_steps": 20, "ensemble": {"validation_fraction": 0.95}})  # 19 of 20: one left


def test_a_rollout_beyond_the_memory_bound_is_refused() -> None:
    """Accepted before: 100000 * 4096 rollout rows, 6.1 GiB for the observations alone."""
    loc, msg = _refusal("me-trpo", {"n_steps": 100_000, "n_envs": 4096})
    assert loc == ("n_steps",)
    assert "n_steps, n_envs" in msg and "GiB" in msg and "MAX_AGENT_BYTES" in msg and "\n" not in msg


def test_the_bound_is_sized_for_the_machine_when_the_caller_knows_it() -> None:
    """A machine with more actuators than FERMI's four has wider buffers; a narrower one is sized as FERMI."""
    params = {"buffer_size": 1_000_000, "hidden_sizes": [1024, 1024, 1024], "batch_size": 20_000}
    model = config_class("naf2")
    model.model_validate(params)
    model.model_validate(params, context={"actuators": 2})
    with pytest.raises(ValidationError, match="MAX_AGENT_BYTES"):
        model.model_validate(params, context={"actuators": 400})


@pytest.mark.parametrize("name", BUILT_IN)
def test_defaults_and_the_suites_configs_validate_far_below_the_bound(name: str) -> None:
    configs = [{}, OFFLINE[name][0], MLP_MODEL.get(name, {})]
    configs += [SMALL[name]] if name in SMALL else []
    configs += [TINY] if name == "ae-dyna-sac" else []
    for params in configs:
        config = make_agent(name, params).config
        assert sum(part.nbytes for part in config.memory_estimate(4)) < MAX_AGENT_BYTES / 100


def test_a_fit_on_fewer_rows_than_planned_keeps_a_row_to_train_on() -> None:
    """A run's budget below `initial_steps` (or paused steps) fits on fewer rows than the config was checked for:
    the split then still leaves every member one row."""
    rng = np.random.default_rng(0)
    model = AnchoredEnsemble(4, 4, EnsembleConfig(model="ensemble", validation_fraction=0.99, max_epochs=3), seed=0)
    reports = model.fit(rng.uniform(size=(6, 4)), rng.uniform(-0.1, 0.1, (6, 4)), -rng.uniform(size=6),
                        rng.uniform(size=(6, 4)))
    assert all(np.isfinite(r.train_mse).all() for r in reports.values())


def _fitted(name: str, params: dict[str, Any]) -> Agent[Any]:
    """The agent after its random walk and first model fit (or NAF's first updates) on the simulator."""
    agent = make_agent(name, params, seed=0)
    env = gym.make("beamtune/FermiSeedLaser-v0")
    steps = params.get("initial_steps", 2) if isinstance(agent, AEDyna) else params.get("warmup_steps", 0) + 2
    agent.learn(env, steps)
    return agent


def _bytes(tensors: Iterable[torch.Tensor]) -> int:
    return sum(t.nelement() * t.element_size() for t in tensors)


def test_the_estimate_counts_what_is_really_allocated() -> None:
    """The buffers, rollout copies and networks the estimate names have exactly the bytes SB3, the ensemble and NAF
    allocate (the networks: times the copies an optimiser keeps), on the agents after their first fit."""
    def part(agent: Agent[Any], what: str) -> int:
        return next(p.nbytes for p in agent.config.memory_estimate(4) if p.what == what)

    mlp = {"model": "ensemble", "max_epochs": 2, "hidden_units": 4}
    trpo = _fitted("me-trpo", {"initial_steps": 6, "n_steps": 16, "n_envs": 3, "epoch_steps": 48, "max_epochs": 1,
                               "net_arch": [8], "ensemble": mlp})
    assert isinstance(trpo, AEDyna) and trpo.model is not None and trpo.controller is not None
    buffer = trpo.controller.rollout_buffer  # type: ignore[attr-defined]
    arrays = ("observations", "actions", "rewards", "returns", "episode_starts", "values", "log_probs", "advantages")
    assert part(trpo, "TRPO's rollout buffer") == sum(getattr(buffer, a).nbytes for a in arrays)
    batch = next(buffer.get(batch_size=None))  # the whole rollout, as TRPO's policy step takes it
    assert part(trpo, "TRPO's rollout as one batch") == 2 * _bytes(batch)  # the indexed copy, then its tensors
    assert part(trpo, "TRPO's networks") == 4 * _bytes(trpo.controller.policy.parameters())
    model = trpo.model
    assert model.reward_net is not None
    assert part(trpo, "the model's networks") == 6 * _bytes([*model.dynamics.parameters(),
                                                             *model.reward_net.parameters()])
    sac = _fitted("ae-dyna-sac", {"initial_steps": 6, "epoch_steps": 700, "max_epochs": 2, "n_envs": 3,
                                  "net_arch": [8], "learning_starts": 10, "ensemble": mlp})
    assert isinstance(sac, AEDyna) and sac.controller is not None
    replay = sac.controller.replay_buffer  # type: ignore[attr-defined]
    replayed = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")
    assert part(sac, "SAC's replay buffer") == sum(getattr(replay, a).nbytes for a in replayed)
    policy: Any = sac.controller.policy  # SB3's SACPolicy
    trained = _bytes([*policy.actor.parameters(), *policy.critic.parameters()])
    assert part(sac, "SAC's networks") == 4 * trained + _bytes(policy.critic_target.parameters())
    naf = _fitted("naf2", {"buffer_size": 300, "hidden_sizes": [8], "batch_size": 4, "warmup_steps": 1})
    assert isinstance(naf, NAF) and naf.buffer is not None and naf.network is not None
    tensors = (naf.buffer.obs, naf.buffer.actions, naf.buffer.rewards, naf.buffer.next_obs, naf.buffer.terminated)
    assert part(naf, "the replay buffer") == _bytes(tensors)
    assert part(naf, "the networks") == 5 * _bytes(naf.network.parameters())  # online, target, gradient, Adam's 2


# One agent's first fit in a fresh process: the growth of its peak resident memory during `learn` (after a tiny agent
# of the same kind has loaded every lazy module) against its estimate, as JSON. Memory, not time, is compared.
_PEAK = """
import json, resource, sys
import gymnasium as gym
import torch
import machine_interface
from agents.registry import make_agent
torch.set_num_threads(1)
name, params, warm = sys.argv[1], json.loads(sys.argv[2]), json.loads(sys.argv[3])
def peak():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
make_agent(name, warm, seed=1).learn(gym.make("beamtune/FermiSeedLaser-v0"), warm["initial_steps"] + 1)
agent = make_agent(name, params, seed=0)
env = gym.make("beamtune/FermiSeedLaser-v0")
before = peak()
agent.learn(env, params["initial_steps"] + 1)
print(json.dumps({"grown": peak() - before, "estimate": sum(p.nbytes for p in agent.config.memory_estimate(4))}))
"""


@pytest.mark.slow
def test_the_estimate_bounds_what_a_first_fit_really_takes() -> None:
    """ME-TRPO's policy step on the whole rollout is the one large part whose bytes are not an array's: its
    coefficients were measured (benchmarks/results/agent_memory.json). A first fit of 16,000 rollout rows must
    stay under the estimate. Only the bound is asserted: how much of it a process really touches varied from
    90 % to 20 % of the estimate between runs of this same fit (lazily mapped pages), so a floor would test the
    allocator, not the estimate (and a process's peak is also its imports': a smaller fit grew it by 0)."""
    mlp = {"model": "ensemble", "max_epochs": 5}
    params = {"initial_steps": 10, "n_steps": 125, "n_envs": 128, "epoch_steps": 16_000, "max_epochs": 1,
              "net_arch": [256, 256], "ensemble": mlp}
    warm = {"initial_steps": 5, "n_steps": 4, "n_envs": 2, "epoch_steps": 8, "max_epochs": 1,
            "ensemble": {**mlp, "max_epochs": 2}}
    out = subprocess.run([sys.executable, "-c", _PEAK, "me-trpo", json.dumps(params), json.dumps(warm)],
                         cwd=REPO, capture_output=True, text=True, timeout=900,
                         env={**os.environ, "PYTHONPATH": str(REPO)}, check=True)
    measured = json.loads(out.stdout.strip().splitlines()[-1])
    assert measured["grown"] <= measured["estimate"], measured


def _random_params(name: str, rng: np.random.Generator) -> dict[str, Any]:
    """Valid-looking small params: each field in its declared range, drawn to reach the edges often."""
    def pick(*values: Any) -> Any:
        return values[int(rng.integers(len(values)))]

    if name in ("naf", "naf2"):
        return {"hidden_sizes": [int(rng.integers(1, 9))] * int(rng.integers(1, 3)),
                "batch_size": pick(1, 2, 7, 64), "buffer_size": pick(1, 2, 5, 50), "warmup_steps": pick(0, 1, 3),
                "gradient_steps": pick(1, 2), "recent_fraction": pick(0.0, 0.5, 1.0), "recent_window": pick(1, 3, 500),
                "noise_schedule": pick("constant", "linear", "episode"), "polyak": pick(0.0, 0.5, 0.995),
                "aim_above": pick(None, -0.05)}
    ensemble = {"model": pick("ensemble", "physics-residual"), "n_members": pick(1, 2, 3),
                "hidden_units": pick(2, 4), "hidden_layers": pick(1, 2), "batch_size": pick(1, 3, 32, 4096),
                "max_epochs": pick(1, 2), "patience": pick(1, 5), "residual_units": pick(0, 2),
                "validation_fraction": pick(0.01, 0.2, 0.5, 0.8, 0.9, 0.95, 0.99, 0.999),
                "recency_half_life": pick(0, 1, 10)}
    params: dict[str, Any] = {
        "initial_steps": pick(2, 3, 4, 5, 6, 10, 20), "horizon": pick(1, 2, 5), "n_envs": pick(1, 2, 3),
        "validation_starts": pick(1, 3), "max_epochs": pick(1, 2), "aim_above": pick(None, -0.05),
        "uncertainty": pick("episode", "step", "sample", "pessimistic"), "ensemble": ensemble}
    if name == "ae-dyna-sac":
        params |= {"epoch_steps": pick(1, 5, 20), "net_arch": [pick(1, 4)], "batch_size": pick(1, 16, 65_536),
                   "learning_starts": pick(0, 1, 10, 500), "gradient_steps": pick(1, 2)}
    else:
        params |= {"epoch_steps": pick(1, 8, 30), "n_steps": pick(2, 3, 8), "net_arch": [pick(1, 4)]}
    return params


@pytest.mark.slow
@pytest.mark.parametrize("name", BUILT_IN)
def test_random_configs_are_refused_or_survive_their_first_fit(name: str) -> None:
    """A seeded sweep of valid-looking configs: each is refused at validation (one line naming a field) or makes
    its random walk and first model fit (NAF: its first updates) on the simulator without an error."""
    torch.set_num_threads(1)
    rng = np.random.default_rng(31)
    accepted = refused = 0
    for _ in range(20):
        params = _random_params(name, rng)
        try:
            config_class(name).model_validate(params)
        except ValidationError as exc:
            error = exc.errors()[0]
            assert error["loc"] and "\n" not in error["msg"], (params, error)
            refused += 1
            continue
        _fitted(name, params)
        accepted += 1
    assert accepted >= 12, (accepted, refused)
