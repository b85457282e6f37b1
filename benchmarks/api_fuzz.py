"""Schemathesis over the whole API for a set time, with an operator key: every 5xx and every answer
that breaks the documented schema, counted (the target: 0 x 5xx, dataset uploads included).

    python -m benchmarks.api_fuzz --minutes 5 --json benchmarks/results/api_fuzz.json

Each round is one run of tests/ux/test_fuzz.py (a `beamtune serve` of its own on a scratch SQLite
database, every operation of the served OpenAPI schema, `--examples` generated cases each) with the
next Hypothesis seed; rounds start until the time is up. The multipart dataset upload is one of the
operations, so random CSV, .npz and pickle bodies are part of every round. The machine is shared: the
CPU model, load average and commit are recorded with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

from benchmarks.machine_facts import cpu_model, git_commit

ROOT = Path(__file__).resolve().parents[1]


def _round(seed: int, examples: int, role: str, out: Path) -> dict[str, Any]:
    """One pass over every operation; what failed, by check."""
    report = out / f"round-{seed}.xml"
    env = {**os.environ, "BEAMTUNE_FUZZ_EXAMPLES": str(examples), "BEAMTUNE_FUZZ_ROLE": role,
           "BEAMTUNE_FUZZ_RANDOM": "1"}
    started = time.monotonic()
    subprocess.run([sys.executable, "-m", "pytest", "tests/ux/test_fuzz.py", "-q", "-p", "no:cacheprovider",
                    f"--hypothesis-seed={seed}", f"--junitxml={report}"], cwd=ROOT, env=env,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=1800)
    cases, failures = 0, []
    for case in ET.parse(report).getroot().iter("testcase"):
        cases += 1
        for problem in [*case.findall("failure"), *case.findall("error")]:
            text = (problem.get("message") or "") + "\n" + (problem.text or "")
            failures.append({"operation": case.get("name", ""), "server_error": "Server error" in text
                             or " 500 " in text or "5xx" in text,
                             "message": (problem.get("message") or "").splitlines()[0][:300]})
    return {"seed": seed, "operations": cases, "failures": failures, "seconds": round(time.monotonic() - started, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=5.0)
    parser.add_argument("--examples", type=int, default=25, help="generated cases per operation and round")
    parser.add_argument("--role", default="operator", choices=["viewer", "operator", "admin"])
    parser.add_argument("--seed", type=int, default=0, help="the first round's Hypothesis seed")
    parser.add_argument("--json", type=Path, help="write the result here")
    args = parser.parse_args()
    load_before = os.getloadavg()[0]
    deadline = time.monotonic() + 60 * args.minutes
    rounds: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        while time.monotonic() < deadline:
            rounds.append(_round(args.seed + len(rounds), args.examples, args.role, Path(tmp)))
            print(f"round {len(rounds)}: {rounds[-1]['operations']} operations, "
                  f"{len(rounds[-1]['failures'])} failed, {rounds[-1]['seconds']} s", flush=True)
    failures = [f for r in rounds for f in r["failures"]]
    result = {
        "command": " ".join(["python -m benchmarks.api_fuzz", *sys.argv[1:]]),
        "commit": git_commit(), "cpu": cpu_model(), "load_before": load_before, "load_after": os.getloadavg()[0],
        "minutes": args.minutes, "role": args.role, "examples_per_operation": args.examples,
        "rounds": len(rounds), "operations_run": sum(r["operations"] for r in rounds),
        "cases_generated_at_most": sum(r["operations"] for r in rounds) * args.examples,
        "server_errors": sum(f["server_error"] for f in failures), "failures": len(failures),
        "failed": failures[:50], "per_round": [{k: r[k] for k in ("seed", "operations", "seconds")} for r in rounds],
    }
    text = json.dumps(result, indent=1)
    if args.json:
        args.json.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
