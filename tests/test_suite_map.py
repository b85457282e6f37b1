"""Nothing the suite proved at the reference commit was dropped: tests/suite_map.json maps every test
id collected there to the tests that prove it now, both ways, with every number each one asserted."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import COLLECTED
from tests.suite_map import (
    REPO,
    all_asserted_numbers,
    collected_ids,
    function_of,
    load_map,
    missing_numbers,
    retirement_problems,
)

SKIP_SITE = re.compile(r"pytest\.skip\(|skipif\(|importorskip\(|mark\.skip\b")


@pytest.fixture(scope="module")
def collected(request: pytest.FixtureRequest) -> Iterator[set[str]]:
    """The whole suite's ids: this session's own collection when it collected the whole suite (the README's
    command, with or without -m/-k), else a collection of its own in a subprocess."""
    config = request.config
    whole = [Path(arg).resolve() for arg in config.args] == [REPO / "tests"]
    yield set(config.stash[COLLECTED]) if whole and COLLECTED in config.stash else set(collected_ids())


@pytest.mark.slow
def test_every_reference_test_is_proved_by_tests_that_exist_now(collected: set[str]) -> None:
    suite_map = load_map()
    tests: dict[str, list[str]] = suite_map["tests"]  # type: ignore[assignment]
    gone = sorted({new for targets in tests.values() for new in targets} - collected)
    assert retirement_problems(suite_map, collected) == [] and gone == []


def test_every_test_now_is_in_the_map(collected: set[str]) -> None:
    suite_map = load_map()
    proving = {new for targets in suite_map["tests"].values() for new in targets}  # type: ignore[attr-defined]
    added = set(suite_map["added"])  # type: ignore[arg-type]
    assert sorted(collected - proving - added) == []
    assert sorted(added - collected) == []


def test_no_number_a_reference_test_asserted_went_missing() -> None:
    suite_map = load_map()
    reference: dict[str, list[float]] = suite_map["asserted_numbers"]  # type: ignore[assignment]
    now = all_asserted_numbers(REPO)
    proved_by: dict[str, set[str]] = {}
    for old, targets in suite_map["tests"].items():  # type: ignore[attr-defined]
        proved_by.setdefault(function_of(old), set()).update(function_of(t) for t in targets)
    retired = {function_of(old) for old in suite_map.get("retired", {})}  # type: ignore[attr-defined]
    missing = {}
    for function, numbers in reference.items():
        if function in retired and not proved_by.get(function):  # what it asserted was about the removed thing
            continue
        present = [n for f in sorted(proved_by.get(function, ())) for n in now.get(f, [])]
        if lost := missing_numbers(numbers, present):
            missing[function] = lost
    assert missing == {}


def test_no_more_places_that_skip_than_at_the_reference() -> None:
    sites = sum(len(SKIP_SITE.findall(path.read_text())) for path in (REPO / "tests").rglob("test_*.py"))
    assert sites <= load_map()["skip_sites"]  # type: ignore[operator]


def test_the_number_check_sees_a_lowered_threshold() -> None:
    assert missing_numbers([0.3, 0.1, 20.0], [0.1, 20.0, 0.25]) == [0.3]
    assert missing_numbers([1.0, 1.0], [1.0]) == [1.0]
    assert missing_numbers([2.0], [2.0, 5.0]) == []


def test_a_retired_test_needs_its_decision_page_and_for_an_option_a_test_that_refuses_it() -> None:
    page = "benchmarks/decisions/003-naf2-second-tuning-round.md"
    refuses = "tests/test_naf.py::test_removed_options_load_at_their_kept_value_and_are_refused_otherwise"
    old = "tests/test_naf.py::test_n_step_rows"
    entry = {"why": "n-step targets were rejected", "decision": page, "option": "n_step", "refused_by": refuses}

    def problems(tests: dict[str, list[str]], retired: dict[str, dict[str, str]], collected: set[str]) -> list[str]:
        return retirement_problems({"tests": tests, "retired": retired}, collected)

    assert problems({old: []}, {old: entry}, {refuses}) == []
    assert problems({old: []}, {old: {k: v for k, v in entry.items() if k not in ("option", "refused_by")}},
                    set()) == []  # a rule, not an option: the decision page is enough
    assert problems({old: []}, {}, {refuses}) == [f"{old}: maps to no test and is not retired"]
    assert problems({old: []}, {old: entry | {"decision": "benchmarks/decisions/999-none.md"}}, {refuses}) == [
        f"{old}: no decision page at 'benchmarks/decisions/999-none.md'"]
    assert problems({old: []}, {old: entry | {"why": ""}}, {refuses}) == [f"{old}: retired without a why"]
    assert problems({old: []}, {old: entry}, set()) == [
        f"{old}: the test refusing 'n_step' ({refuses!r}) is not collected"]
    assert problems({old: []}, {old: entry | {"option": "no_such_option"}}, {refuses}) == [
        f"{old}: {refuses} does not name 'no_such_option'"]
    assert problems({old: [refuses]}, {old: entry}, {refuses}) == [f"{old}: retired but still mapped to {[refuses]}"]
    assert problems({}, {old: entry}, {refuses}) == [f"{old}: retired but not a reference test"]
