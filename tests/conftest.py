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
