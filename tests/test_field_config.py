"""Configs a field engineer can trust (issue 19): every config the repo ships passes
`acr config check`; the check refuses a schedule that never fires, absurd speeds and chain limits
wider than the drive's travel, naming the key; a typo gets the nearest key suggested."""
from __future__ import annotations

import copy
import shutil
import tomllib
from pathlib import Path

import pytest

from acr.daemon.cli import main
from acr.daemon.composition import check_rig
from acr.daemon.config import parse_config
from acr.daemon.errors import ConfigError
from acr.drivers.errors import DriverConfigError

REPO = Path(__file__).resolve().parent.parent
SHIPPED = sorted((REPO / "config").glob("*.toml"))
HARDWARE = REPO / "config" / "example-hardware.toml"


def _hardware_rig() -> dict:
    with open(HARDWARE, "rb") as f:
        return tomllib.load(f)["rig"]


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_every_shipped_config_passes_config_check(path, capsys):
    assert len(SHIPPED) >= 2
    assert main(["config", "check", str(path)]) == 0, capsys.readouterr().err     # old: example-hardware 78
    assert "valid" in capsys.readouterr().out


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="needs systemd-analyze")
@pytest.mark.parametrize("schedule", ["*-02-30 10:00", "2020-01-01 10:00"])
def test_a_schedule_that_never_fires_is_refused(tmp_path, schedule):
    with pytest.raises(ConfigError) as e:
        parse_config({"rig": {"type": "emulated"}, "sites": {"north": {"schedule": schedule}}}, tmp_path / "a.toml",
                     env={})
    assert "[sites.north] option 'schedule'" in str(e.value) and "never fires" in str(e.value)
    ok = parse_config({"rig": {"type": "emulated"}, "sites": {"north": {"schedule": "Mon *-*-1..7 10:00"}}},
                      tmp_path / "a.toml", env={})
    assert ok.sites["north"].schedule == "Mon *-*-1..7 10:00"


@pytest.mark.parametrize("axis, key, value", [("x", "speed_mm_s", 25000), ("yaw", "speed_deg_s", 600),
                                              ("x", "homing_speed_mm_s", 900)])
def test_absurd_speeds_are_refused_with_the_key(axis, key, value):
    rig = _hardware_rig()
    check_rig(copy.deepcopy(rig), base_dir=HARDWARE.parent)            # as shipped: fine
    rig["axes"][axis][key] = value
    with pytest.raises(DriverConfigError) as e:
        check_rig(rig, base_dir=HARDWARE.parent)
    assert f"[rig.axes.{axis}] option '{key}' = {value}" in str(e.value) and "unit slip" in str(e.value)


def test_chain_limits_wider_than_the_drives_travel_are_refused():
    rig = _hardware_rig()
    x = next(a for a in rig["chain"]["axes"] if a["name"] == "x")
    x["limits_mm"] = [-250, 200]                                        # the drive travels -200..200
    with pytest.raises(DriverConfigError) as e:
        check_rig(rig, base_dir=HARDWARE.parent)
    msg = str(e.value)
    assert "[rig.axes.x]" in msg and "limits_mm [-250, 200] are wider than the drive's travel [-200, 200] mm" in msg


@pytest.mark.parametrize("data, expect", [
    ({"rig": {"type": "emulated"}, "daemon": {"queue_inspection": True}},
     "unknown key 'queue_inspection' (did you mean 'queue_inspections'?"),
    ({"rig": {"type": "emulated"}, "recording": {"image_max_size": 640}},
     "unknown key 'image_max_size' (did you mean 'image_max_side'?"),
    ({"rig": {"type": "emulated"}, "retention": {"zzz": 1}}, "unknown key 'zzz' (known here:"),
])
def test_a_typo_is_an_unknown_key_with_the_nearest_suggested(tmp_path, data, expect):
    with pytest.raises(ConfigError) as e:
        parse_config(data, tmp_path / "a.toml", env={})
    assert expect in str(e.value)
