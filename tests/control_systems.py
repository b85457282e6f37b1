"""Real control-system servers for the adapter tests: a TANGO device server and a caproto IOC.

Both run the simulated FERMI hardware (machine_interface.hardware_sim) in a subprocess on
loopback, on a free port, with their set-points persisted in a state file so a killed and
restarted server comes back where the piezos were.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]

# What both adapters' machines-file entries share: the FERMI window, and test-speed timings.
WINDOW_ENTRY: dict[str, Any] = {
    "settle_s": 0.0,
    "reference": [131072.0] * 4,
    "half_range": 3000.0,
    "max_step": 500.0,
    "limits": [[0, 262144]] * 4,
}
TIMINGS_ENTRY: dict[str, Any] = {"beam_poll_s": 0.05, "readback_wait_s": 0.01, "timeout_s": 1.0}


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class SimServer:
    """A simulated-FERMI server subprocess that can be killed and restarted on the same port."""

    module = ""

    def __init__(self, tmp: Path, **hw_options: Any) -> None:
        self.port = free_port()
        self.state_file = tmp / f"{self.module.rsplit('.', 1)[-1]}_{self.port}.json"
        self.hw_options = {"state_file": str(self.state_file), **hw_options}
        self.proc: subprocess.Popen[str] | None = None

    def env(self) -> dict[str, str]:
        return {**os.environ, "PYTHONPATH": str(REPO), "BEAMTUNE_HW_SIM": json.dumps(self.hw_options)}

    def args(self) -> list[str]:
        return [sys.executable, "-m", self.module]

    def ready_line(self, line: str) -> bool:
        raise NotImplementedError

    def start(self, timeout: float = 30.0) -> None:
        self.proc = subprocess.Popen(
            self.args(), env=self.env(), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
        )
        deadline = time.monotonic() + timeout
        assert self.proc.stdout is not None
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if self.ready_line(line):
                return
            if not line and self.proc.poll() is not None:
                raise RuntimeError(f"{self.module} exited with {self.proc.returncode}")
        raise RuntimeError(f"{self.module} not ready within {timeout} s")

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        self.proc = None

    @contextlib.contextmanager
    def running(self) -> Iterator[Any]:
        """Started for the block, killed after it (a module fixture's whole life)."""
        self.start()
        try:
            yield self
        finally:
            self.kill()

    def setpoints(self) -> list[float]:
        """What the hardware holds (the persisted set-points), independent of any client."""
        return list(json.loads(self.state_file.read_text())["setpoints"])

    def axis_writes(self) -> int:
        """Axis writes the server process received since it started (counted by the hardware)."""
        return int(json.loads(self.state_file.read_text())["writes"])


class TangoServer(SimServer):
    module = "machine_interface.tango_sim_server"

    def args(self) -> list[str]:
        return [*super().args(), str(self.port)]

    def ready_line(self, line: str) -> bool:
        return line.startswith("tango://")

    def device(self, name: str) -> str:
        return f"tango://127.0.0.1:{self.port}/sim/fermi/{name}#dbase=no"

    def proxy(self, name: str) -> Any:
        import tango

        return tango.DeviceProxy(self.device(name))

    def machine_entry(self, name: str = "fermi-tango", **extra: Any) -> dict[str, Any]:
        """A machines-file entry with exactly the keys of the issue (plus test-speed timings)."""
        entry: dict[str, Any] = {
            "name": name,
            "backend": "tango",
            **WINDOW_ENTRY,
            "actuators": [
                {"device": self.device(mirror), "attribute": axis}
                for mirror in ("tt1", "tt2")
                for axis in ("tip", "tilt")
            ],
            "objective": {"device": self.device("i0"), "command": "GetShots", "shots": 25},
            "beam": {"device": self.device("charge"), "attribute": "charge", "threshold": 100.0,
                     "wait_after_return_s": 0.2},
            **TIMINGS_ENTRY,
            "reconnect_wait_s": 1.0,  # cppTango refuses reconnects less than 1 s apart
        }
        entry.update(extra)
        return entry


EPICS_ENV = {
    "EPICS_CA_ADDR_LIST": "127.0.0.1",
    "EPICS_CA_AUTO_ADDR_LIST": "NO",
    "EPICS_CAS_INTF_ADDR_LIST": "127.0.0.1",
    "EPICS_CAS_AUTO_BEACON_ADDR_LIST": "NO",
    "EPICS_CAS_BEACON_ADDR_LIST": "127.0.0.1",
    # caproto backs a lost PV's searches off to 5 s; tests restart IOCs and should not wait that long.
    "CAPROTO_CLIENT_MAX_RETRY_SEARCHES_INTERVAL_SEC": "0.25",
}


class EpicsIOC(SimServer):
    module = "machine_interface.epics_sim_ioc"

    def __init__(self, tmp: Path, **hw_options: Any) -> None:
        super().__init__(tmp, **hw_options)
        self.port = free_port(socket.SOCK_DGRAM)

    def ca_env(self) -> dict[str, str]:
        return {**EPICS_ENV, "EPICS_CA_SERVER_PORT": str(self.port)}

    def env(self) -> dict[str, str]:
        return {**super().env(), **self.ca_env()}

    @contextlib.contextmanager
    def running(self) -> Iterator[Any]:
        """Also points this process's Channel Access client at the IOC (loopback only), and back."""
        saved = {key: os.environ.get(key) for key in self.ca_env()}
        os.environ.update(self.ca_env())
        try:
            with super().running():
                yield self
        finally:
            for key, value in saved.items():
                if value is None:
                    os.environ.pop(key, None)
                else:
                    os.environ[key] = value

    def ready_line(self, line: str) -> bool:
        return line.strip() == "ready"

    def machine_entry(self, name: str = "fermi-epics", **extra: Any) -> dict[str, Any]:
        entry: dict[str, Any] = {
            "name": name,
            "backend": "epics",
            **WINDOW_ENTRY,
            "actuators": [
                {"setpoint": f"FERMI:{m}:{a}:SP", "readback": f"FERMI:{m}:{a}:RB"}
                for m in ("TT1", "TT2") for a in ("TIP", "TILT")
            ],
            "objective": {"pv": "FERMI:I0:SHOTS"},
            "beam": {"pv": "FERMI:CHARGE", "threshold": 100.0, "wait_after_return_s": 0.2},
            **TIMINGS_ENTRY,
            "reconnect_wait_s": 0.5,
        }
        entry.update(extra)
        return entry


def toml_file(path: Path, entries: list[dict[str, Any]]) -> Path:
    """Write a machines file (a tiny TOML writer for the shapes above)."""

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list | tuple):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    lines: list[str] = []
    for entry in entries:
        lines.append("[[machines]]")
        def is_table(v: Any) -> bool:
            return isinstance(v, dict) or (isinstance(v, list) and bool(v) and isinstance(v[0], dict))

        tables = {k: v for k, v in entry.items() if is_table(v)}
        for key, v in entry.items():
            if key not in tables:
                lines.append(f"{key} = {value(v)}")
        for key, v in tables.items():
            for item in v if isinstance(v, list) else [v]:
                lines.append(f"[[machines.{key}]]" if isinstance(v, list) else f"[machines.{key}]")
                lines.extend(f"{k} = {value(x)}" for k, x in item.items())
    path.write_text("\n".join(lines) + "\n")
    return path


# No service database (a beamtune.db in the checkout would be one): `correct --local` then has no one-writer lock.
NO_DATABASE = {"BEAMTUNE_DATABASE_URL": "sqlite:////nonexistent/beamtune.db"}


def beamtune_cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """The `beamtune` CLI in a subprocess of this checkout, as an operator would run it (`env` added)."""
    return subprocess.run(
        [sys.executable, "-c", "from beamtune_cli import main; main()", *args], cwd=REPO, capture_output=True,
        text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(REPO), **(env or {})},
    )
