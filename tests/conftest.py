"""Shared test fixtures. Tests use only loopback addresses and virtual buses."""
from __future__ import annotations

import logging
import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared"
FGCD = Path(os.environ.get("ACR_FGCD_DIR") or SHARED / "data" / "fgcd-dev")   # docs/DATA.md


@pytest.fixture(autouse=True)
def restore_logging():
    """Each test leaves the root logger as it found it: `acr` commands run in-process point a
    handler at pytest's captured stderr, which is closed after the test (and a daemon thread of a
    later test logging to it prints "I/O operation on closed file")."""
    from acr.daemon.journal import LIBRARY_LOGGERS
    root = logging.getLogger()
    saved = (list(root.handlers), root.level, {n: logging.getLogger(n).level for n in LIBRARY_LOGGERS})
    yield
    for h in list(root.handlers):
        root.removeHandler(h)
    for h in saved[0]:
        root.addHandler(h)
    root.setLevel(saved[1])
    for n, lvl in saved[2].items():
        logging.getLogger(n).setLevel(lvl)


@pytest.fixture
def fgcd_dir() -> Path:
    if not FGCD.is_dir():
        pytest.skip(f"real test images not present at {FGCD}")
    return FGCD
