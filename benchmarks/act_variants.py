"""Act-time settings compared on one training: train once, verify every checkpoint per variant
(benchmarks/decisions/021-refit-grid-and-aedyna-final-approach.md, 022-readback-anchor-and-metrpo-final-approach.md).

Why: some settings act only when the trained agent acts (AE-DYNA's `aim_above`, the final approach to
the model's top) and change nothing in training. Training is then the same for every variant, so one
seeded training per seed serves them all, where `bench sample-efficiency` would train once per variant
(AE-DYNA-SAC on the twin: ~5-10 min per seed here). The protocol is the bench's own (`run_seed`): the
same training env and seeds, a checkpoint every `eval_every` real steps, and per variant one
verification env verifying the checkpoints in order (50 episodes, the confirmed success) until the
first 50 / 50, then the final check (100 fresh starts, success judged on the true intensity) of the
checkpoint where it stopped. So each variant's row is what the bench run with that variant would give.

    python -m benchmarks.act_variants train --algo ae-dyna-sac --env twin --seed 0 --budget 300 --out DIR
    python -m benchmarks.act_variants verify --algo ae-dyna-sac --env twin --seeds 0,1 --dir DIR \\
        --variants '{"policy": {"aim_above": null}, "aim": {"aim_above": -0.05}}' --json OUT.json

`merge --inputs A.json B.json --json OUT.json` joins verify runs of other seeds made side by side.
`--every-checkpoint --mean-from 200` also verifies the checkpoints after the first 50 / 50 and averages the
confirmed success from step 200 on: a steadier comparison than one 50 / 50, which turns on one episode.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agents.base import Policy, Progress
from agents.evaluation import FINAL_SEED, VERIFY_SEED, evaluate
from agents.registry import agent_class, make_agent
from benchmarks.sample_efficiency import (
    _FINAL_ENV_SEED,
    _VERIFY_ENV_SEED,
    FINAL_EPISODES,
    VERIFY_EPISODES,
    make_sim_env,
    median_steps_to_solve,
)


def checkpoint(folder: Path, algo: str, seed: int, steps: int) -> Path:
    return folder / f"{algo}_s{seed}_{steps}.zip"


def train(algo: str, env_name: str, seed: int, budget: int, out: Path, noise: float = 0.0, lag: float = 0.0,
          eval_every: int = 50, params: dict[str, Any] | None = None) -> float:
    """The bench's training of one seed, saving the agent where the bench would verify; returns wall s."""
    out.mkdir(parents=True, exist_ok=True)
    np.random.seed(seed)
    torch.manual_seed(seed)
    train_env = make_sim_env(noise, lag, seed, env_name)
    learner = make_agent(algo, params, seed=seed)
    start = time.perf_counter()

    def save(agent: Policy, progress: Progress) -> bool:
        if progress.steps % eval_every == 0:
            checkpoint(out, algo, seed, progress.steps).write_bytes(learner.save())
        return True

    learner.learn(train_env, budget, save)
    return time.perf_counter() - start


def load_variant(algo: str, folder: Path, seed: int, steps: int, variant: dict[str, Any]) -> Any:
    agent = agent_class(algo).load(checkpoint(folder, algo, seed, steps).read_bytes())
    agent.config = agent.config.model_copy(update=variant)
    return agent


def verify(algo: str, env_name: str, seed: int, folder: Path, variant: dict[str, Any], noise: float = 0.0,
           lag: float = 0.0, eval_every: int = 50, every_checkpoint: bool = False) -> dict[str, Any]:
    """One variant of one seed: the bench's verifications of the checkpoints in order, then its final check.

    `every_checkpoint` goes on verifying past the first 50 / 50, on the same env, so that the curve shows
    every checkpoint (the bench's row is unchanged: its verifications before the stop see the same episodes).
    """
    eval_env = make_sim_env(noise, lag, seed + _VERIFY_ENV_SEED, env_name)
    curve: list[list[float]] = []
    solved: int | None = None
    steps = eval_every
    while checkpoint(folder, algo, seed, steps).exists():
        result = evaluate(load_variant(algo, folder, seed, steps, variant), eval_env, VERIFY_EPISODES, VERIFY_SEED)
        curve.append([steps, result.success_rate, result.mean_episode_length, result.measured_success_rate])
        if solved is None and result.measured_success_rate >= 1.0:
            solved = steps
            if not every_checkpoint:
                break
        steps += eval_every
    if not curve:
        raise FileNotFoundError(f"no checkpoint {checkpoint(folder, algo, seed, eval_every)}")
    stopped = solved if solved is not None else int(curve[-1][0])
    final = evaluate(load_variant(algo, folder, seed, stopped, variant),
                     make_sim_env(noise, lag, seed + _FINAL_ENV_SEED, env_name), FINAL_EPISODES, FINAL_SEED)
    return {"seed": seed, "steps_to_solve": solved, "steps_used": stopped,
            "final_success_rate": final.success_rate, "final_measured_success_rate": final.measured_success_rate,
            "final_mean_episode_length": final.mean_episode_length,
            "final_median_machine_time": final.summary().get("median_machine_time"), "learning_curve": curve}


def mean_confirmed(row: dict[str, Any], from_steps: int) -> float | None:
    """The confirmed success averaged over the checkpoints from `from_steps` on: steadier than one 50 / 50."""
    rates = [point[3] for point in row["learning_curve"] if point[0] >= from_steps]
    return statistics.fmean(rates) if rates else None


def aggregate(rows: list[dict[str, Any]], mean_from: int | None = None) -> dict[str, Any]:
    solved = [r["steps_to_solve"] for r in rows]
    finals = [r["final_success_rate"] for r in rows]
    steady: dict[str, Any] = {}
    if mean_from is not None:
        means = [mean_confirmed(r, mean_from) for r in rows]
        known = [m for m in means if m is not None]
        steady = {"mean_confirmed_from": mean_from, "per_seed_mean_confirmed": means,
                  "mean_of_mean_confirmed": statistics.fmean(known) if known else None}
    return {
        "median_steps_to_solve": median_steps_to_solve(solved),
        "solved": f"{sum(s is not None for s in solved)}/{len(solved)}",
        "median_final_success_rate": statistics.median(finals), "min_final_success_rate": min(finals),
        "median_final_measured_success_rate": statistics.median(r["final_measured_success_rate"] for r in rows),
        "median_final_mean_episode_length": statistics.median(r["final_mean_episode_length"] for r in rows),
        "median_final_machine_time": statistics.median(r["final_median_machine_time"] for r in rows),
        **steady,
    }


def merge(documents: list[dict[str, Any]]) -> dict[str, Any]:
    """One document from verify runs of other seeds (run side by side): per variant, all seeds' rows."""
    first = documents[0]
    same = ("algo", "env", "noise", "lag", "eval_every", "every_checkpoint")
    for other in documents[1:]:
        if any(other.get(k) != first.get(k) for k in same) or set(other["variants"]) != set(first["variants"]):
            raise ValueError(f"documents differ in {same} or in their variants; merge only runs of one protocol")
    merged: dict[str, Any] = {**{k: first.get(k) for k in same}, "seeds": [], "variants": {},
                              "merged_from": [{"command": d["command"], "load_average": d["load_average"]}
                                              for d in documents]}
    for name, first_variant in first["variants"].items():
        rows = sorted((row for d in documents for row in d["variants"][name]["per_seed"]), key=lambda r: r["seed"])
        mean_from = first_variant.get("mean_confirmed_from")
        merged["variants"][name] = {"fields": first_variant["fields"], **aggregate(rows, mean_from), "per_seed": rows}
    merged["seeds"] = [row["seed"] for row in merged["variants"][next(iter(first["variants"]))]["per_seed"]]
    return merged


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.act_variants", description=__doc__.split("\n")[0])
    parser.add_argument("phase", choices=("train", "verify", "merge"))
    parser.add_argument("--algo")
    parser.add_argument("--env", default="twin", choices=("sim", "twin"))
    parser.add_argument("--noise", type=float, default=0.0)
    parser.add_argument("--lag", type=float, default=0.0)
    parser.add_argument("--seed", type=int, help="train: the seed")
    parser.add_argument("--seeds", help="verify: comma-separated seeds")
    parser.add_argument("--budget", type=int, default=300)
    parser.add_argument("--eval-every", type=int, default=50)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", "--dir", dest="folder", type=Path, help="checkpoint folder")
    parser.add_argument("--variants", default='{"policy": {}}', help="JSON: {name: {config field: value}}")
    parser.add_argument("--json", type=Path, help="verify: the result document; train: its wall time")
    parser.add_argument("--every-checkpoint", action="store_true",
                        help="verify: go on past the first 50 / 50 and verify every checkpoint")
    parser.add_argument("--mean-from", type=int,
                        help="verify: also average the confirmed success over the checkpoints from this step on "
                             "(with --every-checkpoint)")
    parser.add_argument("--inputs", type=Path, nargs="+", help="merge: verify documents of other seeds")
    args = parser.parse_args(argv)
    command = " ".join(["python", "-m", "benchmarks.act_variants", *(sys.argv[1:] if argv is None else argv)])
    if args.phase == "merge":
        if not args.inputs or args.json is None:
            parser.error("merge needs --inputs and --json")
        args.json.write_text(json.dumps(merge([json.loads(p.read_text()) for p in args.inputs]), indent=2) + "\n")
        return 0
    if args.algo is None or args.folder is None:
        parser.error(f"{args.phase} needs --algo and --out/--dir")
    torch.set_num_threads(args.threads)
    if args.phase == "train":
        if args.seed is None:
            parser.error("train needs --seed")
        load_before = list(os.getloadavg())
        wall = train(args.algo, args.env, args.seed, args.budget, args.folder, args.noise, args.lag, args.eval_every)
        print(f"seed {args.seed}: {args.budget} real steps in {wall:.0f} s")
        if args.json is not None:  # the whole training's wall time per real step: an upper bound on its compute
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps({
                "algo": args.algo, "env": args.env, "noise": args.noise, "lag": args.lag, "seed": args.seed,
                "budget": args.budget, "threads": args.threads, "wall_s": wall,
                "wall_s_per_real_step": wall / args.budget, "load_average_before": load_before,
                "load_average_after": list(os.getloadavg()),
                "command": command,
            }, indent=2) + "\n")
        return 0
    if not args.seeds or args.json is None:
        parser.error("verify needs --seeds and --json")
    if args.mean_from is not None and not args.every_checkpoint:
        parser.error("--mean-from needs --every-checkpoint (the bench's stop leaves later checkpoints unverified)")
    seeds = [int(s) for s in args.seeds.split(",")]
    variants: dict[str, dict[str, Any]] = json.loads(args.variants)
    document: dict[str, Any] = {"algo": args.algo, "env": args.env, "noise": args.noise, "lag": args.lag,
                                "seeds": seeds, "eval_every": args.eval_every,
                                "every_checkpoint": args.every_checkpoint, "variants": {},
                                "load_average": list(os.getloadavg()), "command": command}
    for name, fields in variants.items():
        rows = [verify(args.algo, args.env, s, args.folder, fields, args.noise, args.lag, args.eval_every,
                       args.every_checkpoint) for s in seeds]
        summary = aggregate(rows, args.mean_from)
        document["variants"][name] = {"fields": fields, **summary, "per_seed": rows}
        print(name, json.dumps(summary), flush=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(document, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
