"""How long a CLI command takes from the shell, as an operator waits for it (the targets: <= 0.5 s for
`--help` and the client commands, <= 2 s for `beamtune plot`; benchmarks/decisions/034-cli-startup.md).

    python -m benchmarks.cli_startup --json benchmarks/results/cli_startup.json

Each command runs in a fresh process (`python -m beamtune_cli ...`, what the console script does),
`--repeat` times against a `beamtune serve` this script starts on a scratch SQLite database; the
figure is the median wall time. `plot` is timed twice: the first request (the server draws its first
figure: matplotlib's import is paid there) and warm. The machine is shared: the load average is
recorded with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]
TARGETS = {"help_s": 0.5, "client_s": 0.5, "plot_s": 2.0}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _timed(args: list[str], env: dict[str, str]) -> float:
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "beamtune_cli", *args], env=env, capture_output=True, text=True,
                         timeout=120)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise RuntimeError(f"beamtune {' '.join(args)} exited {out.returncode}: {out.stderr[-500:]}")
    return wall


def _torch_free(env: dict[str, str]) -> bool:
    """Does `import beamtune_cli` leave torch (and numpy) out? The reason the client commands are quick."""
    code = "import sys, beamtune_cli; sys.exit(int('torch' in sys.modules or 'numpy' in sys.modules))"
    return subprocess.run([sys.executable, "-c", code], env=env).returncode == 0


def run(repeat: int = 7) -> dict[str, Any]:
    from service import auth
    from service.db import migrate
    from service.db.engine import make_engine, make_sessionmaker

    load_before = list(os.getloadavg())
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{Path(tmp) / 'cli.db'}"
        migrate.upgrade(url)
        engine = make_engine(url)
        with make_sessionmaker(engine)() as session:
            _, key = auth.create_key(session, "bench", "operator")
        engine.dispose()
        port = _free_port()
        base = f"http://127.0.0.1:{port}"
        env = {k: v for k, v in os.environ.items() if not k.startswith("BEAMTUNE_")}
        env.update(PYTHONPATH=str(ROOT), BEAMTUNE_DATABASE_URL=url, BEAMTUNE_URL=base, BEAMTUNE_API_KEY=key,
                   OMP_NUM_THREADS="1")
        server = subprocess.Popen([sys.executable, "-m", "beamtune_cli", "serve", "--port", str(port)], env=env,
                                  cwd=tmp, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            for _ in range(300):
                try:
                    if httpx.get(f"{base}/health", timeout=1).status_code == 200:
                        break
                except httpx.HTTPError:
                    time.sleep(0.1)
            headers = {"X-API-Key": key}
            answer = httpx.post(f"{base}/api/v1/machines/fermi-sim/correct", params={"wait": 60, "queue": "true"},
                                json={"optimizer": "cobyla", "max_steps": 10, "seed": 1}, headers=headers,
                                timeout=90).json()
            run_id = str(answer["run"]["id"])
            png = str(Path(tmp) / "run.png")
            plot_first = _timed(["plot", run_id, "--out", png], env)
            commands = {
                "--help": ["--help"], "runs --help": ["runs", "--help"], "correct --help": ["correct", "--help"],
                "train --help": ["train", "--help"], "runs": ["runs"], "runs ID": ["runs", run_id],
                "runs ID --json": ["runs", run_id, "--json"], "policies": ["policies"],
                "correct NAME --queue (no wait)": ["correct", "fermi-sim", "--queue", "--max-steps", "5"],
                "plot ID (warm server)": ["plot", run_id, "--out", png],
            }
            walls: dict[str, list[float]] = {name: [] for name in commands}
            for _ in range(repeat):  # interleaved, so that a burst of load does not hit one command only
                for name, args in commands.items():
                    walls[name].append(_timed(args, env))
        finally:
            server.terminate()
            server.wait(10)
        torch_free = _torch_free(env)
    results = {name: {"median_s": statistics.median(w), "min_s": min(w), "max_s": max(w)} for name, w in walls.items()}
    results["plot ID (first figure of the server)"] = {"median_s": plot_first, "min_s": plot_first,
                                                       "max_s": plot_first}

    def target(name: str) -> float:
        return TARGETS["plot_s"] if name.startswith("plot") else TARGETS["help_s"]

    return {
        "command": f"python -m benchmarks.cli_startup --repeat {repeat}",
        "python": platform.python_version(), "cpu_count": os.cpu_count(),
        "load_avg_before": load_before, "load_avg_after": list(os.getloadavg()),
        "repeat": repeat, "targets": TARGETS, "import_service_cli_without_torch_or_numpy": torch_free,
        "results": results,
        "met": {name: r["median_s"] <= target(name) for name, r in results.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--json", type=Path, default=None, help="write the report here")
    args = parser.parse_args()
    report = run(args.repeat)
    for name, r in report["results"].items():
        print(f"{name:40s} median {r['median_s']:.3f} s (min {r['min_s']:.3f}, max {r['max_s']:.3f})"
              f"{'' if report['met'][name] else '  OVER TARGET'}")
    print(f"load average before {report['load_avg_before']}, after {report['load_avg_after']}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
