"""The disk of a rig left alone for a year (issue 19): a total size cap on recordings, a site's
own keep_days, a free-space guard that refuses a job it could not record (kind 'disk', exit 8),
and the disk figures in `acr status`."""
from __future__ import annotations

import os
import shutil
import threading

import pytest

from test_control import Gate, PointRig, _procedures, _wait, _wait_idle
from test_retention import NOW, _stored

from acr.daemon import exit_codes
from acr.daemon.commands.service import disk_line
from acr.daemon.config import RetentionSection, parse_config
from acr.daemon.control import ControlClient, ReplyError
from acr.daemon.errors import FreeSpaceError
from acr.daemon.faults import exit_code_for
from acr.daemon.retention import DAY_S, MB, apply_retention, check_free_space
from acr.daemon.service import Daemon


def _recording(logs, name: str, size: int, age_days: float):
    p = logs / name
    p.write_bytes(b"\0" * size)
    os.utime(p, (NOW - age_days * DAY_S,) * 2)
    return p


def test_size_cap_deletes_the_oldest_inspection_recordings_first(tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    store, _, _ = _stored(tmp_path / "s", n=1)            # a store with a site; its files are elsewhere
    for i in range(6):                                     # 6 x 1 MB, i = 0 oldest
        _recording(logs, f"wall-inspection-{i}.rrd", MB, 60 - i)
    _recording(logs, "apse-inspection-0.rrd", MB, 100)     # apse's only (and so newest) one: kept
    _recording(logs, "wall-reference-0.rrd", 2 * MB, 400)  # references are never deleted
    report = apply_retention(store, logs, RetentionSection(keep_days=0, keep_min_results=1, max_recordings_mb=6),
                             now=NOW)
    # 9 MB over a 6 MB cap: wall's three oldest go; apse's newest and the reference stay
    assert sorted(p.name for p in report.recordings) == [f"wall-inspection-{i}.rrd" for i in range(3)]
    assert sum(p.stat().st_size for p in logs.glob("*.rrd")) == 6 * MB
    assert (logs / "apse-inspection-0.rrd").exists() and (logs / "wall-reference-0.rrd").exists()


def test_cap_below_what_must_stay_keeps_each_sites_newest(tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    store, _, _ = _stored(tmp_path / "s", n=1)
    for i in range(3):
        _recording(logs, f"wall-inspection-{i}.rrd", MB, 10 - i)
    report = apply_retention(store, logs, RetentionSection(0, 1, max_recordings_mb=1), now=NOW)
    assert sorted(p.name for p in report.recordings) == ["wall-inspection-0.rrd", "wall-inspection-1.rrd"]
    assert [p.name for p in logs.glob("*.rrd")] == ["wall-inspection-2.rrd"]


def test_a_sites_own_keep_days_overrides_the_global_rule(tmp_path):
    store, logs, ids = _stored(tmp_path, n=20)             # site wall, monthly results
    cfg = parse_config({"rig": {"type": "test"}, "sites": {"wall": {"keep_days": 90}, "apse": {}}},
                       tmp_path / "acr.toml", env={})
    assert cfg.sites["wall"].keep_days == 90 and cfg.sites["apse"].keep_days is None
    report = apply_retention(store, logs, RetentionSection(keep_days=0, keep_min_results=1), now=NOW,
                             sites=cfg.sites)
    # wall keeps 90 days: results i = 0..3 (0-90 days old) stay, 4..19 go (global keep_days 0 alone keeps all)
    assert sorted(report.results) == sorted(f"wall/{ids[i]}" for i in range(4, 20))
    assert "wall-inspection-orphan-new.rrd" in {p.name for p in logs.iterdir()}


def test_free_space_guard_names_the_folder_and_maps_to_exit_8(tmp_path):
    free_mb = shutil.disk_usage(tmp_path).free / MB
    check_free_space({"logs": tmp_path}, int(free_mb / 2))           # enough: passes
    check_free_space({"logs": tmp_path}, 0)                          # off
    with pytest.raises(FreeSpaceError) as e:
        check_free_space({"logs": tmp_path}, int(free_mb * 2) + 1)
    assert str(tmp_path) in e.value.message and "min_free_mb" in e.value.message
    assert exit_code_for(e.value) == (exit_codes.FAILED, "disk")


@pytest.fixture
def guarded_daemon(tmp_path):
    started = []

    def start(min_free_mb: int):
        data = {"rig": {"type": "test"}, "sites": {"wall": {"note": "n"}}, "daemon": {"client_timeout_s": 2.0},
                "recording": {"min_free_mb": min_free_mb}, "retention": {"max_recordings_mb": 50}}
        cfg = parse_config(data, tmp_path / "acr.toml", env={})
        d = Daemon(cfg, procedures=_procedures(PointRig(), Gate()))
        t = threading.Thread(target=d.run, daemon=True)
        t.start()
        started.append((d, t))
        return d, _wait_idle(ControlClient(cfg.daemon.socket_path, timeout=10))

    yield start
    for d, t in started:
        d.request_stop("test end")
        t.join(10)


def test_daemon_refuses_a_job_it_could_not_record_and_status_shows_the_disk(tmp_path, guarded_daemon):
    huge = int(shutil.disk_usage(tmp_path).free / MB * 4) + 1000
    d, client = guarded_daemon(huge)
    with pytest.raises(ReplyError) as e:
        client.request("reference_capture", site="wall")
    assert e.value.kind == "disk" and "min_free_mb" in e.value.message
    assert exit_code_for(e.value)[0] == exit_codes.FAILED
    st = client.request("status")
    assert st["state"] == "idle" and st["last_job"] is None          # nothing was started
    disk = st["disk"]
    assert disk["min_free_mb"] == huge and disk["max_recordings_mb"] == 50
    assert disk["logs"]["free_mb"] > 0 and disk["logs"]["path"] == str(d.config.daemon.logs_dir)
    assert disk["recordings"] == {"count": 0, "size_mb": 0.0}
    line = disk_line(disk)
    assert line.startswith("disk: logs ") and "cap 50 MB" in line and f"below {huge} MB" in line


def test_daemon_with_room_runs_the_job(tmp_path, guarded_daemon):
    d, client = guarded_daemon(1)
    assert _wait(client, client.request("reference_capture", site="wall")["job_id"])["status"] == "done"
