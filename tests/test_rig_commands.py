"""Commissioning through the daemon: `acr rig status|positions|home|jog|move|capture`, `acr trigger ping`.

The emulated rig (real CiA 402 / Modbus / trigger-board drivers against their emulators) runs in
an in-thread daemon; refusals while a job runs use the in-test rig of test_control.py, held
between iterations by its gate.
"""
from __future__ import annotations

import json
import math
import threading

import cv2
import numpy as np
import pytest

from acr.daemon.cli import main
from acr.daemon.config import parse_config
from acr.daemon.control import ControlClient, ReplyError
from acr.daemon.errors import RequestError
from acr.daemon.rig_control import edge_positions, si_values
from acr.daemon.service import Daemon
from acr.drivers.rig import AxisReport
from test_control import Gate, PointRig, _procedures, _wait, _wait_idle, hold_inspection, serve_daemon

LINEAR = {"x": True, "yaw": False}


def test_values_at_the_edge_carry_their_unit():
    assert si_values({"x_mm": 5, "yaw_deg": -1.5}, LINEAR, "t") == pytest.approx(
        {"x": 0.005, "yaw": math.radians(-1.5)})
    assert si_values({"x_m": 0.25, "yaw_rad": 0.1}, LINEAR, "t") == pytest.approx({"x": 0.25, "yaw": 0.1})
    assert edge_positions({"x": 0.0125, "yaw": math.radians(2.0)}, LINEAR) == pytest.approx(
        {"x_mm": 12.5, "yaw_deg": 2.0})
    for bad, words in (({"x_deg": 1}, "x is linear, its unit is mm or m"),
                       ({"yaw_mm": 1}, "yaw is rotary, its unit is deg or rad"),
                       ({"q_mm": 1}, "'q_mm' names no axis"), ({"x_mm": "5"}, "must be a finite number"),
                       ({"x_mm": 1, "x_m": 1}, "axis x given twice"), ({}, "at least one")):
        with pytest.raises(RequestError, match=words):
            si_values(bad, LINEAR, "t")


@pytest.fixture
def emulated(tmp_path):
    yield from serve_daemon({"rig": {"type": "emulated", "scene": "ci_small", "seed": 3}, "sites": {"wall": {}},
                             "recording": {"enabled": False}, "daemon": {"client_timeout_s": 5.0}}, tmp_path)


def test_rig_commands_on_the_emulated_rig(emulated, tmp_path, capsys):
    d, client, sock = emulated
    st = client.request("rig_status")
    axes = {a["name"]: a for a in st["axes"]}
    assert list(axes) == ["x", "y", "z", "yaw", "pitch", "roll"]            # twin/scenes/ci_small.toml
    assert axes["x"]["limits_mm"] == pytest.approx([-200, 200]) and axes["yaw"]["limits_deg"] == pytest.approx([-30, 30])
    assert all(a["enabled"] and not a["fault"] for a in st["axes"])
    assert st["camera"]["width"] == 640 and st["camera"]["hfov_deg"] == pytest.approx(50.0)

    # jog then move, through the CLI; 1 um encoder increments (daemon/emulated_rig.py INCREMENTS_PER_MM)
    assert main(["rig", "jog", "x_mm=5", "yaw_deg=1.5", "--socket", sock]) == 0
    assert "x_mm=5.000" in capsys.readouterr().out
    pos = client.request("rig_positions")["positions"]
    assert pos["x_mm"] == pytest.approx(5.0, abs=2e-3) and pos["yaw_deg"] == pytest.approx(1.5, abs=2e-3)
    assert pos["y_mm"] == pytest.approx(0.0, abs=2e-3)
    assert main(["rig", "move", "x_mm=-3", "--json", "--socket", sock]) == 0
    moved = json.loads(capsys.readouterr().out)
    assert moved["reached"]["x_mm"] == pytest.approx(-3.0, abs=2e-3)
    assert moved["positions"]["yaw_deg"] == pytest.approx(1.5, abs=2e-3)     # untouched axis kept

    # the drivers' limits: refused before anything moved, the daemon stays idle
    with pytest.raises(ReplyError) as e:
        client.request("rig_move", targets={"x_mm": 500.0})
    assert e.value.kind == "limit" and "outside travel limits [-200, 200] mm" in str(e.value)
    with pytest.raises(ReplyError) as e:
        client.request("rig_jog", steps={"yaw_deg": 40.0})                  # 1.5 + 40 > 30
    assert e.value.kind == "limit"
    assert client.request("rig_positions")["positions"]["x_mm"] == pytest.approx(-3.0, abs=2e-3)
    assert client.request("status")["state"] == "idle"
    assert main(["rig", "move", "x_deg=1", "--socket", sock]) == 2
    assert "axis x is linear" in capsys.readouterr().err

    # trigger board through the daemon
    assert main(["trigger", "ping", "--json", "--socket", sock]) == 0
    ping = json.loads(capsys.readouterr().out)
    assert ping["protocol"].startswith("1.") and 0 < ping["round_trip_ms"] < 200   # drivers/trigger.py timeout

    # a test capture: the PNG written is the frame the daemon measured
    out = tmp_path / "test.png"
    assert main(["rig", "capture", "--out", str(out), "--json", "--socket", sock]) == 0
    cap = json.loads(capsys.readouterr().out)
    img = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert img.shape[:2] == (427, 640) and (cap["width"], cap["height"]) == (640, 427)
    grey = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    assert cap["mean"] == pytest.approx(float(grey.mean())) and cap["max"] == int(grey.max())
    assert 20 < cap["mean"] < 235 and cap["sharpness"] > 10            # a lit, textured, focused view

    # homing (emulated drives: the current position becomes zero) and the homed flags
    assert main(["rig", "home", "--socket", sock]) == 0
    capsys.readouterr()
    st = client.request("rig_status")
    assert all(a["homed"] for a in st["axes"])
    assert st["axes"][0]["position_mm"] == pytest.approx(0.0, abs=2e-3)

    # a capture that cannot finish within its own short --timeout-s fails that request only
    # (issue 18: it put the daemon in FAULT); a capture fault: FAULT, motion refused, reads allowed
    with pytest.raises(ReplyError) as e:
        client.request("rig_capture", timeout_s=0.001)
    assert e.value.kind == "deadline" and client.request("status")["state"] == "idle"
    from acr.drivers.errors import CaptureError
    d.faults.enter_exception(CaptureError("no frame (test)"), "rig_capture")
    assert client.request("status")["state"] == "fault"
    with pytest.raises(ReplyError, match="'rig_jog' refused in fault") as e:
        client.request("rig_jog", steps={"x_mm": 1.0})
    assert e.value.kind == "fault"
    assert "x_mm" in client.request("rig_positions")["positions"]
    assert client.request("trigger_ping")["protocol"].startswith("1.")
    client.request("clear_fault")
    assert client.request("rig_jog", steps={"x_mm": 1.0})["positions"]["x_mm"] == pytest.approx(1.0, abs=2e-3)


class ReportingRig(PointRig):
    def axes_report(self):
        return [AxisReport(n, True, v, (-1.0, 1.0)) for n, v in self.pos.items()]


def test_motion_refused_while_a_job_runs(tmp_path):
    rig, gate = ReportingRig(), Gate()
    cfg = parse_config({"rig": {"type": "test"}, "sites": {"wall": {}}, "daemon": {"client_timeout_s": 2.0}},
                       tmp_path / "acr.toml", env={})
    d = Daemon(cfg, procedures=_procedures(rig, gate))
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    try:
        client = _wait_idle(ControlClient(cfg.daemon.socket_path, timeout=10))
        job_id = hold_inspection(client, gate)
        for cmd, fields in (("rig_move", {"targets": {"x_mm": 1.0}}), ("rig_jog", {"steps": {"x_mm": 1.0}}),
                            ("rig_home", {}), ("rig_capture", {}), ("trigger_ping", {})):
            with pytest.raises(ReplyError, match=f"'{cmd}' refused: a job is running") as e:
                client.request(cmd, **fields)
            assert e.value.kind == "busy"
        # read-only requests are answered between the job's steps
        assert client.request("rig_positions")["positions"] == pytest.approx({"x_mm": 0.0, "y_mm": 0.0})
        gate.proceed.set()
        assert _wait(client, job_id)["status"] == "done"
        assert client.request("rig_move", targets={"x_mm": 2.0})["positions"]["x_mm"] == pytest.approx(2.0)
        with pytest.raises(ReplyError, match="no trigger board") as e:      # the in-test rig has none
            client.request("trigger_ping")
        assert e.value.kind == "unsupported" and client.request("status")["state"] == "idle"
    finally:
        d.request_stop("test end")
        t.join(10)
    assert rig.pos["x"] == pytest.approx(0.002) and np.isfinite(rig.pos["y"])


def test_every_rig_command_has_one_handler():
    """The handler table and the command sets the daemon checks requests against name the same commands."""
    from acr.daemon.rig_control import RIG_COMMANDS, RigCommands

    assert set(RigCommands(None, "twin", lambda exc, where: None).handlers) == RIG_COMMANDS
