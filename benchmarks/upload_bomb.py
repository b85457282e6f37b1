"""What a hostile dataset upload costs the API: peak memory growth, answer time and answer size (the targets:
< 100 MB more memory, < 2 s, a body < 4 KB).

    python -m benchmarks.upload_bomb --json benchmarks/results/upload_bomb.json

Two uploads to `POST /api/v1/datasets` of a `beamtune serve` this script starts on a scratch SQLite
database with an operator key: an .npz of valid `<key>.npy` members plus a raw member named `obs`
(600 MiB of zeros deflated to ~0.6 MB: numpy's loader took it for the key `obs`, a size check read
`obs.npy`), and a FERMI pickle whose `obs1` is 5 MB of bytes (its refusal repeated the value). The server's
resident memory (its process tree) is sampled every 10 ms with psutil while each request is under way.
The machine is shared: the CPU model, load average and commit are recorded with the figures.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import pickle
import platform
import subprocess
import sys
import tempfile
import threading
import time
import zipfile
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psutil

from benchmarks.machine_facts import cpu_model, free_port, git_commit

ROOT = Path(__file__).resolve().parents[1]
TARGETS = {"rss_growth_mb": 100.0, "answer_s": 2.0, "body_bytes": 4096}
NPZ_KEYS = ("obs", "actions", "rewards", "next_obs", "terminated", "truncated")


def npz_with_raw_member(raw_bytes: int, name: str = "obs") -> bytes:
    """A valid one-transition .npz plus a raw member `name` of `raw_bytes` zeros, deflated as it is written."""
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as archive:
        for key in NPZ_KEYS:
            shape = (1, 4) if key in ("obs", "actions", "next_obs") else (1,)
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.zeros(shape))
            archive.writestr(f"{key}.npy", buffer.getvalue())
        with archive.open(name, "w", force_zip64=True) as member:
            chunk, left = bytes(1 << 20), raw_bytes
            while left:
                member.write(chunk[:min(left, len(chunk))])
                left -= min(left, len(chunk))
    return out.getvalue()


def pickle_with_big_value(value_bytes: int) -> bytes:
    """A FERMI pickle whose `obs1` is `value_bytes` of zero bytes instead of numbers."""
    return pickle.dumps({"obs1": bytes(value_bytes), "acts": np.zeros((1, 4)), "rews": np.zeros(1),
                         "obs2": np.zeros((1, 4)), "done": np.zeros(1)})


def _tree_rss(proc: psutil.Process) -> int:
    total = 0
    for p in [proc, *proc.children(recursive=True)]:
        with contextlib.suppress(psutil.Error):  # a child that has just exited
            total += p.memory_info().rss
    return total


def _post(base: str, key: str, filename: str, content: bytes, server: psutil.Process) -> dict[str, Any]:
    """One upload, the server's RSS sampled while it is under way."""
    before = _tree_rss(server)
    peak, done = before, threading.Event()

    def sample() -> None:
        nonlocal peak
        while not done.is_set():
            peak = max(peak, _tree_rss(server))
            time.sleep(0.01)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    t0 = time.perf_counter()
    try:
        r = httpx.post(f"{base}/api/v1/datasets", files={"file": (filename, content)}, headers={"X-API-Key": key},
                       timeout=300)
    finally:
        answer_s = time.perf_counter() - t0
        done.set()
        sampler.join()
    return {"file": filename, "file_bytes": len(content), "status": r.status_code, "answer_s": round(answer_s, 3),
            "body_bytes": len(r.content), "body_head": r.text[:300], "rss_before_mb": round(before / 1e6, 1),
            "rss_growth_mb": round((peak - before) / 1e6, 1)}


def run(raw_mib: int = 600, pickle_mb: int = 5) -> dict[str, Any]:
    from service import auth
    from service.db import migrate
    from service.db.engine import make_engine, make_sessionmaker

    load_before = list(os.getloadavg())
    bomb = npz_with_raw_member(raw_mib << 20)
    big_pickle = pickle_with_big_value(pickle_mb * 1_000_000)
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{Path(tmp) / 'bomb.db'}"
        migrate.upgrade(url)
        engine = make_engine(url)
        with make_sessionmaker(engine)() as session:
            _, key = auth.create_key(session, "bench", "operator")
        engine.dispose()
        port = free_port()
        base = f"http://127.0.0.1:{port}"
        env = {k: v for k, v in os.environ.items() if not k.startswith("BEAMTUNE_")}
        env.update(PYTHONPATH=str(ROOT), BEAMTUNE_DATABASE_URL=url, OMP_NUM_THREADS="1")
        proc = subprocess.Popen([sys.executable, "-m", "beamtune_cli", "serve", "--port", str(port)], env=env,
                                cwd=tmp, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            for _ in range(600):
                try:
                    if httpx.get(f"{base}/health", timeout=1).status_code == 200:
                        break
                except httpx.HTTPError:
                    time.sleep(0.1)
            server = psutil.Process(proc.pid)
            results = [_post(base, key, "bomb.npz", bomb, server), _post(base, key, "big.pkl", big_pickle, server)]
        finally:
            proc.terminate()
            proc.wait(10)
    for result in results:
        result["met"] = all(result[name] < limit for name, limit in TARGETS.items())
    return {
        "command": f"python -m benchmarks.upload_bomb --raw-mib {raw_mib} --pickle-mb {pickle_mb}",
        "commit": git_commit(), "cpu_model": cpu_model(), "cpu_count": os.cpu_count(),
        "python": platform.python_version(), "load_avg_before": load_before, "load_avg_after": list(os.getloadavg()),
        "targets": TARGETS, "npz_raw_member_mib": raw_mib, "pickle_value_mb": pickle_mb, "results": results,
        "met": all(result["met"] for result in results),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--raw-mib", type=int, default=600, help="zeros in the .npz's raw `obs` member")
    parser.add_argument("--pickle-mb", type=int, default=5, help="bytes of the pickle's non-numeric value")
    parser.add_argument("--json", type=Path, default=None, help="write the report here")
    args = parser.parse_args()
    report = run(args.raw_mib, args.pickle_mb)
    for r in report["results"]:
        print(f"{r['file']:10s} {r['file_bytes']:>10,} B -> {r['status']} in {r['answer_s']:.3f} s, body "
              f"{r['body_bytes']:,} B, server RSS +{r['rss_growth_mb']} MB{'' if r['met'] else '  OVER TARGET'}")
    print(f"load average before {report['load_avg_before']}, after {report['load_avg_after']}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
