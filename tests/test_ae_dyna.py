"""AE-DYNA: the anchored ensemble, the synthetic env and both agents."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from agents.ae_dyna import METRPO, AEDynaSAC, AEDynaSACConfig, METRPOConfig
from agents.base import Progress
from agents.data import load_fermi_pickle
from agents.dynamics import AnchoredEnsemble, EnsembleConfig, RidgeResidual
from agents.evaluation import evaluate
from agents.model_env import ModelVecEnv, unit_to_action
from agents.registry import make_agent
from machine_interface.config import make_fermi_sim_env
from machine_interface.env import MachineEnv
from machine_interface.fermi_sim import HALF_RANGE, MAX_STEP, REFERENCE, FermiSim
from machine_interface.safety import SafeMachine, Window
from tests.landscapes import peak_transitions

torch.set_num_threads(1)

BUFFER = Path("/work/shared/data/fermi2020/naf2_double_q_training_buffer.pkl")
for candidate in (Path(__file__).resolve().parents[1] / "data/fermi2020/naf2_double_q_training_buffer.pkl", BUFFER):
    if candidate.exists():
        BUFFER = candidate
        break

UNIT = (np.zeros(1), np.ones(1))


def _toy(n: int, seed: int = 0) -> tuple[np.ndarray, ...]:
    """1-D toy: state in [0, 0.3] only, reward sin(6 s); the state does not move."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(0.0, 0.3, size=(n, 1))
    a = rng.uniform(-0.1, 0.1, size=(n, 1))
    return s, a, np.sin(6 * s[:, 0]), s.copy()


def _toy_model(sigma_eps: float = 0.05, seed: int = 0, **kw: object) -> AnchoredEnsemble:
    config = EnsembleConfig(model="ensemble", n_members=5, sigma_eps=sigma_eps, max_epochs=150, learning_rate=3e-3,
                            **kw)
    bounds = (-0.1 * np.ones(1), 0.1 * np.ones(1))
    return AnchoredEnsemble(1, 1, config, seed=seed, obs_bounds=UNIT, action_bounds=bounds)


def _anchor_distance(model: AnchoredEnsemble) -> float:
    net = model.dynamics
    return float(sum(((w.detach() - aw) ** 2).sum() for w, (aw, _) in zip(net.weights, net.anchors(), strict=True)))


def test_anchors_are_drawn_per_member_and_stay_fixed() -> None:
    model = _toy_model()
    anchors = [a.clone() for a, _ in model.dynamics.anchors()]
    first = anchors[0]
    assert not torch.allclose(first[0], first[1]), "members must have different anchors"
    model.fit(*_toy(60))
    for before, (after, _) in zip(anchors, model.dynamics.anchors(), strict=True):
        assert torch.equal(before, after)  # the fit moves the weights, never the anchors
    assert _anchor_distance(model) > 0


def test_regulariser_pulls_towards_the_anchors() -> None:
    loose, tight = _toy_model(sigma_eps=0.01), _toy_model(sigma_eps=2.0)
    loose.fit(*_toy(60))
    tight.fit(*_toy(60))
    # Same anchors (same seed), stronger Gamma = sigma_eps^2 / sigma_prior^2: much closer to them.
    assert _anchor_distance(tight) < 0.5 * _anchor_distance(loose)


def test_members_agree_on_the_data_and_disagree_away_from_it() -> None:
    model = _toy_model(reward_input="joint")
    model.fit(*_toy(80))
    on = model.predict(np.full((20, 1), 0.15), np.zeros((20, 1)))
    off = model.predict(np.full((20, 1), 0.95), np.zeros((20, 1)))
    assert np.abs(on.reward_mean - np.sin(0.9)).max() < 0.15
    assert off.reward_std.mean() > 3 * on.reward_std.mean()


def _fermi_model(n: int = 80) -> tuple[AnchoredEnsemble, np.ndarray]:
    rng = np.random.default_rng(1)
    s = rng.uniform(0, 1, (n, 4))
    a = rng.uniform(-1 / 12, 1 / 12, (n, 4))
    s2 = np.clip(s + a, 0, 1)
    r = -(1 - np.exp(-np.sum((s2 - 0.5) ** 2, axis=1) / 0.05))
    model = AnchoredEnsemble(
        4,
        4,
        EnsembleConfig(model="ensemble", max_epochs=30),
        seed=0,
        obs_bounds=(np.zeros(4), np.ones(4)),
        action_bounds=(-np.ones(4) / 12, np.ones(4) / 12),
    )
    model.fit(s, a, r, s2)
    return model, s


def test_synthetic_env_respects_limits_termination_and_horizon() -> None:
    env = make_fermi_sim_env(max_episode_steps=10)
    model, starts = _fermi_model()
    venv = ModelVecEnv(
        model, starts, env.observation_space, env.action_space, num_envs=32, horizon=3, terminate_above=None, seed=0
    )
    obs = venv.reset()
    assert {tuple(o) for o in obs.round(6)} <= {tuple(s) for s in starts.astype(np.float32).round(6)}
    for t in range(3):
        obs, rewards, dones, infos = venv.step(np.full((32, 4), 50.0))  # far outside [-1, 1]
        assert np.all(obs >= 0) and np.all(obs <= 1)
        assert np.all(dones) == (t == 2)
    assert all(info["TimeLimit.truncated"] for info in infos) and all("terminal_observation" in i for i in infos)
    np.testing.assert_allclose(unit_to_action(np.full(4, 50.0), env.action_space), env.action_space.high)

    venv = ModelVecEnv(
        model,
        starts,
        env.observation_space,
        env.action_space,
        num_envs=8,
        horizon=10,
        terminate_above=-10.0,
        uncertainty="step",
        seed=0,
    )
    venv.reset()
    _, rewards, dones, infos = venv.step(np.zeros((8, 4)))
    assert np.all(dones) and not any(info["TimeLimit.truncated"] for info in infos)
    for mode in ("sample", "pessimistic"):
        venv.uncertainty = mode
        obs, rewards, _, _ = venv.step(np.zeros((8, 4)))
        assert np.all(np.isfinite(rewards)) and np.all(obs >= 0) and np.all(obs <= 1)


TINY = {
    "initial_steps": 60,
    "batch_steps": 30,
    "epoch_steps": 1000,
    "max_epochs": 2,
    "n_envs": 1,
    "gradient_steps": 1,
    "batch_size": 64,
    "learning_starts": 64,
}


@pytest.mark.slow
def test_short_seeded_run_improves_over_the_untrained_controller() -> None:
    env = make_fermi_sim_env(max_episode_steps=10, seed=3)
    eval_env = make_fermi_sim_env(max_episode_steps=10, seed=4)
    agent = AEDynaSAC(AEDynaSACConfig.model_validate(TINY), seed=0)
    before = evaluate(agent, eval_env, n_episodes=20)
    seen: list[int] = []
    agent.learn(env, budget=70, callback=lambda a, p: seen.append(p.steps) or True)
    after = evaluate(agent, eval_env, n_episodes=20)
    assert seen == list(range(1, 71))  # one callback per real step, only real steps counted
    assert len(agent.data) == 70 and agent.fits == 2 and agent.compute_seconds > 0
    final_before = np.mean([e.final_intensity for e in before.episodes])
    final_after = np.mean([e.final_intensity for e in after.episodes])
    assert final_after > final_before + 0.1
    assert after.success_rate > before.success_rate


class UntouchableMachine:
    """A fault fake: describes its actuators but raises on any I/O, to prove offline mode never reaches it."""

    def __init__(self) -> None:
        self.actuators = FermiSim().actuators

    def _touched(self, *args: object) -> None:
        raise AssertionError("offline training touched the machine")

    read_actuators = write_actuators = read_objective = beam_available = _touched

    def close(self) -> None:
        pass


def _tiny_sac(epoch_steps: int, max_epochs: int, model_epochs: int, model: str = "physics-residual") -> AEDynaSAC:
    """A seeded AE-DYNA-SAC small enough for offline training in seconds. `model="ensemble"` (the MLP
    ensemble) where the test is not about the model: the ridge fits of the default take most of the time."""
    ensemble = {"model": model, "max_epochs": model_epochs}
    config = {**TINY, "epoch_steps": epoch_steps, "max_epochs": max_epochs, "ensemble": ensemble}
    return AEDynaSAC(AEDynaSACConfig.model_validate(config), seed=0)


def test_offline_training_on_a_shared_buffer_never_touches_a_machine() -> None:
    data = load_fermi_pickle(BUFFER).slice(0, 120)
    env = MachineEnv(
        SafeMachine(UntouchableMachine(), limits=[(0, 262144)] * 4, max_step=MAX_STEP),  # type: ignore[arg-type]
        Window(REFERENCE, HALF_RANGE),
    )
    agent = METRPO(
        METRPOConfig.model_validate(
            {"epoch_steps": 512, "n_envs": 8, "n_steps": 64, "max_epochs": 1,
             "ensemble": {"model": "ensemble", "max_epochs": 40}}
        ),
        seed=0,
    )
    agent.setup(env.observation_space, env.action_space)
    agent.learn_offline(data, budget=512)
    action, _ = agent.predict(data.obs[:5].astype(np.float32))
    assert action.shape == (5, 4) and np.all(np.abs(action) <= 1 / 12 + 1e-6)
    assert agent.model is not None and agent.model.fitted and agent.controller is not None
    # without any spaces at all, read off the data
    agent2 = _tiny_sac(epoch_steps=200, max_epochs=1, model_epochs=40, model="ensemble")
    agent2.learn_offline(data, budget=200)
    assert agent2.action_space is not None and np.allclose(agent2.action_space.high, np.abs(data.actions).max(0))


@pytest.mark.slow
def test_save_load_round_trip() -> None:
    agent = _tiny_sac(epoch_steps=200, max_epochs=1, model_epochs=40)
    data = load_fermi_pickle(BUFFER).slice(0, 100)
    agent.learn_offline(data, budget=200)
    restored = AEDynaSAC.load(agent.save())
    obs = data.obs[:10].astype(np.float32)
    np.testing.assert_allclose(restored.predict(obs)[0], agent.predict(obs)[0], atol=1e-6)
    assert restored.model is not None and agent.model is not None
    np.testing.assert_allclose(
        restored.model.predict(data.obs, data.actions).rewards,
        agent.model.predict(data.obs, data.actions).rewards,
        atol=1e-6,
    )
    assert restored.config == agent.config and len(restored.data) == 100
    with pytest.raises(ValueError, match="ae-dyna-sac"):
        METRPO.load(agent.save())
    with pytest.raises(ValueError, match="not a saved"):
        AEDynaSAC.load(b"garbage")


def test_bad_config_errors_name_the_field() -> None:
    with pytest.raises(ValidationError, match="n_envs"):
        make_agent("ae-dyna-sac", {"n_envs": 0})
    with pytest.raises(ValidationError, match="no_such_option"):
        make_agent("me-trpo", {"no_such_option": 1})
    with pytest.raises(ValidationError, match="n_members"):
        make_agent("ae-dyna-sac", {"ensemble": {"n_members": 0}})
    with pytest.raises(ValidationError, match="uncertainty"):
        make_agent("me-trpo", {"uncertainty": "optimistic"})
    assert isinstance(make_agent("me-trpo", {}, seed=1), METRPO)


def test_both_variants_model_the_reward_with_the_ridge_by_default_and_a_partial_override_keeps_it() -> None:
    for config in (AEDynaSACConfig(), METRPOConfig()):
        assert (config.ensemble.model, config.ensemble.ridge_center_in_box) == ("physics-residual", True)
    tuned = AEDynaSACConfig.model_validate({"ensemble": {"max_epochs": 30}}).ensemble
    assert (tuned.model, tuned.ridge_center_in_box, tuned.max_epochs) == ("physics-residual", True, 30)
    built = AEDynaSACConfig(ensemble=EnsembleConfig(max_epochs=30)).ensemble  # the defaults are EnsembleConfig's own
    assert (built.model, built.ridge_center_in_box) == ("physics-residual", True)
    saved = AEDynaSACConfig.model_validate({"ensemble": {"model": "ensemble"}})
    assert AEDynaSACConfig.model_validate(saved.model_dump()).ensemble.model == "ensemble"  # a saved choice stays
    agent = make_agent("ae-dyna-sac", {}, seed=0)
    env = make_fermi_sim_env(max_episode_steps=10)
    agent.setup(env.observation_space, env.action_space)
    assert isinstance(agent, AEDynaSAC) and agent.model is not None
    assert isinstance(agent.model.reward_net, RidgeResidual)


@pytest.mark.slow
def test_recency_weighting_follows_the_newer_landscape() -> None:
    """The same states twice: first with reward sin(6 s), later shifted by +0.5 (the machine drifted). Every
    row alike, the fit lands between the two; with a half-life of a tenth of the rows, near the newer one."""
    from agents.dynamics import recency_weights

    assert recency_weights(10, 0) is None
    w = recency_weights(4, 1)
    assert w is not None and w.mean() == pytest.approx(1.0) and w[-1] == pytest.approx(2 * w[-2])
    s, a, r, s2 = _toy(80)
    data = (np.concatenate([s, s]), np.concatenate([a, a]), np.concatenate([r, r + 0.5]), np.concatenate([s2, s2]))
    probe = s[:20]
    errors = {}
    for half_life in (0, 16):
        model = _toy_model(recency_half_life=half_life)
        model.fit(*data)
        predicted = model.predict(probe, a[:20]).rewards.mean(axis=0)
        errors[half_life] = float(np.mean(np.abs(predicted - (r[:20] + 0.5))))
    assert errors[0] > 0.15 and errors[16] < 0.1, errors


def test_training_and_a_reloaded_controller_leave_no_sb3_folders(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """SB3's default logger makes an empty /tmp/SB3-<time> folder per `learn` (one per controller epoch)."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    agent = _tiny_sac(epoch_steps=100, max_epochs=2, model_epochs=20, model="ensemble")
    data = load_fermi_pickle(BUFFER).slice(0, 60)
    agent.learn_offline(data, budget=200)
    restored = AEDynaSAC.load(agent.save())
    restored.learn_offline(data, budget=100)
    assert not list(tmp_path.glob("SB3-*"))


@pytest.mark.slow
def test_the_final_approach_steps_to_the_models_top_only_where_the_model_rates_it_above_the_bar() -> None:
    """`aim_above`: within one step of the top the agent steps onto the model's top (the twin's confirmation
    needs the top, not the threshold); far from it, or with the option off, the policy's own step."""
    peak = np.array([0.45, 0.55, 0.5, 0.6])
    data = peak_transitions(peak, np.random.default_rng(3))
    env = make_fermi_sim_env(max_episode_steps=10)
    assert AEDynaSACConfig().aim_above == METRPOConfig().aim_above == -0.05  # on by default, measured on both
    agent = _tiny_sac(epoch_steps=200, max_epochs=1, model_epochs=60)
    agent.config = agent.config.model_copy(update={"aim_above": None})
    agent.setup(env.observation_space, env.action_space)
    agent.learn_offline(data, budget=200)
    near = (peak + np.array([0.05, -0.04, 0.03, -0.05])).astype(np.float32)
    far = np.array([0.05, 0.95, 0.05, 0.05], np.float32)
    policy_near, policy_far = agent.predict(near)[0], agent.predict(far)[0]

    agent.config = agent.config.model_copy(update={"aim_above": -0.05})
    aimed_near, aimed_far = agent.predict(near)[0], agent.predict(far)[0]
    assert np.all(np.abs(aimed_near) <= 1 / 12 + 1e-6)
    assert np.linalg.norm(near + aimed_near - peak) < 0.02 < np.linalg.norm(near + policy_near - peak)
    np.testing.assert_array_equal(aimed_far, policy_far)  # the top is out of reach: the policy's step
    np.testing.assert_array_equal(agent.predict(near)[0], aimed_near)  # deterministic
    restored = AEDynaSAC.load(agent.save())
    np.testing.assert_allclose(restored.predict(near)[0], aimed_near, atol=1e-6)  # the option is saved


def test_refits_follow_real_steps_when_frozen_readings_are_not_learned_from(tmp_path: Path) -> None:
    """A twin whose readings freeze a third of the time (July 2020: 1.2 %): the frozen steps are not learned
    from, and the model is still refitted on the grid of real steps (random walk 20, batches of 10), so a
    verification every 10 steps sees the controller that learned from every step counted so far."""
    from machine_interface.config import FermiTwinConfig, make_env
    from machine_interface.fermi_twin import DEFAULT_PARAMS, FermiTwinOptions, TwinParams

    params = TwinParams.load(DEFAULT_PARAMS).model_copy(update={"frozen": 0.3})
    path = tmp_path / "frozen_twin.json"
    path.write_text(params.model_dump_json())
    env = make_env(FermiTwinConfig(name="frozen", twin=FermiTwinOptions(params=str(path), seed=0)),
                   max_episode_steps=10)
    agent = AEDynaSAC(AEDynaSACConfig.model_validate(
        {**TINY, "initial_steps": 20, "batch_steps": 10, "epoch_steps": 100, "max_epochs": 1,
         "learning_starts": 50, "ensemble": {"model": "ensemble", "max_epochs": 5}}), seed=0)
    fitted_at: list[tuple[int, int]] = []
    frozen = unlearnable = 0

    def record(a: object, progress: Progress) -> bool:
        nonlocal frozen, unlearnable
        frozen += bool(progress.last_info.get("frozen"))
        unlearnable += not progress.last_info.get("learnable", True)
        if "fit_seconds" in progress.metrics:
            fitted_at.append((progress.steps, int(progress.metrics["data"])))
        return True

    agent.learn(env, 40, record)
    assert frozen >= 4
    assert [steps for steps, _ in fitted_at] == [20, 30, 40]
    assert all(rows <= steps for steps, rows in fitted_at) and fitted_at[-1][1] == 40 - unlearnable


@pytest.mark.parametrize("algorithm", ["ae-dyna-sac", "me-trpo"])
def test_a_long_computation_reports_its_phase_and_stops_when_its_owner_asks(
        algorithm: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The owner's hook hears the model fit and the controller's training between two real steps and can stop
    them there (a cancel); a hook that never stops changes nothing in a seeded run."""
    import agents.base

    monkeypatch.setattr(agents.base, "INTERRUPT_CHECK_S", 0.0)  # every tick asks: the test counts, not times
    data = load_fermi_pickle(BUFFER).slice(0, 100)
    config = {"net_arch": [16, 16], "epoch_steps": 128, "max_epochs": 1, "n_envs": 4, "n_steps": 32,
              "ensemble": {"model": "ensemble", "max_epochs": 20}}

    def agent() -> AEDynaSAC | METRPO:
        return make_agent(algorithm, config if algorithm == "me-trpo" else
                          {k: v for k, v in config.items() if k not in ("n_envs", "n_steps")}, seed=0)

    asked: list[str] = []
    stopped = agent()
    stopped.interrupt_hook = lambda phase: asked.append(phase) or phase == "controller"
    with pytest.raises(agents.base.Interrupted, match="controller"):
        stopped.learn_offline(data, budget=256)
    assert asked[0] == "model_fit" and asked[-1] == "controller" and asked.count("controller") == 1, asked
    assert stopped.updates == 0  # stopped inside its first controller epoch

    quiet, heard = agent(), agent()
    heard.interrupt_hook = lambda phase: False
    quiet.learn_offline(data, budget=256)
    heard.learn_offline(data, budget=256)
    obs = data.obs[:10].astype(np.float32)
    np.testing.assert_allclose(heard.predict(obs)[0], quiet.predict(obs)[0], atol=1e-6)
