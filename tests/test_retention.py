"""Retention of old results and inspection recordings ([retention], daemon/retention.py)."""
from __future__ import annotations

import os

import pytest

from acr.daemon.config import RetentionSection, parse_config
from acr.daemon.errors import ConfigError
from acr.daemon.records import InspectionResult, Outcome
from acr.daemon.retention import DAY_S, apply_retention
from acr.daemon.store import ReferenceStore

NOW = 1_800_000_000.0


def _stored(tmp_path, n=20, step_days=30):
    """n monthly results of site wall (i = 0 newest), each with its recording, plus files
    no result names: an old and a new orphan inspection recording and an old reference recording."""
    store = ReferenceStore(tmp_path / "store")
    logs = tmp_path / "logs"
    logs.mkdir()
    ids = {}
    for i in reversed(range(n)):                                    # stored oldest first
        started = NOW - i * step_days * DAY_S
        rec = logs / f"wall-inspection-{i:02d}.rrd"
        rec.write_bytes(b"rrd")
        os.utime(rec, (started, started))
        res = InspectionResult("wall", "i2acr", Outcome.CONVERGED, "stop rule", 2, 0.3, (), {}, None,
                               0.0, 0.0, 10.0, started, recording=str(rec))
        ids[i] = store.save_result("wall", res)
    for name, age_days in (("wall-inspection-orphan-old.rrd", 500), ("wall-inspection-orphan-new.rrd", 10),
                           ("wall-reference-old.rrd", 900)):
        p = logs / name
        p.write_bytes(b"rrd")
        os.utime(p, (NOW - age_days * DAY_S,) * 2)
    return store, logs, ids


def test_old_results_and_recordings_go_the_newest_per_site_stay(tmp_path):
    store, logs, ids = _stored(tmp_path)
    report = apply_retention(store, logs, RetentionSection(keep_days=365, keep_min_results=12), now=NOW)
    # by hand: i = 0..11 are the newest 12; i = 12 is 360 days old (kept); i = 13..19 are 390..570 days old
    assert sorted(report.results) == sorted(f"wall/{ids[i]}" for i in range(13, 20))
    assert [r.id for r in store.results("wall")] == [ids[i] for i in reversed(range(13))]
    gone = {p.name for p in report.recordings}
    assert gone == {f"wall-inspection-{i:02d}.rrd" for i in range(13, 20)} | {"wall-inspection-orphan-old.rrd"}
    left = {p.name for p in logs.iterdir()}
    assert left == {f"wall-inspection-{i:02d}.rrd" for i in range(13)} | {
        "wall-inspection-orphan-new.rrd", "wall-reference-old.rrd"}
    again = apply_retention(store, logs, RetentionSection(keep_days=365, keep_min_results=12), now=NOW)
    assert again.results == () and again.recordings == ()


def test_keep_min_results_protects_old_results_and_keep_days_0_keeps_all(tmp_path):
    store, logs, ids = _stored(tmp_path, n=5, step_days=400)        # every result but the newest is old
    assert apply_retention(store, logs, RetentionSection(keep_days=0, keep_min_results=1), now=NOW).results == ()
    report = apply_retention(store, logs, RetentionSection(keep_days=30, keep_min_results=3), now=NOW)
    assert sorted(report.results) == sorted(f"wall/{ids[i]}" for i in (3, 4))
    assert (logs / "wall-inspection-02.rrd").exists() and not (logs / "wall-inspection-03.rrd").exists()


def test_retention_config_keys(tmp_path):
    cfg = parse_config({"rig": {"type": "test"}, "retention": {"keep_days": 400, "keep_min_results": 24}},
                       tmp_path / "acr.toml", env={})
    assert cfg.retention == RetentionSection(keep_days=400, keep_min_results=24)
    assert parse_config({"rig": {"type": "test"}}, tmp_path / "acr.toml", env={}).retention.keep_days == 0
    with pytest.raises(ConfigError, match="keep_days"):
        parse_config({"rig": {"type": "test"}, "retention": {"keep_days": -1}}, tmp_path / "acr.toml", env={})
    with pytest.raises(ConfigError, match="keep_weeks"):
        parse_config({"rig": {"type": "test"}, "retention": {"keep_weeks": 3}}, tmp_path / "acr.toml", env={})
