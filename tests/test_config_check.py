"""`acr config check FILE`: the whole config validated as the daemon reads it, no hardware
opened, no directory created."""
from __future__ import annotations

import json
import re
from pathlib import Path

from acr.daemon import exit_codes
from acr.daemon.cli import main

REPO = Path(__file__).resolve().parents[1]


def _hardware_config(tmp_path: Path, **replace: str) -> Path:
    """config/example-hardware.toml with its directories and hot folder under tmp_path."""
    text = (REPO / "config" / "example-hardware.toml").read_text()
    (tmp_path / "incoming").mkdir()
    text = text.replace('"/var/lib/acr/incoming"', f'"{tmp_path / "incoming"}"')
    for d in ("/var/lib/acr", "/var/log/acr", "/run/acr"):
        text = text.replace(f'"{d}"', f'"{tmp_path / "never" / d.strip("/")}"')
    for old, new in replace.items():
        assert old in text
        text = text.replace(old, new)
    (tmp_path / "K.example.json").write_text((REPO / "config" / "K.example.json").read_text())
    path = tmp_path / "acr.toml"
    path.write_text(text)
    return path


def test_hardware_config_checked_without_devices(tmp_path, capsys):
    # the CAN channel, Modbus hosts and /dev/ttyACM0 of the example do not exist here: a check
    # that opened anything would fail
    cfg = _hardware_config(tmp_path)
    assert main(["config", "check", str(cfg), "--json"]) == exit_codes.OK
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] and out["rig"]["type"] == "hardware" and out["sites"] == ["east-wall", "north-portal"]
    assert not (tmp_path / "never").exists()                      # nothing created
    assert all(not d["exists"] for d in out["directories"].values())


def test_every_section_is_checked(tmp_path, capsys):
    cases = {
        ('speed_mm_s = 25', 'speed_mm_s = -25'): "speed_mm_s",                     # an axis driver option
        ('driver = "cia402"', 'driver = "cia403"'): "cia403",
        ('baud = 115200', 'baud = 115200\nparity = "E"'): "parity",                # unknown trigger key
        ('max_iterations = 10', 'max_iterations = 0'): "max_iterations",           # [policy]
        ('poll_ms = 50', 'poll_ms = 50\nfps = 30'): "fps",                         # the camera source
        ('intrinsics = "K.example.json"', 'intrinsics = "missing.json"'): "missing.json",
    }
    for i, ((old, new), word) in enumerate(cases.items()):
        d = tmp_path / str(i)
        d.mkdir()
        assert main(["config", "check", str(_hardware_config(d, **{old: new}))]) == exit_codes.CONFIG, word
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and word in err, (word, err)


def test_sim_config_and_scene(tmp_path, capsys):
    text = (REPO / "config" / "sim.toml").read_text()
    text = re.sub(r'(state_dir|logs_dir|runtime_dir) = "[^"]*"', lambda m: f'{m[1]} = "{tmp_path / "d" / m[1]}"', text)
    cfg = tmp_path / "sim.toml"
    cfg.write_text(text)
    assert main(["config", "check", str(cfg)]) == exit_codes.OK
    assert "valid" in capsys.readouterr().out and not (tmp_path / "d").exists()
    cfg.write_text(text.replace('scene = "ci_small"', 'scene = "no_such_scene"'))
    assert main(["config", "check", str(cfg)]) == exit_codes.CONFIG
    assert "no_such_scene" in capsys.readouterr().err
