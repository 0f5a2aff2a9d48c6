"""The repository documents itself: the config reference is generated from the validator and
current, and nothing points at files a clone does not have."""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

from acr.daemon import config_doc
from acr.daemon.config_schema import SCHEMA

REPO = Path(__file__).resolve().parent.parent
# Files a user of a clone does not have (the workshop's paper, notes and style guide, this machine).
OUTSIDE = re.compile(r"shared/paper|\bNOTES\.md|\bSTYLE\.md|/work/")


def test_config_reference_is_generated_and_current():
    options = config_doc.collect()
    keys = [o.key for o in options]
    assert len(keys) == len(set(keys)) and len(keys) >= 40
    assert keys == [o.key for o in SCHEMA], "the validator reads the schema's options (tests/test_config_schema.py)"
    assert all(o.doc for o in SCHEMA), "every option has its meaning"
    assert {"daemon.max_clients", "retention.keep_days", "policy.method", "estimation.features.max_features",
            "sites.NAME.schedule"} <= set(keys)
    by_key = {o.key: o for o in options}
    assert by_key["daemon.max_clients"].constraint == ">= 1, <= 64" and by_key["daemon.max_clients"].default == 8
    assert (REPO / "docs" / "CONFIG.md").read_text() == config_doc.render(), \
        "docs/CONFIG.md is out of date: run python -m acr.daemon.config_doc"
    assert config_doc.main(["--check"]) == 0


def test_no_path_outside_the_repository():
    tracked = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True).stdout.split()
    hits = []
    for name in tracked:
        if not name.endswith((".py", ".md", ".toml", ".service", ".timer", ".json", ".txt")) or \
                name == "tests/test_docs.py":
            continue
        path = REPO / name
        if not path.is_file():
            continue
        for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if OUTSIDE.search(line) and "src/shared/seccomp" not in line:
                hits.append(f"{name}:{n}: {line.strip()[:100]}")
    assert hits == []


def test_method_and_data_docs_cite_their_sources():
    method = (REPO / "docs" / "METHOD.md").read_text()
    data = (REPO / "docs" / "DATA.md").read_text()
    assert "Tian" in method and "flybirdtian/FGCD-Dataset" in method and "ICCV 2015" in method
    assert "flybirdtian/FGCD-Dataset" in data and "ACR_FGCD_DIR" in data
    # the section titles code comments cite exist
    for title in ("Frames and the hand motion", "Where the accuracy is lost", "Coarse pose first, then guided matching",
                  "PnP on the reference's metric geometry"):
        assert f"## {title}" in method
