"""Shared fixtures. Tests touch only loopback and the project's own files."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` beside the checkout: the real recordings. Skips, saying so, when absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(
            f"real recordings not found at {SHARED_DATA}: this test replays ../shared/data, "
            "which sits beside the checkout in CI but may be missing in a user's clone"
        )
    return SHARED_DATA
