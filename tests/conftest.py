"""Shared test fixtures. Tests use only loopback addresses and virtual buses."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared"
FGCD = Path(os.environ.get("ACR_FGCD_DIR") or SHARED / "data" / "fgcd-dev")   # docs/DATA.md


@pytest.fixture
def fgcd_dir() -> Path:
    if not FGCD.is_dir():
        pytest.skip(f"real test images not present at {FGCD}")
    return FGCD
