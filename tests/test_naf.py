"""NAF / NAF2: the quadratic Q, the twin target, smoothing, training, checkpoints, configs, and the benchmark."""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from pydantic import ValidationError
from typer.testing import CliRunner

from agents.base import follow_command
from agents.data import Transitions, load_fermi_pickle
from agents.evaluation import evaluate
from agents.naf import NAF, NAF2, NAF2Config, NAFConfig, NAFNetwork
from agents.registry import load_agent, make_agent
from benchmarks.sample_efficiency import make_sim_env, run_benchmark
from tests.landscapes import peak_transitions

FAST = {"hidden_sizes": [32, 32], "warmup_steps": 10, "gradient_steps": 2, "batch_size": 32}


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _setup(agent: NAF) -> NAF:
    env = make_sim_env(0.0, 0.0, seed=0)
    agent.setup(env.observation_space, env.action_space)
    return agent


def test_p_is_positive_definite_and_shapes() -> None:
    torch.manual_seed(0)
    net = NAFNetwork(4, 4, NAFConfig(), members=2)
    obs = torch.rand(64, 4)
    v, mu, l_matrix = net(obs)
    assert v.shape == (2, 64) and mu.shape == (2, 64, 4) and l_matrix.shape == (2, 64, 4, 4)
    assert torch.all(torch.triu(l_matrix, diagonal=1) == 0), "L must be lower-triangular"
    assert torch.all(torch.diagonal(l_matrix, dim1=-2, dim2=-1) > 0), "L's diagonal is exponentiated"
    p = net.p_matrix(obs)
    assert torch.allclose(p, p.transpose(-2, -1))
    assert torch.all(torch.linalg.eigvalsh(p.double()) > 0)


def test_maximum_of_q_is_at_mu() -> None:
    torch.manual_seed(1)
    net = NAFNetwork(4, 4, NAFConfig(), members=1)
    obs = torch.rand(32, 4)
    v, mu, _ = net(obs)
    q_at_mu, v_again = net.q_value(obs, mu[0])
    assert torch.allclose(q_at_mu, v, atol=1e-6) and torch.allclose(v_again, v)
    for _ in range(5):
        q_off, _ = net.q_value(obs, mu[0] + 0.1 * torch.randn(32, 4))
        assert torch.all(q_off < q_at_mu)


def test_twin_target_takes_the_min() -> None:
    agent = _setup(NAF2(NAF2Config(gamma=0.9, reward_power=1.0), seed=0))
    _, target, _ = agent._nets()
    with torch.no_grad():  # make the twins disagree by a known offset
        target.heads.bias[0, 0, 0] += 3.0
        target.heads.bias[1, 0, 0] -= 3.0
    next_obs = torch.rand(16, 4)
    rewards = -torch.rand(16)
    terminated = (torch.arange(16) % 4 == 0).float()
    y = agent._td_target(rewards, next_obs, terminated)
    v_each = target(next_obs)[0]
    assert v_each.shape == (2, 16) and torch.all(v_each[1] < v_each[0])
    assert torch.allclose(y, rewards + 0.9 * (1 - terminated) * torch.minimum(v_each[0], v_each[1]))
    assert torch.allclose(y[terminated == 1], rewards[terminated == 1]), "no bootstrap past termination"
    # the twins' mean in the target was measured and rejected (decision 025): the option is gone
    with pytest.raises(ValidationError, match="'twin_target' was removed"):
        NAF2Config(gamma=0.9, reward_power=1.0, twin_target="mean")


def test_reward_power_sharpens_rewards_near_zero() -> None:
    agent = _setup(NAF2(NAF2Config(gamma=0.0, reward_power=0.5), seed=0))
    rewards = torch.tensor([-1.0, -0.25, -0.04, 0.09])
    y = agent._td_target(rewards, torch.rand(4, 4), torch.zeros(4))
    assert torch.allclose(y, torch.tensor([-1.0, -0.5, -0.2, 0.3]))


def test_smoothing_noise_is_clipped_and_only_in_naf2() -> None:
    agent = _setup(NAF2(NAF2Config(smoothing_sigma=10.0, smoothing_clip=0.1), seed=0))
    actions = torch.zeros(1000, 4)
    smoothed = agent._replayed_actions(actions)
    assert smoothed.abs().max() <= 0.1 + 1e-7
    assert smoothed.abs().min() > 0.0 and smoothed.std() > 0.05  # noise is there, clipped at +-0.1
    edge = agent._replayed_actions(torch.ones(100, 4))
    assert edge.max() <= 1.0, "smoothed actions stay in the action box"
    naf = _setup(NAF(NAFConfig(), seed=0))
    assert torch.equal(naf._replayed_actions(actions), actions)


@pytest.mark.slow
def test_short_training_improves_success() -> None:
    eval_env = make_sim_env(0.0, 0.0, seed=1)
    agent = NAF2(NAF2Config(), seed=0)
    _setup(agent)
    before = evaluate(agent, eval_env, n_episodes=30, seed=123).success_rate
    # 500 steps: after 400 the larger early exploration (0.8 -> 0.5 over 500 steps) had reached only 0.23
    agent.learn(make_sim_env(0.0, 0.0, seed=0), budget=500)
    after = evaluate(agent, eval_env, n_episodes=30, seed=123).success_rate
    assert after >= before + 0.3, (before, after)


def test_checkpoint_round_trip_predicts_the_same() -> None:
    agent = make_agent("naf2", FAST, seed=3)
    agent.learn(make_sim_env(0.0, 0.0, seed=3), budget=40)
    restored = load_agent("naf2", agent.save())
    assert isinstance(restored, NAF2)
    obs = np.random.default_rng(0).uniform(0, 1, size=(20, 4)).astype(np.float32)
    np.testing.assert_array_equal(agent.predict(obs)[0], restored.predict(obs)[0])
    assert restored.steps == 40 and restored.config == agent.config
    # training goes on identically from the restored copy (buffer, optimiser and RNG states came along)
    agent.learn(make_sim_env(0.0, 0.0, seed=5), budget=15)
    restored.learn(make_sim_env(0.0, 0.0, seed=5), budget=15)
    np.testing.assert_array_equal(agent.predict(obs)[0], restored.predict(obs)[0])
    with pytest.raises(ValueError, match="naf2"):
        NAF.load(agent.save())


def test_same_seed_same_training() -> None:
    def run(seed: int) -> tuple[NAF, list[float]]:
        rewards: list[float] = []
        agent = make_agent("naf2", FAST, seed=seed)
        assert isinstance(agent, NAF)
        agent.learn(make_sim_env(0.0, 0.0, seed=seed), 50, lambda _a, p: rewards.append(p.last_reward) or True)
        return agent, rewards

    (a, ra), (b, rb), (_, rc) = run(7), run(7), run(8)
    assert ra == rb and ra != rc
    for pa, pb in zip(a._nets()[0].parameters(), b._nets()[0].parameters(), strict=True):
        assert torch.equal(pa, pb)


def test_callback_reports_every_step_and_can_stop() -> None:
    seen: list[int] = []
    agent = make_agent("naf", FAST, seed=0)
    agent.learn(make_sim_env(0.0, 0.0, seed=0), 100, lambda _a, p: seen.append(p.steps) or p.steps < 25)
    assert seen == list(range(1, 26))


def test_bad_configs_fail_with_the_field_name() -> None:
    with pytest.raises(ValidationError, match="learning_rate"):
        NAF2Config(learning_rate=-1.0)
    with pytest.raises(ValidationError, match="bogus"):
        make_agent("naf2", {"bogus": 1})
    with pytest.raises(ValidationError, match="smoothing_sigma"):
        make_agent("naf", {"smoothing_sigma": 0.1})  # NAF has no target smoothing
    with pytest.raises(ValidationError, match="noise_schedule"):
        make_agent("naf2", {"noise_schedule": "sometimes"})
    with pytest.raises(TypeError, match="NAF2Config"):
        NAF2(NAFConfig())


def test_pretrain_on_recorded_buffer_then_continue_online(fermi_training_buffer: Path) -> None:
    data: Transitions = load_fermi_pickle(fermi_training_buffer)
    agent = _setup(NAF2(NAF2Config(**FAST), seed=0))
    obs = np.random.default_rng(0).uniform(0, 1, size=(10, 4)).astype(np.float32)
    untrained = agent.predict(obs)[0]
    metrics = agent.pretrain(data, gradient_steps=30)
    assert agent.buffer is not None and len(agent.buffer) == len(data) == 938
    assert np.isfinite(metrics["loss"]) and not np.array_equal(untrained, agent.predict(obs)[0])
    agent.learn(make_sim_env(0.0, 0.0, seed=0), budget=20)
    assert len(agent.buffer) == 958 and agent.steps == 20
    with pytest.raises(ValueError, match="action dim"):
        agent.add_transitions(Transitions.empty(4, 3))
    with pytest.raises(RuntimeError, match="no networks"):
        NAF2().pretrain(data, 1)


@pytest.mark.slow
def test_benchmark_harness_json(tmp_path: Path) -> None:
    from beamtune_cli.app import app

    path = tmp_path / "se.json"
    png = tmp_path / "se.png"
    params = [f"--param={k}={json.dumps(v)}" for k, v in FAST.items()]
    result = CliRunner().invoke(
        app,
        ["bench", "sample-efficiency", "--algo", "oracle,naf2", "--seeds", "0", "--budget", "20", "--eval-every", "10",
         "--threads", "1", "--json", str(path), "--plot", str(png), *params],
    )
    assert result.exit_code == 0, result.output
    runs = json.loads(path.read_text())["runs"]
    assert [r["algo"] for r in runs] == ["oracle", "naf2"]
    for run in runs:
        for key in ("algo", "noise", "lag", "budget", "median_steps_to_solve", "solved_fraction",
                    "median_final_mean_episode_length", "median_train_wall_s", "oracle_mean_episode_length",
                    "torch_version", "torch_threads", "load_average_before", "per_seed"):
            assert key in run, key
        seed = run["per_seed"][0]
        for key in ("seed", "steps_to_solve", "final_success_rate", "final_measured_success_rate",
                    "final_mean_episode_length", "train_wall_s", "learning_curve"):
            assert key in seed, key
    oracle, naf2 = runs
    assert oracle["per_seed"][0]["steps_to_solve"] == 0 and oracle["median_final_mean_episode_length"] < 4.6
    assert [point[0] for point in naf2["per_seed"][0]["learning_curve"]] == [10, 20]
    assert naf2["per_seed"][0]["compute_s_per_real_step"] > 0
    for run in runs:  # 100 final-check starts: every one without a confirmed success is counted once, by why
        seed = run["per_seed"][0]
        assert set(seed["final_failures"]) == {"dark", "below", "unconfirmed"}
        assert sum(seed["final_failures"].values()) == round(100 * (1 - seed["final_measured_success_rate"]))
    assert png.stat().st_size > 1000
    bad = CliRunner().invoke(app, ["bench", "sample-efficiency", "--algo", "naf2", "--param", "nope=1"])
    assert bad.exit_code == 2 and "nope" in bad.output


@pytest.mark.slow
def test_benchmark_is_reproducible() -> None:
    a = run_benchmark("naf", [1], budget=30, eval_every=15, params=FAST, threads=1)
    b = run_benchmark("naf", [1], budget=30, eval_every=15, params=FAST, threads=1)
    assert a["per_seed"][0]["learning_curve"] == b["per_seed"][0]["learning_curve"]
    assert a["per_seed"][0]["final_mean_episode_length"] == b["per_seed"][0]["final_mean_episode_length"]


class _RecordCommands(gym.Wrapper):  # type: ignore[type-arg]
    """Records the env's commanded setting and the read-back after every step."""

    def __init__(self, env: gym.Env) -> None:  # type: ignore[type-arg]
        super().__init__(env)
        self.commanded: list[np.ndarray] = []
        self.readbacks: list[np.ndarray] = []

    def step(self, action):  # type: ignore[no-untyped-def]
        out = super().step(action)
        self.commanded.append(self.env.unwrapped.commanded_state)  # type: ignore[attr-defined]
        self.readbacks.append(np.asarray(out[0], dtype=np.float64))
        return out


def test_track_commands_learns_from_the_commanded_setting_under_lag() -> None:
    env = _RecordCommands(make_sim_env(0.0, 0.5, seed=0))
    agent = make_agent("naf2", FAST | {"track_commands": True}, seed=0)
    agent.learn(env, budget=200)
    assert isinstance(agent, NAF2) and agent.buffer is not None and len(agent.buffer) == 200
    commanded = np.array(env.commanded)
    tracked_wrong = np.abs(agent.buffer.next_obs[:200].numpy() - commanded).max(axis=1) > 1e-3
    readback_wrong = np.abs(np.array(env.readbacks) - commanded).max(axis=1) > 1e-3
    # half the read-backs are stale; the tracked command is wrong only until the first fresh
    # read-back of an episode whose reset read-back was stale
    assert readback_wrong.mean() > 0.3 and tracked_wrong.mean() < 0.3 * readback_wrong.mean()
    without = make_agent("naf2", FAST | {"track_commands": False}, seed=0)
    without.learn(env := _RecordCommands(make_sim_env(0.0, 0.5, seed=0)), budget=200)
    assert without.buffer is not None
    assert np.abs(without.buffer.next_obs[:200].numpy() - np.array(env.commanded)).max(axis=1).__gt__(1e-3).mean() > 0.3


def test_track_commands_predict_carries_the_command_as_state() -> None:
    env = make_sim_env(0.0, 0.5, seed=1)
    agent = _setup(make_agent("naf2", FAST | {"track_commands": True}, seed=1))
    obs, _ = env.reset(options={"state": [0.1, 0.9, 0.2, 0.8]})
    # start from a wrong command (as after a stale reset read-back); every loop then hands back the
    # command the env really sent (the safety layer may hold a step short while a read-back is stale,
    # which no prediction can know), so the tracking is right after every step, stale or not
    state: Any = (obs, obs + 0.05)
    stale, right = 0, []
    for _ in range(20):
        action, state = agent.predict(obs, state)
        obs, _, _, _, info = env.step(action)
        state = follow_command(agent, state, info)
        right.append(bool(np.abs(state[1] - env.commanded_state).max() < 1e-6))
        stale += int(np.abs(obs - env.commanded_state).max() > 1e-3)
    assert stale > 0 and all(right), right
    # the action is the one for the tracked command, not for the read-back
    assert np.array_equal(agent.predict(obs, state)[0], agent.predict(state[1].astype(np.float32))[0])
    # a new episode starts from its observation, whatever state is passed in
    _, restart = agent.predict(obs, state, np.array([True]))
    np.testing.assert_allclose(restart[1], agent.next_command(obs, agent.predict(obs)[0]))
    # without tracking the state stays None, as for any SB3 feed-forward policy
    assert _setup(make_agent("naf2", FAST | {"track_commands": False}, seed=1)).predict(obs, state)[1] is None


def test_recent_fraction_draws_that_share_from_the_newest_transitions() -> None:
    from agents.naf import _ReplayBuffer

    buffer = _ReplayBuffer(1, 1, size=50)
    for i in range(70):  # wraps around: the newest 10 are 60..69
        buffer.add(np.array([i]), np.zeros(1), 0.0, np.array([i]), False)
    rng = np.random.default_rng(0)
    obs = buffer.sample(40, rng, recent=30, window=10)[0].numpy().ravel()
    assert obs.min() >= 20 and set(obs[10:]) <= set(range(60, 70)) and len(set(obs[10:])) > 5
    assert obs[:10].min() < 60  # the rest is uniform over the buffer
    with pytest.raises(ValidationError, match="recent_fraction"):
        NAF2Config(recent_fraction=1.5)


def test_removed_options_load_at_their_kept_value_and_are_refused_otherwise() -> None:
    """n_step, mu_head, bootstrap_terminal (both) and twin_target (NAF2) were measured, rejected and removed: run
    params and checkpoints that carry one at the value the code kept still load, any other value is refused."""
    kept = {"n_step": 1, "mu_head": "tanh", "bootstrap_terminal": False}
    assert make_agent("naf", kept).config == NAFConfig()
    assert make_agent("naf2", kept | {"twin_target": "min"}).config == NAF2Config()
    agent = make_agent("naf2", FAST, seed=3)
    agent.learn(make_sim_env(0.0, 0.0, seed=3), budget=20)

    def with_config(extra: dict[str, Any]) -> bytes:  # the checkpoint as written while the options existed
        state = torch.load(io.BytesIO(agent.save()), weights_only=True)
        state["config"] = json.dumps(json.loads(state["config"]) | extra)
        out = io.BytesIO()
        torch.save(state, out)
        return out.getvalue()

    restored = load_agent("naf2", with_config(kept | {"twin_target": "min"}))
    obs = np.random.default_rng(0).uniform(0, 1, size=(20, 4)).astype(np.float32)
    assert restored.config == agent.config
    np.testing.assert_array_equal(restored.predict(obs)[0], agent.predict(obs)[0])
    for key, other in (("n_step", 3), ("mu_head", "linear"), ("bootstrap_terminal", True), ("twin_target", "mean")):
        with pytest.raises(ValidationError, match=f"'{key}' was removed") as refused:
            make_agent("naf2", {key: other})
        assert [e["loc"] for e in refused.value.errors()] == [(key,)]
        with pytest.raises(ValueError, match=f"'{key}' was removed"):
            load_agent("naf2", with_config({key: other}))
    with pytest.raises(ValidationError, match="twin_target"):
        make_agent("naf", {"twin_target": "min"})  # NAF never had twins


def test_reward_from_estimate_learns_the_confirmation_estimate_not_the_triggering_reading() -> None:
    """On the twin (8 % noise) a reading above the threshold is confirmed by more readings; with
    `reward_from_estimate` (NAF2's default) the stored reward is -(1 - their estimate), elsewhere the reading's."""
    def rows(params: dict[str, Any]) -> tuple[np.ndarray, list[dict[str, Any]]]:
        env = make_sim_env(0.0, 0.0, seed=3, env_name="twin")
        infos: list[dict[str, Any]] = []
        agent = make_agent("naf2", FAST | {"warmup_steps": 400} | params, seed=3)
        # start every episode on the twin's top so that confirmations happen
        top = env.unwrapped.machine.inner.params.center
        reset = env.reset
        env.reset = lambda **kw: reset(**{**kw, "options": {"state": top}})  # type: ignore[method-assign]
        agent.learn(env, 60, lambda _a, p: infos.append(p.last_info) or True)
        assert isinstance(agent, NAF) and agent.buffer is not None
        learnable = [i for i in infos if i.get("learnable", True)]  # frozen readings are not stored
        return agent.buffer.rewards[: len(agent.buffer)].numpy().astype(np.float64), learnable

    plain, infos = rows({"reward_from_estimate": False})
    confirmed = np.array([i.get("confirmation") is not None for i in infos])
    assert 0 < confirmed.sum() < len(infos)
    estimate, _ = rows({})  # NAF2's default; the same seeded run: the same readings
    reading = np.array([i["intensity"] for i in infos])
    est = np.array([i["estimate"] for i in infos])
    np.testing.assert_allclose(plain, -(1.0 - reading), atol=1e-6)
    np.testing.assert_allclose(estimate[confirmed], -(1.0 - est[confirmed]), atol=1e-6)
    np.testing.assert_allclose(estimate[~confirmed], plain[~confirmed], atol=1e-6)
    assert not np.allclose(estimate[confirmed], plain[confirmed])


def test_aim_above_steps_to_the_top_of_a_ridge_fitted_to_the_buffer() -> None:
    """NAF2's final approach (on by default): the deterministic policy steps onto the top of a ridge fitted to
    its replay buffer where the top is within one step and rated above the bar; far from it, with too few rows,
    or with the option off, mu's step; exploration never aims."""
    peak = np.array([0.45, 0.55, 0.5, 0.6])
    data = peak_transitions(peak, np.random.default_rng(3))
    assert NAF2Config().aim_above == -0.05 and NAFConfig().aim_above is None
    agent = _setup(NAF2(NAF2Config(track_commands=False), seed=0))
    near = (peak + np.array([0.05, -0.04, 0.03, -0.05])).astype(np.float32)
    far = np.array([0.05, 0.95, 0.05, 0.05], np.float32)
    agent.add_transitions(data.slice(0, 50))  # fewer rows than five per ridge parameter: no fit, mu's step
    policy_near, policy_far = (agent.predict(x)[0] for x in (near, far))
    np.testing.assert_allclose(policy_near, agent._mu(near)[0] / 12, atol=1e-6)
    agent.add_transitions(data.slice(50, 400))
    aimed_near, aimed_far = agent.predict(near)[0], agent.predict(far)[0]
    assert np.all(np.abs(aimed_near) <= 1 / 12 + 1e-6)
    assert np.linalg.norm(near + aimed_near - peak) < 0.02 < np.linalg.norm(near + policy_near - peak)
    np.testing.assert_array_equal(aimed_far, policy_far)  # the top is out of reach: mu's step
    agent.config = NAF2Config(track_commands=False, aim_above=None)  # off: mu's step at the same buffer
    np.testing.assert_allclose(agent.predict(near)[0], policy_near, atol=1e-6)
    agent.config = NAF2Config(track_commands=False)
    restored = NAF2.load(agent.save())  # the fit is the buffer's: a restored agent aims the same
    np.testing.assert_allclose(restored.predict(near)[0], aimed_near, atol=1e-6)
    explored = np.array([agent.predict(near, deterministic=False)[0] for _ in range(50)])
    assert np.linalg.norm(explored.mean(axis=0) - policy_near) < np.linalg.norm(explored.mean(axis=0) - aimed_near)


def test_aim_fits_the_newest_rows_so_an_older_machine_in_the_buffer_does_not_pull_the_aim(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import agents.naf as naf_module

    monkeypatch.setattr(naf_module, "AIM_FIT_ROWS", 400)
    rng = np.random.default_rng(4)
    old_peak, new_peak = np.array([0.3, 0.3, 0.3, 0.3]), np.array([0.36, 0.36, 0.24, 0.24])
    agent = _setup(NAF2(NAF2Config(track_commands=False, aim_above=-0.05, buffer_size=600), seed=0))
    # the ring buffer (600) wraps: its newest 400 rows are the new machine's
    agent.add_transitions(peak_transitions(old_peak, rng))
    agent.add_transitions(peak_transitions(new_peak, rng))
    start = np.full(4, 0.3, dtype=np.float32)
    aimed = start + agent.predict(start)[0]
    assert np.linalg.norm(aimed - new_peak) < 0.02
