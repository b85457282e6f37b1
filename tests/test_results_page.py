"""The benchmarks page is generated from the result files, stays short, and links only to files that exist."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from benchmarks import results_table as rt

REPO = Path(__file__).resolve().parent.parent
PAGE = REPO / "benchmarks" / "README.md"
DECISIONS = REPO / "benchmarks" / "decisions"
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
RESULT_PATH = re.compile(r"`(benchmarks/results/[^`\s*{}$]+)`")


def test_generated_blocks_equal_what_the_result_files_give() -> None:
    for doc, blocks in rt.BLOCKS.items():
        text = (REPO / doc).read_text()
        assert rt.render_document(text, blocks) == text, f"{doc}: run python -m benchmarks.results_table --write"
    assert rt.stale_blocks() == []


def test_benchmarks_page_is_at_most_250_lines() -> None:
    assert len(PAGE.read_text().splitlines()) <= 250


def test_every_result_file_of_the_tables_exists() -> None:
    missing = [p for p in rt.current_files() if not (rt.RESULTS / p).is_file()]
    assert missing == []


@pytest.mark.parametrize("page", [PAGE, *sorted(DECISIONS.glob("*.md"))], ids=lambda p: p.name)
def test_every_file_link_points_to_an_existing_file(page: Path) -> None:
    text = page.read_text()
    broken = []
    for target in LINK.findall(text):
        if target.startswith(("http://", "https://", "mailto:", "#")):
            continue
        path = (page.parent / target.split("#", 1)[0]).resolve()
        if not path.exists():
            broken.append(target)
    for target in RESULT_PATH.findall(text):  # a results path quoted as code, e.g. in a command line
        if not target.endswith("/") and "/tmp/" not in target and not (REPO / target).exists():
            broken.append(target)
    assert broken == []


def _write_run(folder: Path, name: str, steps: list[int | None], true: list[float]) -> str:
    per_seed = [
        {"seed": seed, "steps_to_solve": s, "final_success_rate": t, "final_measured_success_rate": t - 0.01,
         "final_mean_episode_length": 4.0 + seed, "final_median_machine_time": 10.0 + seed,
         "compute_s_per_real_step": 0.5}
        for seed, (s, t) in enumerate(zip(steps, true, strict=True))
    ]
    doc = {"algo": "naf2", "env": "twin", "torch_threads": 1, "per_seed": per_seed,
           "load_average_before": [[1.0, 1.0, 1.0]] * len(steps), "load_average_after": [[2.5, 2.0, 1.0]] * len(steps),
           "commands": [f"beamtune bench sample-efficiency --algo naf2 --seeds {i} --json /tmp/x{i}.json"
                        for i in range(len(steps))]}
    (folder / name).write_text(json.dumps(doc))
    return name


def test_renderer_counts_solved_seeds_and_takes_the_bench_median(tmp_path: Path) -> None:
    rt.clear_cache()
    try:
        row = rt.LearningRow("T1", "NAF2", "twin",
                             (rt.Source(_write_run(tmp_path, "a.json", [300, None, 100], [1.0, 0.5, 0.9])),),
                             rt.Target(steps=400, true=0.9))
        summary = rt.learning_summary(row, tmp_path)
        assert (summary.solved, summary.n) == (2, 3)
        assert summary.median_steps == 300  # the unsolved seed counts as infinitely slow
        assert (summary.min_steps, summary.max_steps) == (100, None)
        assert summary.true == 0.9 and summary.min_true == 0.5
        assert row.target is not None and row.target.verdict(summary) == "**met**"

        unsolved = rt.LearningRow("T2", "NAF2", "twin",
                                  (rt.Source(_write_run(tmp_path, "b.json", [None, None, 200], [1.0, 1.0, 1.0])),),
                                  rt.Target(steps=400))
        summary = rt.learning_summary(unsolved, tmp_path)
        assert summary.median_steps is None and summary.solved == 1
        assert unsolved.target is not None and unsolved.target.verdict(summary) == "not met: steps"
        assert rt.load_range([rt.load("b.json", tmp_path)]) == "1.0-2.5"
        command = rt.source_command(unsolved.sources[0], tmp_path)
        assert command is not None and "--seeds $s" in command
        assert "merge_seed_runs benchmarks/results/b.json" in command
    finally:
        rt.clear_cache()
