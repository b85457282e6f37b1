"""What the suite proved at a reference commit, and where it is proved now.

`tests/suite_map.json` maps every test id collected at the reference commit to the test ids that
prove the same now, lists tests added since, and keeps the numbers each reference test asserted
(the constants inside its `assert` statements). A reference test that only tested something since
removed (an option whose experiment was rejected) is `retired`: it maps to no test, and its entry
names why, the decision page that keeps the figures and, for an option, the test that shows the
option is now refused. tests/test_suite_map.py checks the map both ways and that no asserted number
went missing (a retired test's numbers excepted). Regenerate the reference half only from the reference
commit: `python -m tests.suite_map --thresholds-of <checkout of it>`.
"""

from __future__ import annotations

import argparse
import ast
import json
import re
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
MAP = Path(__file__).with_name("suite_map.json")


def all_asserted_numbers(root: Path) -> dict[str, list[float]]:
    """`asserted_numbers` of every test file under `root`/tests."""
    found: dict[str, list[float]] = {}
    for path in sorted((root / "tests").rglob("test_*.py")):
        found.update(asserted_numbers(path, path.relative_to(root).as_posix()))
    return found


def asserted_numbers(path: Path, rel: str) -> dict[str, list[float]]:
    """Per test function of a file ('tests/x.py::test_f'), the numeric constants of its asserts, sorted.

    Numbers inside nested helper functions and in `pytest.approx(...)` within an assert count; a
    number used elsewhere in the body (a budget, a seed) does not."""
    tree = ast.parse(path.read_text())
    out: dict[str, list[float]] = {}
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.name.startswith("test"):
            numbers: list[float] = []
            for sub in ast.walk(node):
                if isinstance(sub, ast.Assert):
                    numbers.extend(
                        float(c.value) for c in ast.walk(sub.test)
                        if isinstance(c, ast.Constant) and isinstance(c.value, int | float)
                        and not isinstance(c.value, bool)
                    )
            out[f"{rel}::{node.name}"] = sorted(numbers)
    return out


def collected_ids(root: Path = REPO) -> list[str]:
    """The test ids pytest collects in `root` (a subprocess: the suite's own collection is not disturbed)."""
    out = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider",
                          "-p", "no:xdist"], cwd=root, capture_output=True, text=True, check=True).stdout
    return [line for line in out.splitlines() if "::" in line]


def function_of(test_id: str) -> str:
    """'tests/x.py::test_f[param]' -> 'tests/x.py::test_f'."""
    return test_id.split("[", 1)[0]


def missing_numbers(reference: list[float], now: list[float]) -> list[float]:
    """Numbers the reference asserted that the tests proving it now do not (multiset difference)."""
    return sorted((Counter(reference) - Counter(now)).elements())


def retirement_problems(suite_map: dict[str, Any], collected: set[str], root: Path = REPO) -> list[str]:
    """What stops the map's `retired` entries from being accepted (empty: all are).

    A reference id may map to no test only when it is retired; a retired id must be a reference id that maps to
    none, give a `why`, and name a decision page under benchmarks/decisions/ that exists; one that retires an
    `option` names, in `refused_by`, a test collected now whose body names the option (the test that shows it
    is refused)."""
    tests: dict[str, list[str]] = suite_map["tests"]
    retired: dict[str, dict[str, str]] = suite_map.get("retired", {})
    problems = [f"{old}: maps to no test and is not retired" for old, new in tests.items() if not new and
                old not in retired]
    collected_functions = {function_of(t) for t in collected}
    for old, entry in retired.items():
        if old not in tests:
            problems.append(f"{old}: retired but not a reference test")
        elif tests[old]:
            problems.append(f"{old}: retired but still mapped to {tests[old]}")
        if not entry.get("why"):
            problems.append(f"{old}: retired without a why")
        decision = entry.get("decision", "")
        if not (decision.startswith("benchmarks/decisions/") and (root / decision).is_file()):
            problems.append(f"{old}: no decision page at {decision!r}")
        option = entry.get("option")
        if option is None:
            continue
        refused_by = entry.get("refused_by", "")
        if function_of(refused_by) not in collected_functions:
            problems.append(f"{old}: the test refusing '{option}' ({refused_by!r}) is not collected")
        elif option not in names_in(root, refused_by):
            problems.append(f"{old}: {refused_by} does not name '{option}'")
    return problems


def names_in(root: Path, test_id: str) -> set[str]:
    """The string constants inside the body of test function `test_id` (words of them too)."""
    rel, _, name = function_of(test_id).partition("::")
    path = root / rel
    if not path.is_file():
        return set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.name == name:
            found: set[str] = set()
            for sub in ast.walk(node):
                if isinstance(sub, ast.Constant) and isinstance(sub.value, str):
                    found.add(sub.value)
                    found.update(re.findall(r"\w+", sub.value))
            return found
    return set()


def load_map() -> dict[str, object]:
    return json.loads(MAP.read_text())  # type: ignore[no-any-return]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--thresholds-of", type=Path, help="a checkout of the reference commit")
    args = parser.parse_args()
    if args.thresholds_of:
        print(json.dumps(all_asserted_numbers(args.thresholds_of), indent=1, sort_keys=True))


if __name__ == "__main__":
    main()
