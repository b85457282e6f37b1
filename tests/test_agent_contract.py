"""One agent contract (agents.base.Agent), honoured for real by NAF, NAF2, AE-DYNA-SAC and ME-TRPO.

The service drives every algorithm through exactly these methods; a method that exists but
does nothing useful (or has another signature) fails here, not inside a worker.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from agents.ae_dyna import AEDyna
from agents.base import Agent, Progress
from agents.data import Transitions
from agents.evaluation import EpisodeResult, EvaluationResult, evaluate
from agents.naf import NAF
from agents.registry import ALGORITHMS, agent_class, config_class, load_agent, make_agent
from machine_interface.config import make_fermi_sim_env

torch.set_num_threads(1)
BUILT_IN = ("naf", "naf2", "ae-dyna-sac", "me-trpo")  # ALGORITHMS may also hold the service tests' agents

# Small networks and budgets that still learn offline from a random walk (measured: success 0 -> 0.45-0.6
# and mean final intensity ~0.13 -> 0.85-0.94 over 20 seeded starts, each algorithm; a few seconds each).
OFFLINE: dict[str, tuple[dict[str, Any], int, int]] = {  # params, transitions, budget (updates)
    "naf": ({"hidden_sizes": [32, 32], "batch_size": 64, "recent_fraction": 0.0, "gamma": 0.5,
             "learning_rate": 3e-3}, 600, 2000),
    "naf2": ({"hidden_sizes": [32, 32], "batch_size": 64, "recent_fraction": 0.0, "gamma": 0.5,
              "learning_rate": 3e-3}, 600, 2000),
    "ae-dyna-sac": ({"net_arch": [32, 32], "ensemble": {"max_epochs": 100}}, 300, 3000),
    "me-trpo": ({"net_arch": [32, 32], "n_envs": 8, "ensemble": {"max_epochs": 100}}, 300, 15000),
}

# The MLP ensemble for the model-based agents where a test is about data, counters or saving rather than
# what the model learns: the default model's ridge fits took most of those tests' time.
MLP_MODEL: dict[str, dict[str, Any]] = {
    name: {"ensemble": {"model": "ensemble", "max_epochs": 100}} for name in ("ae-dyna-sac", "me-trpo")
}


def random_walk(n: int, seed: int, lag: float = 0.0, noise: float = 0.0) -> Transitions:
    """`n` transitions of uniformly random actions on the simulated FERMI, with the commanded settings."""
    env = make_fermi_sim_env(max_episode_steps=10, lag=lag, noise=noise, seed=seed)
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    command = np.asarray(info["commanded_state"])
    rows: list[tuple[Any, ...]] = []
    for _ in range(n):
        action = rng.uniform(-1, 1, 4) * env.max_action
        next_obs, reward, terminated, truncated, info = env.step(action.astype(np.float32))
        next_command = np.asarray(info["commanded_state"])
        rows.append((obs, action, reward, next_obs, terminated, truncated, command, next_command))
        obs, command = next_obs, next_command
        if terminated or truncated:
            obs, info = env.reset()
            command = np.asarray(info["commanded_state"])
    cols = list(zip(*rows, strict=True))
    return Transitions(*(np.asarray(c, dtype=bool if i in (4, 5) else np.float64) for i, c in enumerate(cols)))


def _fresh(name: str, params: dict[str, Any] | None = None, seed: int = 0) -> Agent[Any]:
    agent = make_agent(name, params or OFFLINE[name][0], seed=seed)
    env = make_fermi_sim_env(max_episode_steps=10)
    agent.setup(env.observation_space, env.action_space)
    return agent


def test_the_registry_builds_every_algorithm_from_its_typed_config() -> None:
    assert set(BUILT_IN) <= set(ALGORITHMS)
    for name in BUILT_IN:
        cls = agent_class(name)
        assert issubclass(cls, Agent) and cls.algorithm == name and config_class(name) is cls.config_class
        agent = make_agent(name, {}, seed=3)
        assert isinstance(agent.config, cls.config_class) and agent.seed == 3 and not agent.is_setup
        with pytest.raises(TypeError, match=cls.config_class.__name__):
            cls(config=config_class("naf" if name != "naf" else "me-trpo")(), seed=0)  # type: ignore[arg-type]


@pytest.mark.slow
@pytest.mark.parametrize("name", BUILT_IN)
def test_offline_training_improves_verification_over_the_untrained_agent(name: str) -> None:
    """learn_offline(data, budget, callback) on a random walk: no env is touched, and the trained agent
    verifies better on the simulated machine than the same agent untrained."""
    params, n, budget = OFFLINE[name]
    data = random_walk(n, seed=0)
    agent = _fresh(name, params)
    env = make_fermi_sim_env(max_episode_steps=10)
    before = evaluate(agent, env, n_episodes=20, seed=123)
    seen: list[Progress] = []
    agent.learn_offline(data, budget, lambda _a, p: seen.append(p) or True)
    after = evaluate(agent, env, n_episodes=20, seed=123)
    assert seen and seen[-1].steps == budget and all(p.budget == budget for p in seen)
    assert [p.steps for p in seen] == sorted({p.steps for p in seen})  # progress only goes forward
    assert agent.updates >= budget and agent.steps == 0 and agent.compute_seconds > 0  # offline: no real steps

    def final(result: Any) -> float:
        return float(np.mean([e.final_intensity for e in result.episodes]))

    assert after.success_rate > before.success_rate, (before.summary(), after.summary())
    assert final(after) > final(before) + 0.3, (final(before), final(after))
    # the callback stops it: one report, then no more updates (a cheap model and short epochs suffice here)
    quick = ({"epoch_steps": 64, "ensemble": {"model": "ensemble", "max_epochs": 5}}
             if name in ("ae-dyna-sac", "me-trpo") else {})
    stopped = _fresh(name, {**params, **quick})
    calls: list[int] = []
    stopped.learn_offline(data, budget, lambda _a, p: calls.append(p.steps) or False)
    assert len(calls) == 1 and calls[0] < budget and stopped.updates == calls[0]


@pytest.mark.parametrize("name", BUILT_IN)
def test_add_transitions_save_and_load_keep_the_data_and_the_policy(name: str) -> None:
    """Recorded transitions go into the agent's data, with their commanded settings when it tracks commands;
    save/load restores the same data, counters and actions."""
    data = random_walk(40, seed=1, lag=0.5)
    assert data.command is not None and not np.allclose(data.command, data.obs)  # stale read-backs happened
    for track in (False, True):
        params = {**OFFLINE[name][0], **MLP_MODEL.get(name, {}), "track_commands": track}
        agent = _fresh(name, params)
        agent.add_transitions(data)
        agent.learn_offline(Transitions.empty(4, 4), 100)  # on what it holds
        restored = load_agent(name, agent.save())
        states = held_states(restored)
        expected = data.command if track else data.obs
        np.testing.assert_allclose(states[:len(data)], expected, atol=1e-6)
        obs = data.obs[:5].astype(np.float32)
        np.testing.assert_allclose(restored.predict(obs)[0], agent.predict(obs)[0], atol=1e-5)
        assert (restored.steps, restored.updates) == (agent.steps, agent.updates) and restored.updates >= 100
        assert restored.compute_seconds == pytest.approx(agent.compute_seconds)
    with pytest.raises(ValueError, match="action dim"):
        agent.add_transitions(Transitions.empty(4, 3))
    with pytest.raises(RuntimeError, match=r"no (spaces|networks) yet"):
        make_agent(name, {}).add_transitions(data)


def held_states(agent: Agent[Any]) -> np.ndarray:
    """The states the agent holds to learn from, in the order they were added."""
    if isinstance(agent, NAF):
        assert agent.buffer is not None
        return agent.buffer.obs[: len(agent.buffer)].numpy().astype(np.float64)
    assert isinstance(agent, AEDyna) and agent.data is not None
    return agent.data.obs


@pytest.mark.parametrize("name", ["ae-dyna-sac", "me-trpo"])
def test_model_based_agents_learn_online_from_stored_data_without_a_second_random_walk(name: str) -> None:
    """Data the agent already holds counts toward its random walk: with enough of it, the model is fitted
    before the first real step, and the agent acts with its controller from the start."""
    params = {**OFFLINE[name][0], **MLP_MODEL[name], "initial_steps": 30, "batch_steps": 10, "max_epochs": 1,
              "epoch_steps": 256}
    agent = _fresh(name, params)
    agent.add_transitions(random_walk(30, seed=2))
    fits_at_first_step: list[int] = []
    agent.learn(make_fermi_sim_env(max_episode_steps=10, seed=5), 10,
                lambda a, p: fits_at_first_step.append(a.fits) or True)  # type: ignore[attr-defined]
    assert isinstance(agent, AEDyna)
    assert fits_at_first_step[0] == 1 and agent.history[0]["data"] == 30
    assert agent.fits == 2 and agent.history[-1]["data"] == 40 and agent.steps == 10


# -- under the real machine's conditions ------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("name", BUILT_IN)
def test_training_on_the_noisy_lagging_simulator_improves_the_confirmed_success(name: str) -> None:
    """Trained on a random walk of the simulator with FERMI's noise (3 %) and lag (30 % stale
    read-backs), on the commanded settings, each algorithm verifies better than untrained, judged by
    the confirmed success (the env's termination: repeated readings, not one), which is a true one."""
    params, n, budget = OFFLINE[name]
    data = random_walk(n, seed=0, lag=0.3, noise=0.03)
    agent = _fresh(name, {**params, "track_commands": True})
    env = make_fermi_sim_env(max_episode_steps=10, noise=0.03, lag=0.3, seed=8)
    before = evaluate(agent, env, n_episodes=20, seed=321)
    agent.learn_offline(data, budget)
    after = evaluate(agent, env, n_episodes=20, seed=321)

    def final(result: Any) -> float:
        return float(np.mean([e.final_intensity for e in result.episodes]))

    # measured (seeded, 20 starts): confirmed success 0 -> 0.10-0.25, final intensity up by > 0.3
    assert before.measured_success_rate == 0.0, before.summary()
    assert after.measured_success_rate >= 0.1, after.summary()
    assert final(after) > final(before) + 0.3, (final(before), final(after))
    assert after.success_rate >= after.measured_success_rate - 0.1  # confirmed successes are true ones


def _frozen_twin(frozen: float, seed: int) -> Any:
    from machine_interface.config import FermiTwinConfig, make_env
    from machine_interface.fermi_twin import DEFAULT_PARAMS, FermiTwin, FermiTwinOptions, TwinParams

    config = FermiTwinConfig(name="frozen-twin", twin=FermiTwinOptions(seed=seed, reset_stale=False))
    env = make_env(config, max_episode_steps=10)
    twin = env.machine.inner
    assert isinstance(twin, FermiTwin)
    twin.params = TwinParams.load(DEFAULT_PARAMS).model_copy(update={"frozen": frozen})
    return env


@pytest.mark.parametrize("name", ["naf2", "ae-dyna-sac"])
def test_frozen_readings_are_recognised_and_not_learned_from(name: str) -> None:
    """The twin's sensor repeats its previous reading (July 2020: 1.2 %; here 30 %) after a write: the
    env marks the step frozen and not learnable, and the agent keeps no transition of it."""
    env = _frozen_twin(0.3, seed=1)
    env.reset(seed=1)
    marks: list[bool] = []
    agent = make_agent(name, {"track_commands": True, "initial_steps": 40, "batch_steps": 40, "epoch_steps": 64,
                              "max_epochs": 1, "ensemble": {"model": "ensemble", "max_epochs": 5}} if name != "naf2"
                       else {"track_commands": True, "warmup_steps": 60}, seed=0)
    agent.learn(env, 60, lambda _a, p: marks.append(bool(p.last_info.get("frozen"))) or True)
    frozen = sum(marks)
    assert 8 <= frozen <= 30, frozen  # ~30 % of the steps, recognised by their repeated shots
    kept = len(agent.buffer) if isinstance(agent, NAF) and agent.buffer is not None else len(agent._all_data())  # type: ignore[attr-defined]
    assert kept == 60 - frozen
    # without frozen readings every step is learnable
    clean = _frozen_twin(0.0, seed=1)
    clean.reset(seed=1)
    infos = [clean.step(np.zeros(4, np.float32))[4] for _ in range(10)]
    assert not any(i["frozen"] for i in infos) and all(i["learnable"] for i in infos)


@pytest.mark.parametrize("name", ["naf2", "ae-dyna-sac"])  # ME-TRPO acts through the same AEDyna.predict
def test_the_tracked_command_survives_a_burst_of_stale_read_backs(name: str) -> None:
    """Under a burst of stale read-backs (lag 0.9 here), the policy acts on the command the env really
    sent, from the reset on (its read-back may be stale too), never on the read-back."""
    env = make_fermi_sim_env(max_episode_steps=20, lag=0.9, seed=3)
    agent = make_agent(name, {"track_commands": True, **MLP_MODEL.get(name, {})}, seed=0)
    agent.setup(env.observation_space, env.action_space)
    if isinstance(agent, AEDyna):  # a controller to act with (any, untrained: only the input matters)
        agent.add_transitions(random_walk(30, seed=1, lag=0.9))
        agent._fit_model()
    obs, info = env.reset(seed=3)
    from agents.base import follow_command

    state = follow_command(agent, None, info)
    stale = 0
    for _ in range(20):
        action, state = agent.predict(obs, state, np.array([False]))
        command = env.commanded_state.astype(np.float32)
        np.testing.assert_allclose(action, agent.predict(command)[0], atol=1e-6)  # acted on the command
        obs, _, _, _, info = env.step(action)
        state = follow_command(agent, state, info)
        stale += int(np.abs(obs - env.commanded_state).max() > 1e-3)
    assert stale >= 10  # the burst really happened
    untracked = make_agent(name, {"track_commands": False}, seed=0)
    untracked.setup(env.observation_space, env.action_space)
    assert untracked.predict(obs, state)[1] is None  # without tracking, a feed-forward policy


def test_the_final_checks_failures_are_sorted_by_why_from_their_readings() -> None:
    def episode(readings: list[float], confirmed: bool) -> EpisodeResult:
        return EpisodeResult(len(readings) - 1, confirmed, confirmed, readings[0], readings[-1], readings)

    result = EvaluationResult(0.2, 0.2, 10.0, 0.0, [
        episode([0.0, 0.01, 0.09], False),  # never a tenth of the threshold
        episode([0.0, 0.5, 0.95], False),  # light, but never above the threshold
        episode([0.3, 0.97, 0.9], False),  # crossed it, not confirmed
        episode([0.3, 0.99], True),  # confirmed: not a failure
        episode([0.01, 0.02, 0.99], False),  # a late crossing that was not confirmed
    ])
    assert result.failure_kinds(0.95) == {"dark": 1, "below": 1, "unconfirmed": 2}
    assert result.failure_kinds(0.05) == {"dark": 0, "below": 0, "unconfirmed": 4}
