"""Shared test fixtures: repository paths and the optional reference data."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
REFDATA = SHARED / "reference-data" / "energy-planning-paper" / "data"
MISSIONS = REPO / "missions"


@pytest.fixture
def refdata() -> Path:
    """The authors' reference data; the test is skipped when ../shared is absent."""
    if not REFDATA.is_dir():
        pytest.skip("../shared/reference-data is not present")
    return REFDATA
