"""Merge single-seed `beamtune bench sample-efficiency --json` files into one document.

On the shared 2-core development machine the seeds of a run were started as separate
processes (`--seeds N`, one each) so that they finish in time; this recomputes the
run's aggregates from the per-seed results with the harness's own rules.

    python -m benchmarks.merge_seed_runs OUT.json SEED0.json SEED1.json ...
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from benchmarks.sample_efficiency import seed_aggregates


def merge(documents: list[dict[str, Any]]) -> dict[str, Any]:
    if not documents:
        raise ValueError("nothing to merge")
    keys = ("algo", "noise", "lag", "budget", "eval_every", "params")
    shared = ("env", "success_rule", "threshold", "max_episode_steps")
    first = documents[0]
    for doc in documents[1:]:
        for key in keys:
            if doc[key] != first[key]:
                raise ValueError(f"runs differ in '{key}': {first[key]!r} vs {doc[key]!r}")
    per_seed = sorted((s for d in documents for s in d["per_seed"]), key=lambda s: s["seed"])
    merged = {key: first[key] for key in keys}
    merged.update({key: first[key] for key in shared if key in first})
    merged.update(seeds=[s["seed"] for s in per_seed], **seed_aggregates(per_seed))
    merged.update(
        oracle_mean_episode_length=first.get("oracle_mean_episode_length"),
        torch_version=first.get("torch_version"),
        torch_threads=first.get("torch_threads"),
        python_version=first.get("python_version"),
        load_average_before=[d["load_average_before"] for d in documents],
        load_average_after=[d["load_average_after"] for d in documents],
        commands=[d.get("command") for d in documents],
        per_seed=per_seed,
    )
    return merged


def main(argv: list[str]) -> None:
    if len(argv) < 2:
        raise SystemExit("usage: python -m benchmarks.merge_seed_runs OUT.json SEED.json [SEED.json ...]")
    merged = merge([json.loads(Path(p).read_text()) for p in argv[1:]])
    Path(argv[0]).write_text(json.dumps(merged, indent=2) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
