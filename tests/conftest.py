"""Shared fixtures."""

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FERMI_DATA = REPO / "data" / "fermi2020"


@pytest.fixture
def fermi_training_buffer() -> Path:
    return FERMI_DATA / "naf2_double_q_training_buffer.pkl"


@pytest.fixture
def fermi_verification_buffer() -> Path:
    return FERMI_DATA / "naf2_double_q_verification_buffer.pkl"


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config, items: list[pytest.Item]) -> None:
    """Keep every collected id before `-m`/`-k` deselect any: tests/test_suite_map.py checks the map against
    the whole suite without collecting it a second time in a subprocess (~15 s of CPU)."""
    config.stash[COLLECTED] = [item.nodeid for item in items]


COLLECTED = pytest.StashKey[list[str]]()
