"""What the suite proved at a reference commit, and where it is proved now.

`tests/suite_map.json` maps every test id collected at the reference commit to the test ids that
prove the same now, lists tests added since, and keeps the numbers each reference test asserted
(the constants inside its `assert` statements). tests/test_suite_map.py checks the map both ways
and that no asserted number went missing. Regenerate the reference half only from the reference
commit: `python -m tests.suite_map --thresholds-of <checkout of it>`.
"""

from __future__ import annotations

import argparse
import ast
import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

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
