"""The replay store on SQLite and PostgreSQL: recording, loading, import/export, audit, migrations."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session, sessionmaker

from agents.data import InvalidBufferError, UnsafePickleError
from machine_interface.config import get_machine_config, make_env
from service.db import migrate
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import AuditEvent, Episode, Policy, Run, TransitionRow
from service.store import (
    AuditListener,
    Recorder,
    RunCancelled,
    activate_policy,
    create_dataset,
    from_csv,
    from_npz,
    load_transitions,
    save_policy,
    to_csv,
    to_npz,
)

FERMI = Path(__file__).resolve().parents[2] / "data/fermi2020/naf2_double_q_training_buffer.pkl"



def _training_run(db_url: str) -> tuple[Engine, sessionmaker[Session], Run]:
    """The test database's engine and session factory, and a fresh training run to record into."""
    engine = make_engine(db_url)
    sessions = make_sessionmaker(engine)
    with sessions() as s:
        run = Run(kind="train", machine="fermi-sim", algorithm="test")
        s.add(run)
        s.commit()
    return engine, sessions, run

def test_behind_database_is_refused_with_one_line(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'x.db'}")
    with pytest.raises(migrate.DatabaseBehind) as err:
        migrate.check_current(engine)
    assert "beamtune db upgrade" in str(err.value) and "\n" not in str(err.value)
    migrate.upgrade(str(engine.url), "0001")
    with pytest.raises(migrate.DatabaseBehind, match="at revision 0001"):
        migrate.check_current(engine)
    migrate.upgrade(str(engine.url))
    migrate.check_current(engine)


def test_recorder_commits_every_step_and_loads_back(db_url: str) -> None:
    engine, sessions, run = _training_run(db_url)
    env = make_env(get_machine_config("fermi-sim"))
    env.machine.listeners.append(AuditListener(sessions, "fermi-sim", run.id, "tester"))
    seen: list[int] = []
    recorder = Recorder(env, sessions, run.id, "fermi-sim")
    obs_log, act_log, rew_log = [], [], []
    obs, _ = recorder.reset(seed=3)
    writes_before_steps = env.machine.writes
    rng = np.random.default_rng(0)
    for _ in range(12):
        action = rng.uniform(-1 / 12, 1 / 12, 4).astype(np.float32)
        # the previous transition is already committed when the next action is chosen
        with sessions() as s:
            seen.append(s.scalar(select(func.count()).select_from(TransitionRow)) or 0)
        next_obs, reward, terminated, truncated, _ = recorder.step(action)
        obs_log.append(obs)
        act_log.append(action)
        rew_log.append(reward)
        obs = next_obs
        if terminated or truncated:
            obs, _ = recorder.reset()
    assert seen == list(range(12))
    data = load_transitions(engine, run_ids=[run.id])
    assert len(data) == 12
    np.testing.assert_array_equal(data.obs, np.asarray(obs_log, dtype=np.float64))
    np.testing.assert_array_equal(data.actions, np.asarray(act_log, dtype=np.float64))
    np.testing.assert_array_equal(data.rewards, np.asarray(rew_log))
    with sessions() as s:
        assert s.scalar(select(func.count()).select_from(AuditEvent)) == env.machine.writes
        assert env.machine.writes >= writes_before_steps + 12
        assert (s.scalar(select(func.sum(Episode.length))) or 0) == 12
        # cancel is honoured before the next action reaches the machine
        s.get_one(Run, run.id).cancel_requested = True
        s.commit()
    writes = env.machine.writes
    with pytest.raises(RunCancelled):
        recorder.step(np.zeros(4, dtype=np.float32))
    assert env.machine.writes == writes
    recorder.release()


def test_import_export_round_trip_is_exact(db_url: str) -> None:
    engine = make_engine(db_url)
    sessions = make_sessionmaker(engine)
    content = FERMI.read_bytes()
    dataset = create_dataset(engine, sessions, "fermi2020", content, FERMI.name, machine="fermi-sim")
    assert dataset.n_transitions == 938
    loaded = load_transitions(engine, dataset_ids=[dataset.id])
    with open(FERMI, "rb") as f:
        original = pickle.load(f)  # trusted shared file, to compare against
    np.testing.assert_array_equal(loaded.obs, original["obs1"])
    np.testing.assert_array_equal(loaded.actions, original["acts"])
    np.testing.assert_array_equal(loaded.rewards, original["rews"])
    np.testing.assert_array_equal(loaded.next_obs, original["obs2"])
    np.testing.assert_array_equal(loaded.terminated, original["done"] > 0.5)
    for again in (from_npz(to_npz(loaded)), from_csv(to_csv(loaded).encode())):
        for name in ("obs", "actions", "rewards", "next_obs", "terminated", "truncated"):
            np.testing.assert_array_equal(getattr(again, name), getattr(loaded, name))
    # an export re-imported is the same dataset again
    second = create_dataset(engine, sessions, "again", to_csv(loaded).encode(), "again.csv")
    np.testing.assert_array_equal(load_transitions(engine, dataset_ids=[second.id]).obs, loaded.obs)


class _Evil:
    def __reduce__(self):  # type: ignore[no-untyped-def]
        return (os.system, (f"touch {self.marker}",))

    marker = ""


def test_malicious_pickle_is_rejected_and_not_run(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    _Evil.marker = str(marker)
    payload = pickle.dumps({"obs1": _Evil()})
    engine = make_engine(f"sqlite:///{tmp_path / 'db.sqlite'}")
    migrate.upgrade(str(engine.url))
    with pytest.raises(UnsafePickleError):
        create_dataset(engine, make_sessionmaker(engine), "evil", payload, "evil.pkl")
    assert not marker.exists()
    with pytest.raises(InvalidBufferError):
        create_dataset(engine, make_sessionmaker(engine), "bad", b"obs_0\n1\n", "bad.csv")


def test_one_active_policy_per_machine(db_url: str) -> None:
    sessions = make_sessionmaker(make_engine(db_url))
    with sessions() as s:
        a = save_policy(s, machine="m", algorithm="x", weights=b"a", run_id=None, kind="final", steps=1)
        b = save_policy(s, machine="m", algorithm="x", weights=b"b", run_id=None, kind="final", steps=1)
        activate_policy(s, a)
        activate_policy(s, b)
        s.commit()
        assert s.scalars(select(Policy.id).where(Policy.active.is_(True))).all() == [b.id]
        a.active = True
        with pytest.raises(Exception, match=r"(?i)unique"):
            s.commit()


def test_recorder_with_deferred_flush_still_commits_each_step(pg_clean: str) -> None:
    engine = make_engine(pg_clean)
    sessions = make_sessionmaker(engine)
    with sessions() as s:
        run = Run(kind="train", machine="fermi-sim", algorithm="test")
        s.add(run)
        s.commit()
    env = make_env(get_machine_config("fermi-sim"))
    recorder = Recorder(env, sessions, run.id, "fermi-sim", durable=False)
    assert recorder.connection.exec_driver_sql("SHOW synchronous_commit").scalar() == "off"
    recorder.reset(seed=0)
    for i in range(3):
        recorder.step(np.zeros(4, dtype=np.float32))
        with sessions() as s:  # visible to another connection at once
            assert s.scalar(select(func.count()).where(TransitionRow.run_id == run.id)) == i + 1
    recorder.release()


def test_paused_steps_are_stored_but_not_learned_from(db_url: str) -> None:
    engine, sessions, run = _training_run(db_url)
    config = get_machine_config("fermi-sim")
    config = config.model_copy(update={"safety": config.safety.model_copy(update={"beam_poll_s": 0.0})})
    env = make_env(config)
    recorder = Recorder(env, sessions, run.id, "fermi-sim")
    recorder.reset(seed=1)
    recorder.step(np.zeros(4, dtype=np.float32))
    env.machine.inner.inject_beam_loss(2)  # the simulator's beam goes off; the safety layer pauses the step
    _, _, _, _, info = recorder.step(np.zeros(4, dtype=np.float32))
    assert info["paused"] and not info["learnable"]
    recorder.step(np.zeros(4, dtype=np.float32))
    recorder.release()
    assert len(load_transitions(engine, run_ids=[run.id])) == 3
    assert len(load_transitions(engine, run_ids=[run.id], learnable_only=True)) == 2


def test_recorder_stores_the_commanded_settings_beside_stale_read_backs(db_url: str) -> None:
    """With stale read-backs the stored obs are not where the machine was; the stored commands are, and
    they come back with the transitions (and through .npz and CSV) for agents that track commands."""
    engine, sessions, run = _training_run(db_url)
    config = get_machine_config("fermi-sim")
    env = make_env(config.model_copy(update={"sim": config.sim.model_copy(update={"lag": 0.5})}))
    recorder = Recorder(env, sessions, run.id, "fermi-sim")
    _, info = recorder.reset(seed=4)
    commands, raws = [info["commanded_state"]], []
    rng = np.random.default_rng(1)
    for _ in range(30):
        _, _, terminated, truncated, info = recorder.step(rng.uniform(-1 / 12, 1 / 12, 4).astype(np.float32))
        commands.append(info["commanded_state"])
        raws.append(info["commanded_raw"])
        if terminated or truncated:
            _, info = recorder.reset()
            commands.append(info["commanded_state"])
    recorder.release()
    data = load_transitions(engine, run_ids=[run.id])
    assert data.command is not None and data.next_command is not None and len(data) == 30
    assert not np.allclose(data.obs, data.command)  # some read-backs were stale
    going_on = ~(data.terminated | data.truncated)[:-1]  # within an episode each step starts where the last ended
    np.testing.assert_array_equal(data.next_command[:-1][going_on], data.command[1:][going_on])
    k = 0  # index into what the env reported: reset, step, step, ..., reset, step, ...
    for i in range(30):
        np.testing.assert_allclose(data.command[i], commands[k])
        np.testing.assert_allclose(data.next_command[i], commands[k + 1])
        k += 2 if data.terminated[i] or data.truncated[i] else 1  # the reset's command starts the next episode
    with sessions() as s:
        stored = s.scalars(select(TransitionRow.commanded_raw).where(TransitionRow.run_id == run.id)
                           .order_by(TransitionRow.id)).all()
    np.testing.assert_array_equal([np.frombuffer(r) for r in stored], raws)
    for again in (from_npz(to_npz(data)), from_csv(to_csv(data).encode())):
        np.testing.assert_array_equal(again.command, data.command)
        np.testing.assert_array_equal(again.next_command, data.next_command)
    # an import with commands keeps them; a machine's store mixing rows with and without them fills the
    # missing ones with their read-backs
    dataset = create_dataset(engine, sessions, "with-commands", to_npz(data), "cmd.npz", machine="fermi-sim")
    imported = load_transitions(engine, dataset_ids=[dataset.id])
    np.testing.assert_array_equal(imported.command, data.command)
    plain = create_dataset(engine, sessions, "fermi", FERMI.read_bytes(), FERMI.name, machine="fermi-sim")
    assert load_transitions(engine, dataset_ids=[plain.id]).command is None
    mixed = load_transitions(engine, machine="fermi-sim")
    assert mixed.command is not None and len(mixed) == 30 + 30 + 938
    np.testing.assert_array_equal(mixed.command[-938:], mixed.obs[-938:])
    np.testing.assert_array_equal(mixed.command[:30], data.command)
