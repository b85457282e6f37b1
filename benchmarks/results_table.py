"""The headline tables of benchmarks/README.md (and README.md's figures), generated from the result files.

Why: the figures a reader takes away must be today's and must be the files' own. The list of current
result files below (`LEARNING`, `CORRECTIONS`, `SHIFTS`, `SERVICE`, `CLI`, `MODEL_FIT`) is the one
place that says which runs are today's; everything else under benchmarks/results/ is history (see
benchmarks/decisions/). Every number rendered here is read from a file; a field a file lacks is "-".

    python -m benchmarks.results_table --write   # rewrite the generated blocks in place
    python -m benchmarks.results_table --check   # exit 1 if a block differs from what the files give

Standard library only: it reads JSON, so it stays fast and imports nothing of `service` or `agents`.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import statistics
import sys
import textwrap
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "benchmarks" / "results"
BEGIN = "<!-- results-table:begin {name} -->"
END = "<!-- results-table:end {name} -->"
DASH = "-"

Json = dict[str, Any]


# ---------------------------------------------------------------- what is current

@dataclass(frozen=True)
class Target:
    """An issue's target for one row; None = not part of this row's target."""

    steps: float | None = None  # median real steps to solve <=
    true: float | None = None  # median final true success >=
    length: float | None = None  # median final episode length <=
    machine_time: float | None = None  # median machine time per final-check correction <=
    compute: float | None = None  # median compute s per real step <=
    all_solved: bool = False  # every seed solved within the budget

    def text(self) -> str:
        """The target as the README states it."""
        parts = []
        if self.steps is not None:
            parts.append(f"<= {_num(self.steps)} steps")
        if self.all_solved:
            parts.append("every seed")
        if self.true is not None:
            parts.append(f"true >= {_rate(self.true)}")
        if self.length is not None:
            parts.append(f"length <= {_num(self.length)}")
        if self.machine_time is not None:
            parts.append(f"machine time <= {_num(self.machine_time)}")
        if self.compute is not None:
            parts.append(f"<= {_num(self.compute)} s/step")
        return ", ".join(parts) or DASH

    def verdict(self, s: LearningSummary) -> str:
        """'met', or 'not met: ' and the parts that fail."""
        failed = []
        if self.steps is not None and (s.median_steps is None or s.median_steps > self.steps):
            failed.append("steps")
        if self.all_solved and s.solved < s.n:
            failed.append("every seed")
        if self.true is not None and s.true < self.true:
            failed.append("true")
        if self.length is not None and s.length > self.length:
            failed.append("length")
        if self.machine_time is not None and (s.machine_time is None or s.machine_time > self.machine_time):
            failed.append("machine time")
        if self.compute is not None and (s.compute is None or s.compute > self.compute):
            failed.append("compute")
        return "**met**" if not failed else "not met: " + ", ".join(failed)


@dataclass(frozen=True)
class Source:
    """One result file (relative to benchmarks/results/) and, where it holds several, which part of it."""

    path: str
    variant: str | None = None  # `act_variants` documents: the variant's key
    run: str | None = None  # documents with `runs` (an `--algo a,b` bench): the algorithm


@dataclass(frozen=True)
class LearningRow:
    """A row of the sample-efficiency table: one agent, one machine, one set of seeds."""

    id: str
    agent: str
    env: str
    sources: tuple[Source, ...]
    target: Target | None = None
    command: str | None = None  # the README's command where the file records none (or none that runs as is)
    note: str = ""
    pooled: bool = False  # the seeds of several rows' files, pooled for a target stated over all of them


SE_TWIN = "twin"
SE_SIM = "sim, noise-free"
SE_NOISY = "sim, noise 0.03 + lag 0.3"
_I13 = "issue13/"
_VARIANTS = "'{\"policy\": {\"aim_above\": null}, \"aim\": {\"aim_above\": -0.05}}'"


def _act_variants(algo: str, env: str, seeds: Sequence[int], budget: int, mean_from: int, out: str,
                  verify_groups: Sequence[Sequence[int]]) -> str:
    """The README's `act_variants` recipe: one training per seed, then verify both variants and merge."""
    train = (f"for s in {' '.join(map(str, seeds))}; do python -m benchmarks.act_variants train --algo {algo} "
             f"{env} --seed $s --budget {budget} --out ck; done")
    parts = [train]
    inputs = []
    for i, group in enumerate(verify_groups):
        inputs.append(f"/tmp/v{i}.json")
        parts.append(f"python -m benchmarks.act_variants verify --algo {algo} {env} --seeds "
                     f"{','.join(map(str, group))} --dir ck --every-checkpoint --mean-from {mean_from} "
                     f"--variants {_VARIANTS} --json /tmp/v{i}.json")
    parts.append(f"python -m benchmarks.act_variants merge --inputs {' '.join(inputs)} --json benchmarks/results/{out}")
    return " && ".join(parts)


LEARNING: tuple[LearningRow, ...] = (
    LearningRow("S1", "NAF2", SE_TWIN, (Source(_I13 + "naf2_twin_aim_seeds0-9.json"),), Target(1000, 0.90),
                note="ran with `--param aim_above=-0.05` before it became the default (2650553); "
                     "the command without it repeats it"),
    LearningRow("S2", "NAF2", SE_TWIN, (Source(_I13 + "naf2_twin_aim_heldout_seeds10-14.json"),), Target(1000, 0.90),
                note="held out; as S1"),
    LearningRow("S3", "NAF2", SE_TWIN, (Source(_I13 + "naf2_twin_aim_heldout_seeds15-19.json"),), Target(1000, 0.90),
                note="held out; as S1"),
    LearningRow("S4", "NAF2", SE_TWIN, (Source(_I13 + "naf2_twin_heldout_seeds20-24.json"),), Target(1000, 0.90),
                note="held out, never run before; the final code without `--param`"),
    LearningRow("S5", "NAF2", SE_TWIN,
                tuple(Source(_I13 + p) for p in ("naf2_twin_aim_seeds0-9.json", "naf2_twin_aim_heldout_seeds10-14.json",
                                                 "naf2_twin_aim_heldout_seeds15-19.json",
                                                 "naf2_twin_heldout_seeds20-24.json")),
                Target(1000, 0.90), pooled=True,
                note="S1-S4 pooled (the same code; S1-S3 with the default as `--param`)"),
    LearningRow("S6", "NAF2", SE_SIM, (Source(_I13 + "naf2_sim_aim_seeds0-4.json"),),
                Target(600, length=4.6, all_solved=True), note="ran with `--param aim_above=-0.05` (today's default)"),
    LearningRow("S7", "NAF2", SE_SIM, (Source(_I13 + "naf2_sim_aim_heldout_seeds5-9.json"),),
                Target(600, length=4.6, all_solved=True), note="as S6"),
    LearningRow("S8", "NAF2", SE_NOISY, (Source(_I13 + "naf2_noisy_sim_aim_seeds0-4.json"),), Target(1200, 0.95),
                note="as S6"),
    LearningRow("S9", "AE-DYNA-SAC", SE_TWIN, (Source(_I13 + "aedyna_twin_aim_anchor_seeds0-9.json", variant="aim"),),
                Target(300, 0.95, machine_time=16),
                command=_act_variants("ae-dyna-sac", "--env twin", range(10), 300, 200,
                                      _I13 + "aedyna_twin_aim_anchor_seeds0-9.json", [range(5), range(5, 10)]),
                note="`act_variants`, variant `aim` (the default): one training per seed, every checkpoint verified"),
    LearningRow("S10", "AE-DYNA-SAC", SE_TWIN,
                (Source(_I13 + "aedyna_twin_aim_anchor_heldout_seeds10-13.json", variant="aim"),),
                Target(300, 0.95, machine_time=16),
                command=_act_variants("ae-dyna-sac", "--env twin", range(10, 14), 300, 200,
                                      _I13 + "aedyna_twin_aim_anchor_heldout_seeds10-13.json", [range(10, 14)]),
                note="held out; as S9"),
    LearningRow("S11", "AE-DYNA-SAC", SE_TWIN, (Source(_I13 + "aedyna_twin_heldout_seeds15-19.json"),),
                Target(300, 0.95, machine_time=16), note="held out, never run before"),
    LearningRow("S12", "AE-DYNA-SAC", SE_SIM, (Source(_I13 + "aedyna_sim_anchor_seeds0-4.json"),),
                Target(200, length=4.2), note="compute beside the CI rehearsal: not a quiet-machine figure"),
    LearningRow("S13", "AE-DYNA-SAC", SE_NOISY,
                (Source(_I13 + "aedyna_noisy_sim_aim_anchor_seeds0-4.json", variant="aim"),), Target(300, 0.95),
                command=_act_variants("ae-dyna-sac", "--env sim --noise 0.03 --lag 0.3", range(5), 300, 200,
                                      _I13 + "aedyna_noisy_sim_aim_anchor_seeds0-4.json", [[0, 1], [2, 3], [4]]),
                note="as S9"),
    LearningRow("S14", "AE-DYNA-SAC", SE_TWIN, (Source(_I13 + "aedyna_twin_compute_2threads_quiet_s0_23dec.json"),),
                Target(compute=1.25),
                note="compute target: 2 threads, nothing else running; solved at 100, so the figure covers "
                     "its first 100 real steps"),
    LearningRow("S15", "ME-TRPO", SE_TWIN, (Source(_I13 + "metrpo_twin_aim_seeds0-9.json", variant="aim"),),
                Target(450, 0.95),
                command=_act_variants("me-trpo", "--env twin", range(10), 450, 250,
                                      _I13 + "metrpo_twin_aim_seeds0-9.json", [range(4), range(4, 7), range(7, 10)]),
                note="as S9 (final approach, ME-TRPO's default since 7c88f35)"),
    LearningRow("S16", "ME-TRPO", SE_TWIN, (Source(_I13 + "metrpo_twin_aim_anchor_heldout_seeds10-13.json"),),
                Target(450, 0.95), note="held out"),
    LearningRow("S17", "ME-TRPO", SE_TWIN, (Source(_I13 + "metrpo_twin_heldout_seeds15-19.json"),),
                Target(450, 0.95), note="held out, never run before"),
    LearningRow("S18", "ME-TRPO", SE_SIM, (Source("issue15/metrpo_sim_box.json"),), Target(450),
                command="for s in 0 1 2 3 4; do beamtune bench sample-efficiency --algo me-trpo --env sim --seeds $s "
                        "--budget 450 --threads 1 --param 'ensemble={\"model\": \"physics-residual\", "
                        "\"ridge_center_in_box\": true}' --json /tmp/metrpo_sim_box_s$s.json; done && "
                        "python -m benchmarks.merge_seed_runs benchmarks/results/issue15/metrpo_sim_box.json "
                        "/tmp/metrpo_sim_box_s{0,1,2,3,4}.json",
                note="20 Dec (3b03498/fe89549), before the read-back anchor (4660978) and ME-TRPO's final "
                     "approach (7c88f35); not re-run"),
    LearningRow("S19", "oracle (perfect aim)", SE_TWIN, (Source(_I13 + "oracle_twin_readback_anchor.json"),),
                note="`TwinPeakOracle`: perfect aim, 5 noise seeds; the ceiling of the 50 / 50 rule"),
    LearningRow("S20", "NAF", SE_SIM, (Source("sample_efficiency_naf_final_1thread.json"),),
                note="first round (before the confirmed success; noise-free, one exact reading decides); not re-run"),
    LearningRow("S21", "SB3 TD3", SE_SIM, (Source("sample_efficiency_sb3.json", run="sb3-td3"),),
                note="first-round baseline, budget 3000 (reference: 2700-5400)"),
    LearningRow("S22", "SB3 SAC", SE_SIM, (Source("sample_efficiency_sb3.json", run="sb3-sac"),),
                note="first-round baseline, budget 3000 (reference: 6800-9500)"),
)


@dataclass(frozen=True)
class CorrectionRow:
    """A row of the corrections table: one method on one machine over the seeds of its files."""

    id: str
    env: str
    method: str
    files: tuple[str, ...]
    target: bool = False  # judged against the correction targets of its machine


TWIN_CORR = ("corrections_twin.json", "corrections_twin_seed1.json", "corrections_twin_seed2.json")
NOISY_CORR = ("corrections_sim_noise_lag.json", "corrections_sim_noise_lag_seed1.json",
              "corrections_sim_noise_lag_seed2.json")
CORRECTIONS: tuple[CorrectionRow, ...] = (
    CorrectionRow("C1", "twin", "peak-model (default)", TWIN_CORR, True),
    CorrectionRow("C2", "twin", "cobyla", TWIN_CORR[:2], True),
    CorrectionRow("C3", "twin", "nelder-mead", TWIN_CORR[:2], True),
    CorrectionRow("C4", "twin", "xopt-bo", ("corrections_twin_xopt.json",), True),
    CorrectionRow("C5", SE_NOISY, "peak-model (default)", NOISY_CORR, True),
    CorrectionRow("C6", SE_NOISY, "cobyla", NOISY_CORR[:2], True),
    CorrectionRow("C7", SE_NOISY, "nelder-mead", NOISY_CORR[:2], True),
    CorrectionRow("C8", SE_SIM, "peak-model (default)", ("corrections.json",)),
    CorrectionRow("C9", SE_SIM, "cobyla", ("corrections.json",)),
    CorrectionRow("C10", SE_SIM, "nelder-mead", ("corrections.json",)),
    CorrectionRow("C11", SE_SIM, "powell", ("corrections.json",)),
    CorrectionRow("C12", SE_SIM, "time-optimal", ("corrections.json",)),
    CorrectionRow("C13", SE_SIM, "straight-line", ("corrections.json",)),
)
# The correction targets: twin true >= 0.95, false successes <= 2 %, median machine time <= 40, compute <= 1 s per
# write; the noisy simulator: true >= 0.95.
CORRECTION_TARGETS = {"twin": (0.95, 0.02, 40.0, 1.0), SE_NOISY: (0.95, None, None, None)}


@dataclass(frozen=True)
class ShiftRow:
    """A shift (regime, seed): the four strategies, from the files that ran them side by side."""

    id: str
    regime: str
    seed: int
    files: tuple[str, ...]


_AA = "issue16/after_anchor/shift_twin_"
SHIFTS: tuple[ShiftRow, ...] = tuple(
    ShiftRow(f"H{i + 1}", regime, seed,
             (f"{_AA}{regime}_seed{seed}_policies.json", f"{_AA}{regime}_seed{seed}_cold.json"))
    for i, (regime, seed) in enumerate((("day", 0), ("day", 1), ("day", 2), ("month", 0), ("month", 1)))
)
STORE_ONLY: tuple[ShiftRow, ...] = tuple(
    ShiftRow(f"W{i + 1}", regime, seed,
             (f"{_AA}{regime}_seed{seed}_warm_budget1.json", f"{_AA}{regime}_seed{seed}_cold_rerun_23dec.json"))
    for i, (regime, seed) in enumerate((("day", 0), ("day", 1), ("day", 2), ("month", 0), ("month", 1)))
)
SHIFT_WALL_S = 900.0  # each strategy within 15 minutes for one seed on 2 cores

SERVICE_TARGETS = {"online_per_s": "online", "online_async_flush_per_s": "async flush", "bulk_per_s": "bulk",
                   "load_100k_s": "load", "api_req_per_s_2_workers": "(a)", "open_loop_p99_ms": "(b)"}
SERVICE: tuple[tuple[str, str], ...] = tuple((f"P{n}", f"service_issue17_polled_{n}.json") for n in range(1, 8))
CLI = "cli_startup.json"


@dataclass(frozen=True)
class ModelRow:
    """A `bench model` file: one buffer, one seed."""

    id: str
    buffer: str
    seed: int
    path: str


_MODEL_CMD = ("for s in {seeds}; do beamtune bench model --data data/fermi2020/naf2_double_q_{buffer}_buffer.pkl "
              "--seed $s --json benchmarks/results/issue15/bench_model_{buffer}_seed$s.json; done")
MODEL_FIT: tuple[ModelRow, ...] = (
    *(ModelRow(f"M{s + 1}", "training", s, f"issue15/bench_model_training_seed{s}.json") for s in range(4)),
    *(ModelRow(f"M{s + 5}", "verification", s, f"issue15/bench_model_verification_seed{s}.json") for s in range(2)),
)
MODEL_TARGET_RATIO = 0.95  # the agents' model's reward RMSE <= 0.95 of the physics peer's
MODEL_TARGET_COVERAGE = (0.85, 0.99)  # 95 % interval coverage in this band


def current_files() -> list[str]:
    """Every result file the generated blocks read (relative to benchmarks/results/)."""
    files: list[str] = []
    for row in LEARNING:
        files += [s.path for s in row.sources]
    for corr in CORRECTIONS:
        files += corr.files
    for shift in (*SHIFTS, *STORE_ONLY):
        files += shift.files
    files += [path for _, path in SERVICE] + [CLI] + [m.path for m in MODEL_FIT]
    return sorted(set(files))


# ---------------------------------------------------------------- reading the files

class ResultsError(RuntimeError):
    """A listed result file is missing or lacks what its table needs."""


def load(path: str, results: Path = RESULTS) -> Json:
    """One result file, parsed (cached per process: the blocks read some files twice)."""
    key = (str(results), path)
    if key not in _CACHE:
        file = results / path
        if not file.is_file():
            raise ResultsError(f"result file not found: {file}")
        _CACHE[key] = json.loads(file.read_text())
    return _CACHE[key]


_CACHE: dict[tuple[str, str], Json] = {}


def clear_cache() -> None:
    """Forget parsed files (tests write their own)."""
    _CACHE.clear()


@dataclass(frozen=True)
class Seed:
    """One seed's figures, whichever harness wrote them."""

    seed: int
    steps: int | None
    confirmed: float
    true: float
    length: float
    machine_time: float | None
    compute: float | None


def _part(doc: Json, source: Source) -> Json:
    """The part of a document a source names (a variant, a run), else the document."""
    if source.variant is not None:
        return doc["variants"][source.variant]
    if source.run is not None:
        for run in doc["runs"]:
            if run["algo"] == source.run:
                return run
        raise ResultsError(f"{source.path}: no run {source.run!r}")
    return doc


def seeds_of(source: Source, results: Path = RESULTS) -> list[Seed]:
    """The per-seed rows of a source, normalised."""
    part = _part(load(source.path, results), source)
    if "per_seed" not in part:
        raise ResultsError(f"{source.path}: no per_seed rows")
    return [Seed(seed=int(r["seed"]), steps=r.get("steps_to_solve"),
                 confirmed=float(r["final_measured_success_rate"]), true=float(r["final_success_rate"]),
                 length=float(r["final_mean_episode_length"]), machine_time=r.get("final_median_machine_time"),
                 compute=r.get("compute_s_per_real_step"))
            for r in part["per_seed"]]


def median_steps(steps: Sequence[int | None]) -> float | None:
    """The bench's rule: an unsolved seed counts as infinitely slow; None unless more than half solved."""
    if not steps:
        return None
    value = statistics.median(math.inf if s is None else float(s) for s in steps)
    return None if math.isinf(value) else value


def _median(values: Iterable[float | None]) -> float | None:
    """The median of the values a file has (older rows lack machine time and compute)."""
    known = [v for v in values if v is not None]
    return statistics.median(known) if known else None


@dataclass(frozen=True)
class LearningSummary:
    """A row's figures across its seeds."""

    n: int
    solved: int
    median_steps: float | None
    min_steps: int | None
    max_steps: int | None  # None unless every seed solved
    per_seed: list[int | None]
    confirmed: float
    true: float
    min_true: float
    length: float
    machine_time: float | None
    compute: float | None


def summarise(seeds: Sequence[Seed]) -> LearningSummary:
    """Medians and spread, by the bench's rules (benchmarks.sample_efficiency.seed_aggregates)."""
    if not seeds:
        raise ResultsError("no seeds")
    rows = sorted(seeds, key=lambda s: s.seed)
    steps = [s.steps for s in rows]
    solved = [s for s in steps if s is not None]
    confirmed = _median(s.confirmed for s in rows)
    true = _median(s.true for s in rows)
    length = _median(s.length for s in rows)
    assert confirmed is not None and true is not None and length is not None
    return LearningSummary(
        n=len(rows), solved=len(solved), median_steps=median_steps(steps),
        min_steps=min(solved) if solved else None,
        max_steps=max(solved) if len(solved) == len(steps) else None,
        per_seed=steps, confirmed=confirmed, true=true, min_true=min(s.true for s in rows), length=length,
        machine_time=_median(s.machine_time for s in rows), compute=_median(s.compute for s in rows),
    )


def _one_minute_loads(doc: Json) -> list[float]:
    """Every 1-minute load average a document records (before and after, per seed or per strategy)."""
    found: list[float] = []

    def take(value: Any) -> None:
        if isinstance(value, list) and value and all(isinstance(v, int | float) for v in value):
            found.append(float(value[0]))
        elif isinstance(value, list):
            for v in value:
                take(v)

    for key in ("load_average_before", "load_average_after", "load_average", "load_avg_before", "load_avg_after"):
        take(doc.get(key))
    for merged in doc.get("merged_from", []):
        take(merged.get("load_average"))
    for strategy in doc.get("strategies", []):
        take(strategy.get("load_before"))
        take(strategy.get("load_after"))
    if isinstance(doc.get("open_loop"), dict):
        take(doc["open_loop"].get("load_avg"))
    return found


def load_range(docs: Iterable[Json]) -> str:
    """The 1-minute load averages the files record, as 'min-max'."""
    loads = [v for doc in docs for v in _one_minute_loads(doc)]
    if not loads:
        return DASH
    low, high = f"{min(loads):.1f}", f"{max(loads):.1f}"
    return low if low == high else f"{low}-{high}"


def recorded(docs: Iterable[Json]) -> str:
    """'commit / CPU' as the files record them ('-' where they do not)."""
    commits, cpus = set(), set()
    for doc in docs:
        for key in ("commit", "git_commit"):
            if isinstance(doc.get(key), str):
                commits.add(doc[key][:10])
        for key in ("cpu", "cpu_model"):
            if isinstance(doc.get(key), str):
                cpus.add(doc[key])
        host = doc.get("host")
        if isinstance(host, dict):
            cpus.add(f"{host.get('processor') or host.get('machine') or '?'}, {host.get('cpus', '?')} cores")
        elif isinstance(doc.get("cpu_count"), int):
            cpus.add(f"{doc['cpu_count']} cores")
    return f"{', '.join(sorted(commits)) or DASH} / {', '.join(sorted(cpus)) or DASH}"


# ---------------------------------------------------------------- commands

_JSON_ARG = re.compile(r"--json\s+\S+")
_SEEDS_ARG = re.compile(r"--seeds\s+\S+")


def with_json(command: str, path: str) -> str:
    """A recorded command with its output pointed at the committed file."""
    target = f"--json benchmarks/results/{path}"
    return _JSON_ARG.sub(target, command) if _JSON_ARG.search(command) else f"{command} {target}"


def _runs_as_is(command: str) -> bool:
    """Recorded commands lost their shell quoting; one with JSON in an argument does not run as recorded."""
    return "{" not in command and '"' not in command


def source_command(source: Source, results: Path = RESULTS) -> str | None:
    """The command that reproduces a file: recorded, or the per-seed loop and merge that made it."""
    doc = load(source.path, results)
    command = doc.get("command")
    if isinstance(command, str):
        return with_json(command, source.path) if _runs_as_is(command) else None
    commands = doc.get("commands")
    if not isinstance(commands, list) or not commands or not all(isinstance(c, str) for c in commands):
        return None
    stem = Path(source.path).stem
    templates = {_JSON_ARG.sub(f"--json /tmp/{stem}_s$s.json", _SEEDS_ARG.sub("--seeds $s", c)) for c in commands}
    if len(templates) != 1 or not _runs_as_is(next(iter(templates))):
        return None
    seeds = [str(s["seed"]) for s in doc["per_seed"]]
    inputs = f"/tmp/{stem}_s{{{','.join(seeds)}}}.json" if len(seeds) > 1 else f"/tmp/{stem}_s{seeds[0]}.json"
    return (f"for s in {' '.join(seeds)}; do {next(iter(templates))}; done && "
            f"python -m benchmarks.merge_seed_runs benchmarks/results/{source.path} {inputs}")


# ---------------------------------------------------------------- formatting

def _num(value: float | None, digits: int = 2) -> str:
    """A figure with at most `digits` decimals, trailing zeros dropped ('-' for none)."""
    if value is None:
        return DASH
    text = f"{value:.{digits}f}"
    return text.rstrip("0").rstrip(".") if "." in text else text


def _fix(value: float | None, digits: int = 2) -> str:
    """A figure with exactly `digits` decimals ('-' for none)."""
    return DASH if value is None else f"{value:.{digits}f}"


def _rate(value: float | None) -> str:
    """A success rate: two decimals, three where the file has them (0.985)."""
    if value is None:
        return DASH
    text = f"{value:.3f}"
    return text[:-1] if text.endswith("0") else text


def _steps(value: float | None) -> str:
    """A median of steps to solve; None is the bench's 'more than half unsolved'."""
    return "unsolved" if value is None else _num(value, 1)


def _table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    """A markdown table (a '|' inside a cell is escaped)."""
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    lines += ["| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |" for row in rows]
    return lines


def _file_link(path: str) -> str:
    """A link from benchmarks/README.md to a result file, so a reader can open it (and the test can check it)."""
    return f"[{Path(path).name}](results/{path})"


# ---------------------------------------------------------------- blocks

def learning_summary(row: LearningRow, results: Path = RESULTS) -> LearningSummary:
    """A learning row's figures, pooled over its sources."""
    return summarise([seed for source in row.sources for seed in seeds_of(source, results)])


def _threads(row: LearningRow, results: Path) -> str:
    """The torch threads the row's files ran with: compute per step depends on them."""
    threads = {int(t) for s in row.sources if (t := load(s.path, results).get("torch_threads")) is not None}
    return ",".join(str(t) for t in sorted(threads)) if threads else DASH


def _seed_label(seeds: Sequence[Seed]) -> str:
    """'0-9' for a run of seeds, else the list."""
    numbers = sorted(s.seed for s in seeds)
    if numbers == list(range(numbers[0], numbers[-1] + 1)) and len(numbers) > 1:
        return f"{numbers[0]}-{numbers[-1]}"
    return ", ".join(map(str, numbers))


def render_learning(results: Path = RESULTS) -> str:
    """Sample efficiency: every agent on every machine, today's defaults."""
    body = []
    notes = []
    for row in LEARNING:
        seeds = [seed for source in row.sources for seed in seeds_of(source, results)]
        s = summarise(seeds)
        docs = [load(src.path, results) for src in row.sources]
        top = "unsolved" if s.max_steps is None else str(s.max_steps)
        spread = DASH if s.min_steps is None else f"{s.min_steps}-{top}"
        per_seed = ", ".join(DASH if v is None else str(v) for v in s.per_seed) if s.n <= 10 else DASH
        compute = DASH if s.compute is None else f"{_fix(s.compute)} ({_threads(row, results)})"
        body.append([
            row.id, row.agent, row.env, _seed_label(seeds), f"{s.solved}/{s.n}", f"{_steps(s.median_steps)} ({spread})",
            per_seed, _rate(s.confirmed), f"{_rate(s.true)} ({_rate(s.min_true)})", _fix(s.length),
            _num(s.machine_time), compute, load_range(docs), recorded(docs),
            row.target.text() if row.target else DASH, row.target.verdict(s) if row.target else DASH,
        ])
        if row.pooled:
            command = "the commands of the pooled rows"
        elif row.command is not None:
            command = f"`{row.command}` (from the README)"
        else:
            found = source_command(row.sources[0], results) if len(row.sources) == 1 else None
            command = DASH if found is None else f"`{found}`"
        files = ", ".join(_file_link(src.path) for src in row.sources) if not row.pooled else "as S1-S4"
        notes.append(f"- **{row.id}** {files}: {command}" + (f". {row.note}." if row.note else ""))
    header = ["row", "agent", "machine", "seeds", "solved", "median real steps (range)", "steps per seed",
              "final confirmed", "final true (min)", "length", "machine time", "compute s/step (threads)",
              "load", "commit / CPU", "target", "met"]
    return "\n".join(["", *_table(header, body), "", *notes, ""])


def _correction_result(path: str, method: str, results: Path) -> Json:
    """One method's results in a corrections file ('peak-model (default)' names 'peak-model')."""
    name = method.split(" ")[0]
    for result in load(path, results)["results"]:
        if result["method"] == name:
            return result
    raise ResultsError(f"{path}: no method {name!r}")


def render_corrections(results: Path = RESULTS) -> str:
    """Corrections: the default optimiser against its peers, per machine, seed by seed."""
    body = []
    for row in CORRECTIONS:
        res = [_correction_result(p, row.method, results) for p in row.files]
        docs = [load(p, results) for p in row.files]
        starts = {f"{d['n_starts']} starts, {d['max_evals']} evals" for d in docs}
        seeds = ", ".join(str(d["seed"]) for d in docs)

        def per(key: str, fmt: Callable[[float | None], str], res: list[Json] = res) -> str:
            return " / ".join(fmt(r.get(key)) for r in res)

        verdict = DASH
        targets = CORRECTION_TARGETS.get(row.env) if row.target else None
        if targets is not None:
            true_min, false_max, time_max, compute_max = targets
            failed = [name for name, bad in (
                ("true", any(r["true_success_rate"] < true_min for r in res)),
                ("false", false_max is not None and any(r["false_success_rate"] > false_max for r in res)),
                ("machine time", time_max is not None and any(r["median_machine_time"] > time_max for r in res)),
                ("compute", compute_max is not None
                 and any(r["median_compute_s_per_write"] > compute_max for r in res)),
            ) if bad]
            verdict = "**met**" if not failed else "not met: " + ", ".join(failed)
        body.append([
            row.id, row.env, row.method, f"{seeds} ({'; '.join(sorted(starts))})",
            per("true_success_rate", _rate), per("false_success_rate", _rate),
            per("median_steps", lambda v: _num(v, 1)), per("within_50", _rate),
            per("median_machine_time", lambda v: _num(v, 1)),
                " / ".join(f"{_num(r.get('median_writes'), 1)} + {_num(r.get('median_readings'), 1)}" for r in res),
            per("median_compute_s_per_write", lambda v: _num(v, 4)), load_range(docs), recorded(docs), verdict,
        ])
    header = ["row", "machine", "method", "seeds (starts, budget)", "true success", "false successes",
              "median steps", "within 50", "median machine time", "writes + readings", "compute s/write",
              "load", "commit / CPU", "targets"]
    files = sorted({p for row in CORRECTIONS for p in row.files})
    commands = [f"- {_file_link(p)}: `{with_json(load(p, results)['command'], p)}`" for p in files]
    return "\n".join(["", *_table(header, body), "", *commands, ""])


def _strategies(paths: Sequence[str], results: Path) -> dict[str, Json]:
    """The strategies of a shift by name, from the files that ran them side by side."""
    out: dict[str, Json] = {}
    for path in paths:
        for strategy in load(path, results)["strategies"]:
            out[strategy["name"]] = strategy
    return out


def _shift_command(paths: Sequence[str], results: Path) -> str:
    """The files' recorded commands, side by side as they ran."""
    parts = [with_json(load(p, results)["command"], p) for p in paths]
    return " & ".join(parts) + "; wait"


def _shift_line(row: ShiftRow, results: Path) -> str:
    """A shift's files and its command."""
    files = ", ".join(_file_link(p) for p in row.files)
    return f"- **{row.id}** {files}: `{_shift_command(row.files, results)}`"


def _shift_template(row: ShiftRow, results: Path) -> str:
    """A shift's recorded commands with its regime and seed as shell variables."""
    command = _shift_command(row.files, results)
    command = command.replace(f"_{row.regime}_seed{row.seed}_", "_${r}_seed${s}_")
    command = re.sub(rf"--regime {row.regime}\b", "--regime $r", command)
    return re.sub(rf"--seed {row.seed}\b", "--seed $s", command)


def _shift_lines(rows: Sequence[ShiftRow], results: Path) -> list[str]:
    """One loop where the rows' recorded commands differ only in regime and seed, else a line per row."""
    templates = {_shift_template(row, results) for row in rows}
    if len(templates) != 1:
        return [_shift_line(row, results) for row in rows]
    pairs = " ".join(f"{row.regime},{row.seed}" for row in rows)
    files = ", ".join(_file_link(p) for row in rows for p in row.files)
    return [f"- **{rows[0].id}-{rows[-1].id}** ({files}; the recorded commands, regime and seed as `$r`, `$s`): "
            f"`for rs in {pairs}; do r=${{rs%,*}}; s=${{rs#*,}}; {templates.pop()}; done`"]


def shift_summary(row: ShiftRow, results: Path = RESULTS) -> dict[str, Any]:
    """The figures of one shift that the table and README.md quote."""
    strategies = _strategies(row.files, results)
    trips = {int(load(p, results)["settings"]["faults"]) for p in row.files}
    if len(trips) != 1:
        raise ResultsError(f"{row.id}: files with different trips {sorted(trips)}")
    return {"trips": trips.pop(), "strategies": strategies}


def render_shift(results: Path = RESULTS) -> str:
    """`bench shift`: the four strategies on five day and month shifts, and the store-only warm re-training."""
    body = []
    lines = _shift_lines(SHIFTS, results) + _shift_lines(STORE_ONLY, results)
    for row in SHIFTS:
        summary = shift_summary(row, results)
        st = summary["strategies"]
        none, once, warm, cold = (st[n] for n in ("no-policy", "trained-once", "warm-retrain", "cold-retrain"))
        ratio_time = warm["median_machine_time"] / none["median_machine_time"]
        ratio_steps = warm["training_real_steps"] / cold["training_real_steps"]
        wall = max(s["wall_s"] for s in st.values())
        verdicts = [
            f"success {'**met**' if warm['confirmed_true_success_rate'] >= 0.95 else 'not met'}",
            f"time {_num(ratio_time)} {'**met**' if ratio_time <= 1 / 3 else 'not met'}",
            f"re-training {_num(ratio_steps)} {'**met**' if ratio_steps <= 1 / 3 else 'not met'}",
            f"15 min {'**met**' if wall <= SHIFT_WALL_S else 'not met'}",
        ]
        body.append([
            row.id, f"{row.regime}, {row.seed}", str(summary["trips"]),
            " / ".join(_rate(s["confirmed_true_success_rate"]) for s in (none, once, warm, cold)),
            " / ".join(_num(s["median_machine_time"], 1) for s in (none, once, warm, cold)),
            f"{warm['training_real_steps']} ({warm['retrain_training_steps']} + {warm['retrain_verification_steps']})",
            f"{cold['training_real_steps']} ({cold['retrain_training_steps']} + {cold['retrain_verification_steps']})",
            f"{warm['promotions']}/{warm['retrainings']}, {cold['promotions']}/{cold['retrainings']}",
            _num(wall, 0), load_range(load(p, results) for p in row.files),
            recorded(load(p, results) for p in row.files), "; ".join(verdicts),
        ])
    header = ["row", "regime, seed", "trips", "confirmed true: none / once / warm / cold",
              "median machine time: none / once / warm / cold", "warm re-training real steps (train + verify)",
              "cold", "promoted warm, cold", "longest strategy s", "load", "commit / CPU",
              "warm: >= 0.95; <= 1/3 of none's time; <= 1/3 of cold's steps; <= 15 min"]
    store_body = []
    for row in STORE_ONLY:
        st = _strategies(row.files, results)
        warm, cold, none = st["warm-retrain"], st["cold-retrain"], st["no-policy"]
        store_body.append([
            row.id, f"{row.regime}, {row.seed}",
            " / ".join(_rate(s["confirmed_true_success_rate"]) for s in (none, warm, cold)),
            " / ".join(_num(s["median_machine_time"], 1) for s in (none, warm, cold)),
            f"{warm['training_real_steps']} ({warm['retrain_training_steps']} + {warm['retrain_verification_steps']})",
            f"{cold['training_real_steps']} ({cold['retrain_training_steps']} + {cold['retrain_verification_steps']})",
            _num(warm["training_real_steps"] / cold["training_real_steps"]),
            f"{warm['promotions']}/{warm['retrainings']}, {cold['promotions']}/{cold['retrainings']}",
            load_range(load(p, results) for p in row.files), recorded(load(p, results) for p in row.files),
        ])
    store_header = ["row", "regime, seed", "confirmed true: none / warm / cold",
                    "median machine time: none / warm / cold",
                    "warm from the store: real steps (train + verify)", "cold", "warm / cold", "promoted warm, cold",
                    "load", "commit / CPU"]
    return "\n".join(["", *_table(header, body), "", "Store-only warm re-training (`--warm-budget 1`) against the "
                      "cold one, both on one machine:", "", *_table(store_header, store_body), "", *lines, ""])


def render_service(results: Path = RESULTS) -> str:
    """`bench service`: storage and the API under a control room's load, as each run's file judges it."""
    body = []
    commands = []
    for row_id, path in SERVICE:
        doc = load(path, results)
        open_loop, cores = doc["open_loop"], doc["open_loop"]["cpu_cores"]
        best = doc["throughput"]["workers_2"]
        met = doc.get("met", {})
        failed = [k for k, v in met.items() if not v]
        body.append([
            row_id, _num(doc["online"]["durable_per_s"], 0), _num(doc["online"]["async_flush_per_s"], 0),
            _num(doc["bulk"]["bulk_per_s"], 0), _fix(doc["bulk"]["load_median_s"]),
            f"{_num(best['best_req_per_s'], 0)} ({best['best_clients']} clients)",
            f"{_fix(open_loop['p50_ms'], 1)} / {_fix(open_loop['p99_ms'], 1)} ms, {open_loop['errors']}",
            f"{_fix(cores.get('others'))} / {_fix(cores.get('steal'))}", load_range([doc]), recorded([doc]),
            "**all met**" if not failed else "not met: " + ", ".join(SERVICE_TARGETS.get(k, k) for k in failed),
        ])
        commands.append(with_json(doc["command"], path).replace(path, "service_issue17_polled_N.json"))
    targets = load(SERVICE[0][1], results)["targets"]
    header = ["row", "online inserts/s, durable", "async flush", "bulk /s", "load 100k s",
              "(a) 2 workers, best req/s", "(b) p50 / p99, errors", "others / steal cores", "load",
              "commit / CPU", "targets (the file's)"]
    target_line = (f"Targets recorded in the files: online >= {targets['online_per_s']} /s, bulk >= "
                   f"{targets['bulk_per_s']} /s, load 100k <= {targets['load_100k_s']} s, (a) >= "
                   f"{targets['api_req_per_s']} req/s with 2 workers, (b) p99 <= {targets['api_p99_ms']} ms, "
                   "no errors.")
    if len(set(commands)) == 1:  # one command, run again and again: say it once
        lines = [f"- **P1-P{len(SERVICE)}** (N = the row's number; "
                 f"{', '.join(_file_link(p) for _, p in SERVICE)}): `{commands[0]}`"]
    else:
        lines = [f"- **{row_id}**: `{c.replace('_N.json', row_id[1:] + '.json')}`"
                 for (row_id, _), c in zip(SERVICE, commands, strict=True)]
    return "\n".join(["", *_table(header, body), "", target_line, "", *lines, ""])


def render_cli(results: Path = RESULTS) -> str:
    """CLI start-up: every command's wall time against its target."""
    doc = load(CLI, results)
    targets = doc["targets"]

    def target_of(name: str) -> float:
        if name.startswith("plot"):
            return float(targets["plot_s"])
        return float(targets["help_s"] if "--help" in name else targets["client_s"])

    body = [[f"`{name}`", f"{_fix(r['median_s'])} s", f"{_fix(r['min_s'])} s", f"<= {_num(target_of(name))} s",
             "**met**" if doc["met"].get(name) else "not met"] for name, r in doc["results"].items()]
    return "\n".join(["", *_table(["command", "median", "min", "target", "met"], body), "",
                      f"Repeats {doc['repeat']}, load {load_range([doc])}, commit / CPU {recorded([doc])}; "
                      f"{_file_link(CLI)}: `{with_json(doc['command'], CLI)}`", ""])


def render_model(results: Path = RESULTS) -> str:
    """`bench model`: the agents' reward model against the physics peer on the July 2020 buffers."""
    body = []
    ratios = []
    for row in MODEL_FIT:
        doc = load(row.path, results)
        ens, mlp, peer = doc["ensemble"], doc["mlp_ensemble"], doc["physics"]
        like = doc["ensemble_vs_physics_like_for_like"]
        ratio = float(doc["ensemble_vs_physics"])
        if row.buffer == "training":
            ratios.append((ratio, like["at_commanded_state"], like["at_predicted_state"], ens["coverage_95"]))
        low, high = MODEL_TARGET_COVERAGE
        ok = ratio <= MODEL_TARGET_RATIO and low <= ens["coverage_95"] <= high
        body.append([
            row.id, f"{row.buffer}, {row.seed}", f"{doc['n_train']}/{doc['n_test']}",
            f"{_fix(ens['reward_rmse'], 3)} ({_fix(ens['coverage_95'], 3)})",
            f"{_fix(mlp['reward_rmse'], 3)} ({_fix(mlp['coverage_95'], 3)})",
            f"{_fix(peer['reward_rmse'], 3)} ({_fix(peer['coverage_95'], 3)})", _fix(ratio, 3),
            f"{_fix(like['at_commanded_state'], 3)} / {_fix(like['at_predicted_state'], 3)}",
            _fix(ens["fit_seconds"], 0), load_range([doc]), recorded([doc]),
            "**met**" if ok else "not met",
        ])
    header = ["row", "buffer, seed", "train/test", "agents' model RMSE (coverage)", "MLP ensemble", "physics peer",
              "ratio to peer", "like for like: commanded / predicted", "fit s", "load", "commit / CPU",
              f"ratio <= {MODEL_TARGET_RATIO}, coverage {MODEL_TARGET_COVERAGE[0]}-{MODEL_TARGET_COVERAGE[1]}"]
    medians = [statistics.median(values) for values in zip(*ratios, strict=True)]
    summary = (f"Median over the training buffer's {len(ratios)} seeds: ratio {_fix(medians[0], 3)}, coverage "
               f"{_fix(medians[3], 3)}; like for like {_fix(medians[1], 3)} (commanded) and {_fix(medians[2], 3)} "
               "(predicted).")
    commands = [f"- **M1-M4**: `{_MODEL_CMD.format(seeds='0 1 2 3', buffer='training')}` (from the README)",
                f"- **M5-M6**: `{_MODEL_CMD.format(seeds='0 1', buffer='verification')}` (from the README)"]
    return "\n".join(["", *_table(header, body), "", summary, "", *commands, ""])


def _row(row_id: str) -> LearningRow:
    """A learning row by id, so README.md quotes the same rows as the table."""
    return next(r for r in LEARNING if r.id == row_id)


def render_readme_agents(results: Path = RESULTS) -> str:
    """README.md's sentence on the agents' headline figures, from the same files as the table."""
    naf_a, naf_b = learning_summary(_row("S6"), results), learning_summary(_row("S7"), results)
    sac, trpo = learning_summary(_row("S12"), results), learning_summary(_row("S18"), results)
    compute = learning_summary(_row("S14"), results)
    oracle = load(_row("S6").sources[0].path, results)["oracle_mean_episode_length"]
    threads = _threads(_row("S14"), results)
    text = (
        f"Measured on the noise-free simulator (median over 5 seeds, benchmarks/README.md rows S6, S7, S12, S18): "
        f"NAF2 solves in {_steps(naf_a.median_steps)} real steps on seeds 0-4 and {_steps(naf_b.median_steps)} on "
        f"5-9 (final episode length {_num(naf_a.length)} and {_num(naf_b.length)}), AE-DYNA-SAC in "
        f"{_steps(sac.median_steps)} (length {_num(sac.length)}), ME-TRPO in {_steps(trpo.median_steps)} "
        f"(length {_num(trpo.length)}; measured before its final approach became its default); the time-optimal "
        f"oracle needs {_num(oracle)} steps per episode. AE-DYNA-SAC computes {_num(compute.compute)} s per real "
        f"step at {threads} threads on a quiet machine (row S14)."
    )
    return "\n" + "\n".join(textwrap.wrap(text, width=110, break_on_hyphens=False)) + "\n"


def render_readme_handover(results: Path = RESULTS) -> str:
    """README.md's clause on the hand-over, from the shift files of the table."""
    corrections = 0
    confirmed = 1.0
    trips = []
    for row in SHIFTS:
        summary = shift_summary(row, results)
        trips.append(summary["trips"])
        for name in ("trained-once", "warm-retrain", "cold-retrain"):
            strategy = summary["strategies"][name]
            corrections += int(strategy["corrections"])
            confirmed = min(confirmed, float(strategy["confirmed_true_success_rate"]))
    share = "every one" if confirmed == 1.0 else f"a share of {_rate(confirmed)} at least"
    return (f"with the hand-over {share} of the {corrections} policy corrections of {len(SHIFTS)} recorded "
            f"day and month shifts ({min(trips)}-{max(trips)} trips each) reached a confirmed true target "
            "(benchmarks/README.md, \"Shift\")")


BLOCKS: dict[str, dict[str, Callable[[Path], str]]] = {
    "benchmarks/README.md": {
        "learning": render_learning,
        "corrections": render_corrections,
        "shift": render_shift,
        "service": render_service,
        "cli": render_cli,
        "model": render_model,
    },
    "README.md": {
        "readme-agents": render_readme_agents,
        "readme-handover": render_readme_handover,
    },
}


# ---------------------------------------------------------------- documents

def render_document(text: str, blocks: dict[str, Callable[[Path], str]], results: Path = RESULTS) -> str:
    """A document with each generated block replaced by what the files give; a missing marker is an error."""
    for name, render in blocks.items():
        begin, end = BEGIN.format(name=name), END.format(name=name)
        start = text.find(begin)
        stop = text.find(end, start + len(begin)) if start >= 0 else -1
        if start < 0 or stop < 0:
            raise ResultsError(f"markers of block '{name}' not found")
        text = text[: start + len(begin)] + render(results) + text[stop:]
    return text


def stale_blocks(repo: Path = REPO, results: Path = RESULTS) -> list[str]:
    """'document: block' for every generated block that differs from what the files give."""
    stale = []
    for doc, blocks in BLOCKS.items():
        text = (repo / doc).read_text()
        for name, render in blocks.items():
            if render_document(text, {name: render}, results) != text:
                stale.append(f"{doc}: {name}")
    return stale


def write(repo: Path = REPO, results: Path = RESULTS) -> list[str]:
    """Rewrite the generated blocks in place; returns the documents that changed."""
    changed = []
    for doc, blocks in BLOCKS.items():
        path = repo / doc
        text = path.read_text()
        new = render_document(text, blocks, results)
        if new != text:
            path.write_text(new)
            changed.append(doc)
    return changed


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: --write or --check."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--write", action="store_true", help="rewrite the generated blocks in place")
    mode.add_argument("--check", action="store_true", help="exit 1 if a generated block is stale")
    args = parser.parse_args(argv)
    try:
        if args.write:
            changed = write()
            print("results-table: rewrote " + (", ".join(changed) if changed else "nothing (up to date)"))
            return 0
        stale = stale_blocks()
    except (ResultsError, OSError, KeyError, ValueError) as error:
        print(f"results-table: {error}", file=sys.stderr)
        return 1
    if stale:
        print(f"results-table: stale generated blocks ({'; '.join(stale)}): run python -m benchmarks.results_table "
              "--write", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
