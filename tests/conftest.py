from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED_DATA = REPO.parent / "shared" / "data"
GOLDEN = REPO / "formats" / "samples"


@pytest.fixture
def shared_data() -> Path:
    """The real logs in ../shared/data; tests that need them skip when a clone lacks them."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not present at {SHARED_DATA} (only in the development checkout)")
    return SHARED_DATA


@pytest.fixture
def golden() -> Path:
    return GOLDEN
