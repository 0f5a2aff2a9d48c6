"""One schedule source (issue 19): the config's per-site schedule becomes each site's timer
drop-in (`acr config timers`), sites on the same schedule are staggered, and a busy rig queues
the next site (`acr inspect --queue`, which the inspection unit uses)."""
from __future__ import annotations

import json
import shutil
import subprocess

import pytest

from test_control import _wait, daemon_env  # noqa: F401 (fixture)

from acr.daemon.cli import main
from acr.daemon.schedule import STAGGER_MIN, staggered

CONFIG = """[rig]
type = "emulated"
[sites.north]
schedule = "Mon *-*-1..7 10:00"
[sites.apse]
schedule = "Mon *-*-1..7 10:00"
[sites.crypt]
schedule = "*-*-15 09:30"
[sites.tower]
note = "on demand"
"""


def test_the_configs_schedules_become_staggered_timer_dropins(tmp_path, capsys):
    cfg = tmp_path / "acr.toml"
    cfg.write_text(CONFIG)
    units = tmp_path / "system"
    assert main(["config", "timers", str(cfg), "--out", str(units), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    got = {t["site"]: t["on_calendar"] for t in doc["timers"]}
    # apse and north share a schedule: apse (first by name) at 10:00, north 20 min later
    assert got == {"apse": "Mon *-*-1..7 10:00", "north": f"Mon *-*-1..7 10:{STAGGER_MIN:02d}", "crypt": "*-*-15 09:30"}
    assert doc["unscheduled"] == ["tower"]
    text = (units / "acr-inspect@north.timer.d" / "schedule.conf").read_text()
    lines = [ln for ln in text.splitlines() if not ln.startswith("#")]
    assert lines == ["[Timer]", "OnCalendar=", "OnCalendar=Mon *-*-1..7 10:20", "RandomizedDelaySec=0"]
    assert not (units / "acr-inspect@tower.timer.d").exists()
    if shutil.which("systemd-analyze"):
        for expr in got.values():                        # systemd reads each as a schedule that fires
            r = subprocess.run(["systemd-analyze", "calendar", expr], capture_output=True, text=True, timeout=30)
            assert r.returncode == 0 and "Next elapse: never" not in r.stdout, r.stdout


def test_stagger_moves_only_a_plain_time_of_day_within_the_day():
    assert staggered("*-*-01 10:00:00", 40) == ("*-*-01 10:40:00", "")
    assert staggered("*-*-01 23:50", 20)[1].startswith("not staggered")
    assert staggered("monthly", 20) == ("monthly", "not staggered: the schedule has no plain HH:MM time of day")


def test_a_scheduled_inspection_queues_behind_a_running_one(daemon_env):
    d, client, rig, gate = daemon_env({"queue_inspections": False})
    assert _wait(client, client.request("reference_capture", site="wall")["job_id"])["status"] == "done"
    gate.proceed.clear()
    first = client.request("inspect", site="wall")["job_id"]
    assert gate.at_iteration.wait(10)
    from acr.daemon.control import ReplyError

    with pytest.raises(ReplyError) as e:                  # an operator's plain inspect is refused as before
        client.request("inspect", site="wall")
    assert e.value.kind == "busy"
    second = client.request("inspect", site="wall", queue=True)   # what the timer's unit sends
    assert second["status"] == "queued"
    gate.proceed.set()
    assert _wait(client, first)["status"] == "done"
    assert _wait(client, second["job_id"], timeout=30)["result"]["outcome"] == "converged"
