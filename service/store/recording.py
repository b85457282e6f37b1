"""Recording: one committed row per real step of a run, and the audit listener.

Every real transition is committed before the next action goes to the machine, so a
worker that dies loses at most the step in flight. A row keeps the read-backs the agent
saw *and* the settings the env had commanded (before and after the action, and the raw
set-point): with stale read-backs only the commands say where the machine was.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray
from sqlalchemy import Engine, func, insert, select, update
from sqlalchemy.orm import Session, sessionmaker

from machine_interface.env import MachineEnv, Obs
from machine_interface.safety import SafeMachine, Window
from service.db.models import AuditEvent, Episode, Run, TransitionRow, utcnow
from service.store.codec import pack


class RunCancelled(Exception):
    """Raised inside a job when its run was asked to stop; the job ends the run as cancelled."""


class Recorder(gym.Wrapper[Obs, Obs, Obs, Obs]):
    """A gymnasium wrapper that writes one row per real step of a `MachineEnv` and commits it before
    the step returns; before each action it checks the run's cancel flag.

    Everything that drives a run steps through it: agents' `learn`, the verification, and the
    corrections (agents.optimizers steps the env it is given and reads attributes off `unwrapped`).
    Writes that are no step (a ramp to an episode's start, a restore on abort, the dial-in) are
    audited by the fencing guard, not recorded as transitions.
    """

    def __init__(
        self,
        env: MachineEnv,
        sessions: sessionmaker[Session],
        run_id: int,
        machine: str,
        on_step: Callable[[dict[str, Any]], None] | None = None,
        durable: bool = True,
    ) -> None:
        super().__init__(env)
        self.sessions, self.run_id, self.machine_name = sessions, run_id, machine
        self.on_step = on_step
        # After a recorded step: True when the run paused there for a pre-empting run (service.runs.preemption).
        # The step returns truncated: its episode ends, and the next starts from wherever the machine is.
        self.after_step: Callable[[], bool] | None = None
        engine: Engine = sessions.kw["bind"]
        # One connection for the recorder's life: a step costs its statements and one commit, no pool round trips.
        self.connection = engine.connect()
        if not durable and engine.dialect.name == "postgresql":
            # Commits stay atomic and visible before the next action; only the disk flush is deferred
            # (a PostgreSQL *server* crash may lose the last ~0.6 s; a worker crash loses nothing).
            self.connection.exec_driver_sql("SET synchronous_commit TO off")
            self.connection.commit()
        with sessions() as session:
            self.episode_index = session.scalar(select(func.count()).where(Episode.run_id == run_id)) or 0
            self.steps = session.scalar(select(func.count()).where(TransitionRow.run_id == run_id)) or 0
        self.episode_id: int | None = None
        self.episode_steps = 0
        self.last_obs: NDArray[np.float32] | None = None
        self.last_command: list[float] | None = None  # normalised setting commanded before the next action

    @property
    def base(self) -> MachineEnv:
        base = self.env.unwrapped
        assert isinstance(base, MachineEnv)
        return base

    @property
    def machine(self) -> SafeMachine:
        """The safety layer of the recorded machine (runs, aborts and reports go to it)."""
        return self.base.machine

    @property
    def window(self) -> Window:
        return self.base.window

    def cancel_requested(self) -> bool:
        flag = self.connection.scalar(select(Run.cancel_requested).where(Run.id == self.run_id))
        self.connection.commit()
        return bool(flag)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        if self.cancel_requested():
            raise RunCancelled()
        obs, info = self.env.reset(seed=seed, options=options)
        self.episode_id = self.connection.scalar(
            insert(Episode).values(
                run_id=self.run_id, index=self.episode_index, initial_intensity=float(info["intensity"]),
                final_intensity=float(info["intensity"]), success=bool(info["success"]), started_at=utcnow(),
            ).returning(Episode.id)
        )
        self.connection.commit()
        self.episode_index += 1
        self.episode_steps = 0
        self.last_obs = np.asarray(obs)
        self.last_command = info.get("commanded_state")
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self.cancel_requested():
            raise RunCancelled()
        if self.last_obs is None:
            raise RuntimeError("step() before reset()")
        obs, reward, terminated, truncated, info = self.env.step(action)
        now = utcnow()
        command, next_command = self.last_command, info.get("commanded_state")
        row = {
            "run_id": self.run_id, "episode_id": self.episode_id, "machine": self.machine_name,
            "step": self.episode_steps,
            "obs": pack(self.last_obs), "action": pack(np.asarray(action).reshape(-1)), "reward": float(reward),
            "next_obs": pack(obs), "terminated": bool(terminated), "truncated": bool(truncated),
            "raw_actuators": pack(info["raw_actuators"]), "intensity": float(info["intensity"]),
            "shots": pack(info.get("shots") or []), "source": "real", "time": now,
            "learnable": bool(info.get("learnable", True)),
            "command": pack(command) if command is not None and next_command is not None else None,
            "next_command": pack(next_command) if command is not None and next_command is not None else None,
            "commanded_raw": pack(info["commanded_raw"]) if "commanded_raw" in info else None,
        }
        self.episode_steps += 1
        self.connection.execute(insert(TransitionRow), [row])
        self.connection.execute(
            update(Episode).where(Episode.id == self.episode_id).values(
                length=self.episode_steps, final_intensity=float(info["intensity"]), success=bool(info["success"]),
                ended_at=now if (terminated or truncated) else None,
            )
        )
        self.connection.commit()
        self.steps += 1
        self.last_obs = np.asarray(obs)
        self.last_command = next_command
        if self.on_step is not None:
            self.on_step(info)
        if not (terminated or truncated) and self.after_step is not None:
            try:
                cut = self.after_step()
            except RunCancelled:  # cancelled while handed over: the episode ends at this step all the same
                self._cut_episode()
                raise
            if cut:
                truncated, info = True, {**info, "preempted": True}
                self._cut_episode()
        return obs, reward, terminated, truncated, info

    def _cut_episode(self) -> None:
        """The episode ends at the step just recorded (a pre-emption): truncated, with its end time."""
        self.connection.execute(update(TransitionRow).where(
            TransitionRow.episode_id == self.episode_id, TransitionRow.step == self.episode_steps - 1,
        ).values(truncated=True))
        self.connection.execute(update(Episode).where(Episode.id == self.episode_id).values(ended_at=utcnow()))
        self.connection.commit()

    def release(self) -> None:
        """Close the recorder's connection (the env stays open: the caller closes its machine)."""
        self.connection.close()


class AuditListener:
    """A `SafeMachine` write listener: one committed audit row per actuator write."""

    def __init__(
        self, sessions: sessionmaker[Session], machine: str, run_id: int | None, api_key_name: str | None
    ) -> None:
        self.sessions, self.machine, self.run_id, self.api_key_name = sessions, machine, run_id, api_key_name

    def __call__(self, old: NDArray[np.float64], new: NDArray[np.float64]) -> None:
        with self.sessions() as session:
            session.add(AuditEvent(
                machine=self.machine, run_id=self.run_id, api_key_name=self.api_key_name,
                old_raw=[float(v) for v in old], new_raw=[float(v) for v in new],
            ))
            session.commit()
