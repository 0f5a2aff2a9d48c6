"""Config: validation into frozen dataclasses, key paths in errors, directories from systemd."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from acr.daemon.config import load_config, parse_config
from acr.daemon.errors import ConfigError

REPO = Path(__file__).resolve().parent.parent
MINIMAL = {"rig": {"type": "emulated"}}


def cfg(data: dict, tmp_path: Path, env: dict | None = None):
    return parse_config(data, tmp_path / "acr.toml", env or {})


def test_shipped_configs_load(tmp_path):
    sim = load_config(REPO / "config" / "sim.toml", env={})
    assert "demo" in sim.sites
    assert sim.rig["type"] == "emulated"
    assert sim.daemon.socket_path.name == "control.sock"
    hw = load_config(REPO / "config" / "example-hardware.toml", env={})
    assert hw.rig["type"] == "hardware"
    assert hw.daemon.safe_pose               # hardware declares where to go after a crash
    assert set(hw.daemon.safe_pose) == {a["name"] for a in hw.rig["chain"]["axes"]}


def test_defaults_and_units(tmp_path):
    c = cfg({**MINIMAL, "policy": {"method": "i2acr", "stop_translation_mm": 0.25, "stop_rotation_deg": 0.05},
             "daemon": {"safe_pose": {"x_mm": 12.5, "pan_deg": 90}}}, tmp_path)
    assert c.daemon.state_dir == tmp_path / "state" and c.daemon.runtime_dir == tmp_path / "run"
    assert c.policy.stop_translation_m == pytest.approx(0.25e-3)
    assert c.policy.stop_rotation_rad == pytest.approx(math.radians(0.05))
    assert c.policy.max_iterations is None     # the policy's own default
    assert c.daemon.safe_pose == pytest.approx({"x": 0.0125, "pan": math.pi / 2})
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.daemon.queue_inspections = True


def test_systemd_directories_win(tmp_path):
    env = {"STATE_DIRECTORY": "/var/lib/acr", "LOGS_DIRECTORY": "/var/log/acr:/other", "RUNTIME_DIRECTORY": "/run/acr"}
    c = cfg({**MINIMAL, "daemon": {"state_dir": "elsewhere"}}, tmp_path, env)
    assert c.daemon.state_dir == Path("/var/lib/acr")
    assert c.daemon.logs_dir == Path("/var/log/acr")
    assert c.daemon.socket_path == Path("/run/acr/control.sock")


@pytest.mark.parametrize("data, key, words", [
    ({"rig": {"type": "emulated"}, "deamon": {}}, "deamon", "unknown key"),
    ({"rig": {"type": "emulated"}, "daemon": {"queue_inspection": True}}, "daemon.queue_inspection", "unknown key"),
    ({"rig": {"type": "emulated"}, "daemon": {"queue_inspections": 1}}, "daemon.queue_inspections", "expected true or false"),
    ({"rig": {"type": "emulated"}, "daemon": {"max_clients": True}}, "daemon.max_clients", "expected an integer"),
    ({"rig": {"type": "emulated"}, "daemon": {"max_clients": 0}}, "daemon.max_clients", "= 0: must be >= 1"),
    ({"rig": {"type": "emulated"}, "daemon": {"safe_pose": {"x": 0}}}, "daemon.safe_pose.x", "unit"),
    ({"rig": {"type": "emulated"}, "policy": {"method": "i2pe"}}, "policy.method", "not one of"),
    ({"rig": {"type": "emulated"}, "policy": {"method": "5pt-acr", "scale_route": "eq15"}}, "policy.scale_route", "i2acr"),
    ({"rig": {"type": "emulated"}, "policy": {"stop_translation_mm": -1}}, "policy.stop_translation_mm", "[policy] option 'stop_translation_mm' = -1: must be >= 0.001"),
    ({"rig": {"type": "emulated"}, "policy": {"init_translation_mm": [0, 40]}}, "policy.init_translation_mm", "3 numbers"),
    ({"rig": {"type": "emulated"}, "policy": {"method": "5pt-acr", "max_step_mm": 100}}, "policy.max_step_mm", "i2acr"),
    ({"rig": {"type": "emulated"}, "policy": {"max_step_deg": 0}}, "policy.max_step_deg", "must be >= 0.1"),
    ({"rig": {"type": "emulated"}, "recording": {"live_url": "ftp://x"}}, "recording.live_url", "rerun"),
    ({"rig": {"type": "emulated"}, "recording": {"image_max_side": "big"}}, "recording.image_max_side", "= 'big': expected an integer"),
    ({"rig": {"type": "emulated"}, "sites": {"bad name": {}}}, "sites.bad name", "site names"),
    ({"rig": {"type": "emulated"}, "sites": {"a": {"notes": "x"}}}, "sites.a.notes", "[sites.a] option 'notes' = 'x': unknown key"),
    ({"rig": {"type": "emulated"}, "sites": {"a": {"schedule": "monthly; rm -rf"}}}, "sites.a.schedule", "OnCalendar"),
    ({"daemon": {}}, "rig", "missing"),
])
def test_errors_name_the_key_path(tmp_path, data, key, words):
    with pytest.raises(ConfigError) as e:
        cfg(data, tmp_path)
    assert e.value.key == key
    assert words in str(e.value)
    assert "\n" not in str(e.value)


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[daemon\nx = 1\n")
    with pytest.raises(ConfigError, match=r"\(syntax\)"):
        load_config(bad)


def test_socket_path_too_long(tmp_path):
    with pytest.raises(ConfigError, match="107 bytes"):
        cfg({**MINIMAL, "daemon": {"runtime_dir": "/tmp/" + "x" * 120}}, tmp_path)


def test_max_step_reaches_the_policy(tmp_path):
    """[policy] max_step_mm / max_step_deg (issue 9: no wild moves) become the i2ACR policy's bound."""
    from acr.estimation.policies import make_policy

    c = cfg({**MINIMAL, "policy": {"max_step_mm": 80.0, "max_step_deg": 4.0}}, tmp_path)
    p = make_policy(c.policy)
    assert p.config.max_step_m == pytest.approx(0.08)
    assert p.config.max_step_rad == pytest.approx(math.radians(4.0))
    assert make_policy(cfg(MINIMAL, tmp_path).policy).config.max_step_m == pytest.approx(0.15)
