"""Soak: 3 real `rq` workers, 2 machines that each keep one state (the TANGO device server and the
caproto IOC), 40 mixed runs, and for ~2 minutes random worker pauses (SIGSTOP past the lease)
and kills (SIGKILL, then a fresh worker); that is CI's length (BEAMTUNE_SOAK_S=110), a local run
soaks 12 runs for 20 s unless told otherwise. Judged on the write log the *machine side* keeps, not on
the writers' own audit rows: no interleaved writers, every write inside the limits and the step,
nothing left queued or running, every learnable step stored once, and the audit log the machine's.

One window is known and accepted: a SIGKILL that lands between a backend write and the commit of
its audit row (the same transaction) leaves a machine-side write without an audit row. The audit
log is therefore checked to be the machine log with at most one such write per kill, at the end
of a run the kill ended; never the other way round (an audit row is written only after its write)."""

from __future__ import annotations

import itertools
import os
import random
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import func, select

from service.db.engine import make_engine, make_sessionmaker
from service.db.models import ACTIVE_STATUSES, AuditEvent, Run, TransitionRow
from tests.control_systems import EPICS_ENV, EpicsIOC, TangoServer, toml_file
from tests.service.conftest import _truncate
from tests.service.test_workers import Stack

pytestmark = pytest.mark.slow  # servers, workers or a whole shift: `make check` leaves it out

REF = 131072.0
LIMITS = [[REF - 2500, REF + 2500]] * 4
MAX_STEP = 500.0
# The chaos period and the work done in it: short by default (a quick local run), the full two minutes
# of 40 runs in CI (.ci/run sets BEAMTUNE_SOAK_S=110).
SOAK_S = float(os.environ.get("BEAMTUNE_SOAK_S", "20"))
SOAK_RUNS = min(40, max(12, round(40 * SOAK_S / 110)))


def _machine_log(path: Path) -> list[tuple[int, float]]:
    if not path.exists():
        return []
    return [(int(a), float(v)) for a, v in (line.split() for line in path.read_text().splitlines() if line)]


@pytest.fixture
def servers(tmp_path: Path) -> Iterator[tuple[TangoServer, EpicsIOC]]:
    tango = TangoServer(tmp_path / "tango_dir", write_log=str(tmp_path / "tango.log"))
    epics = EpicsIOC(tmp_path / "epics_dir", write_log=str(tmp_path / "epics.log"))
    for server in (tango, epics):
        Path(server.hw_options["state_file"]).parent.mkdir(parents=True, exist_ok=True)
    with tango.running(), epics.running():
        yield tango, epics


def test_soak_one_writer_per_machine_through_pauses_and_kills(
    pg_url: str, tmp_path: Path, servers: tuple[TangoServer, EpicsIOC]
) -> None:
    tango, epics = servers
    engine = make_engine(pg_url)
    _truncate(engine)
    limits = {"limits": LIMITS, "max_step": MAX_STEP}
    machines = toml_file(tmp_path / "machines.toml", [
        tango.machine_entry("soak-tango", **limits), epics.machine_entry("soak-epics", **limits),
    ])
    env = {"BEAMTUNE_MACHINES": str(machines), **EPICS_ENV, "EPICS_CA_SERVER_PORT": str(epics.port)}
    stack = Stack(pg_url, tmp_path, workers=3, env=env)
    rng = random.Random(7)
    kills = pauses = 0
    try:
        runs: list[int] = []
        for i in range(SOAK_RUNS):
            machine = ("soak-tango", "soak-epics")[i % 2]
            if rng.random() < 0.5:
                body = {"kind": "train", "machine": machine, "algorithm": "quadfit", "budget": rng.randint(40, 80),
                        "seed": i, "verify_episodes": 0, "params": {"step_delay_s": 0.05}}
            else:
                body = {"kind": "correct", "machine": machine, "algorithm": "cobyla", "budget": rng.randint(6, 12),
                        "seed": i}
            r = stack.post("/runs", json=body)
            assert r.status_code == 202, r.text
            runs.append(r.json()["id"])
        deadline = time.monotonic() + SOAK_S
        while time.monotonic() < deadline:
            time.sleep(rng.uniform(2.0, 5.0))
            alive = [w for w in stack.workers if w.poll() is None]
            if not alive:
                stack.workers.append(stack.start_worker())
                continue
            victim = rng.choice(alive)
            if rng.random() < 0.6:  # a pause past the heartbeat and the lease (3 s each here)
                os.kill(victim.pid, signal.SIGSTOP)
                time.sleep(rng.uniform(3.5, 6.0))
                os.kill(victim.pid, signal.SIGCONT)
                pauses += 1
            else:
                victim.kill()
                victim.wait()
                kills += 1
                stack.workers.append(stack.start_worker())
            if all(stack.run(run_id)["status"] not in ACTIVE_STATUSES for run_id in runs):
                break
        finals = {run_id: stack.wait(run_id, timeout=120) for run_id in runs}  # nothing stays queued or running
        assert all(run["status"] not in ACTIVE_STATUSES for run in finals.values())
        time.sleep(2.0)  # a woken, fenced-out job gets every chance to write
    finally:
        stack.close()

    sessions = make_sessionmaker(engine)
    with sessions() as s:
        for machine, log_file in (("soak-tango", tmp_path / "tango.log"), ("soak-epics", tmp_path / "epics.log")):
            rows = s.execute(select(AuditEvent.run_id, AuditEvent.old_raw, AuditEvent.new_raw)
                             .where(AuditEvent.machine == machine).order_by(AuditEvent.id)).all()
            machine_log = _machine_log(log_file)
            # the machine's own log, axis by axis: every axis write inside the limits and the step
            last = np.full(4, REF)
            for axis, value in machine_log:
                assert LIMITS[axis][0] <= value <= LIMITS[axis][1], (machine, axis, value)
                assert abs(value - last[axis]) <= MAX_STEP + 1.0, (machine, axis, value, last[axis])
                last[axis] = value
            # writes: the adapter sends axes 0..3 in order; a kill can cut one short (fewer axes). The
            # EPICS adapter re-sends a put that got no answer in time (a worker paused inside it): the
            # same value to the same axis twice in a row is that one put, not a write of its own.
            groups: list[list[float]] = []
            for previous, (axis, value) in zip([None, *machine_log], machine_log, strict=False):
                if (axis, value) == previous:
                    continue
                if axis == 0:
                    groups.append([])
                groups[-1].append(value)
            written = [tuple(g) for g in groups if len(g) == 4]
            partial = len(groups) - len(written)
            assert len(written) > 20, machine
            # the audit log is the machine's log, less at most one write cut by each kill
            audited = [tuple(np.rint(new)) for _, _, new in rows]
            cut = _missing_from(written, audited)
            assert len(cut) + partial <= kills, f"{machine}: {len(cut)} + {partial} unaudited writes, {kills} kills"
            # one writer at a time: once another run has written, an earlier one never writes again
            order = [run_id for run_id, _, _ in rows]
            blocks = [run_id for run_id, _ in itertools.groupby(order)]
            assert len(blocks) == len(set(blocks)), f"{machine}: interleaved writers {blocks}"
        # every learnable step stored exactly once
        duplicates = s.execute(
            select(TransitionRow.episode_id, TransitionRow.step, func.count())
            .where(TransitionRow.learnable.is_(True))
            .group_by(TransitionRow.episode_id, TransitionRow.step).having(func.count() > 1)
        ).all()
        assert duplicates == []
        statuses = s.scalars(select(Run.status).where(Run.id.in_(list(finals)))).all()
    print(f"soak: {pauses} pauses, {kills} kills, statuses {sorted((x, statuses.count(x)) for x in set(statuses))}")
    assert "succeeded" in statuses or "not_reached" in statuses  # work got done, not only failures


def _missing_from(written: list[tuple[float, ...]], audited: list[tuple[float, ...]]) -> list[int]:
    """Indices of machine-side writes that the audit log lacks, audit rows matched in order
    (every audit row must be one of the machine's writes, in the machine's order)."""
    missing, j = [], 0
    for i, write in enumerate(written):
        if j < len(audited) and np.allclose(write, audited[j], atol=0.5):
            j += 1
        else:
            missing.append(i)
    assert j == len(audited), f"audit rows {audited[j:j + 3]}... are not in the machine's write log"
    return missing
