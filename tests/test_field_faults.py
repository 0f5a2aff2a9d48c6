"""Faults that stay answerable (issue 19): a device missing at start leaves the daemon up in a
named fault state that answers `status`; `acr clear-fault` retries the devices; the journal says
what is missing once, not in a loop; every stderr line of the daemon (a config error too)
carries its sd-daemon priority prefix under systemd."""
from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest

from test_control import Gate, PointRig, _procedures, _wait

from acr.daemon.config import parse_config
from acr.daemon.control import ControlClient, ReplyError
from acr.daemon.service import Daemon
from acr.drivers.errors import CommunicationError

REPO = Path(__file__).resolve().parent.parent
MISSING = "trigger board on /dev/ttyACM0: no such device"


class FlakyBuild:
    """build_rig that fails (a device unplugged) until ``plugged`` is set."""

    def __init__(self, rig: PointRig) -> None:
        self.rig = rig
        self.plugged = False
        self.calls = 0

    def __call__(self, config):
        self.calls += 1
        if not self.plugged:
            raise CommunicationError(MISSING)
        return self.rig


def _wait_state(client, state: str, timeout: float = 10.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        try:
            st = client.request("status")
            if st["state"] == state:
                return st
        except Exception:
            pass
        assert time.monotonic() < deadline, f"never reached {state}"
        time.sleep(0.02)


def test_missing_device_at_start_leaves_an_answering_fault_and_clear_fault_retries(tmp_path, caplog):
    cfg = parse_config({"rig": {"type": "test"}, "sites": {"wall": {}}, "daemon": {"client_timeout_s": 2.0}},
                       tmp_path / "acr.toml", env={})
    build = FlakyBuild(PointRig())
    d = Daemon(cfg, procedures=replace(_procedures(build.rig, Gate()), build_rig=build))
    caplog.set_level(logging.INFO, logger="daemon")
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    try:
        client = ControlClient(cfg.daemon.socket_path, timeout=10)
        st = _wait_state(client, "fault")                 # old code: run() raised, nothing answered
        assert st["fault"]["kind"] == "communication" and MISSING in st["fault"]["error"]
        assert "clear-fault" in st["fault"]["hint"]
        time.sleep(1.0)                                   # the daemon idles in fault: no retry loop
        lines = [r for r in caplog.records if "the rig did not start" in r.getMessage()]
        assert len(lines) == 1 and lines[0].levelno == logging.ERROR and MISSING in lines[0].getMessage()
        assert build.calls == 1
        with pytest.raises(ReplyError) as e:
            client.request("reference_capture", site="wall")
        assert e.value.kind == "fault"
        with pytest.raises(ReplyError) as e:
            client.request("rig_status")
        assert e.value.kind == "fault"
        # still unplugged: clear-fault tries once more and says so; the daemon stays in fault
        with pytest.raises(ReplyError, match="still does not start") as e:
            client.request("clear_fault")
        assert build.calls == 2 and client.request("status")["state"] == "fault"
        # plugged in: clear-fault starts the rig and the daemon works
        build.plugged = True
        assert client.request("clear_fault")["rearmed"] is True
        assert client.request("status")["state"] == "idle"
        assert _wait(client, client.request("reference_capture", site="wall")["job_id"])["status"] == "done"
    finally:
        d.request_stop("test end")
        t.join(10)
    assert not t.is_alive()


BAD_CONFIG = "[rig]\ntype = \"emulated\"\n[daemon]\nmax_clients = -1\n"


def test_a_config_error_reaches_the_journal_with_its_priority(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(BAD_CONFIG)
    env = {**os.environ, "PYTHONPATH": str(REPO), "INVOCATION_ID": "0123456789abcdef"}   # as systemd starts it
    r = subprocess.run([sys.executable, "-m", "acr.daemon.cli", "daemon", "--config", str(cfg)], capture_output=True,
                       text=True, env=env, timeout=60, cwd=REPO)
    assert r.returncode == 78, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert lines and all(ln.startswith("<3>") for ln in lines), r.stderr      # old: "acr: config error: ..." bare
    assert "max_clients" in lines[0]
    # outside systemd the same line has no prefix
    env.pop("INVOCATION_ID")
    env.pop("JOURNAL_STREAM", None)
    r = subprocess.run([sys.executable, "-m", "acr.daemon.cli", "daemon", "--config", str(cfg)], capture_output=True,
                       text=True, env=env, timeout=60, cwd=REPO)
    assert r.returncode == 78 and r.stderr.startswith("acr: config error:")


def test_a_clients_error_line_under_systemd_carries_err_priority(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO), "INVOCATION_ID": "0123456789abcdef",
           "ACR_SOCKET": str(tmp_path / "nobody.sock")}
    r = subprocess.run([sys.executable, "-m", "acr.daemon.cli", "status"], capture_output=True, text=True, env=env,
                       timeout=60, cwd=REPO)
    assert r.returncode == 4
    assert r.stderr.startswith("<3>acr: error: "), r.stderr


def test_the_crash_record_waits_for_the_rig_and_clear_fault_recovers(tmp_path):
    """A crash left an inspection half-done and the rig is missing at the next start: the record
    is kept (its safe pose needs the stages) until clear-fault starts the rig, then recovered."""
    from test_safety_daemon import _interrupted

    from acr.daemon.persist import PersistedState

    cfg = parse_config({"rig": {"type": "test"}, "sites": {"wall": {}}, "daemon": {"client_timeout_s": 2.0}},
                       tmp_path / "acr.toml", env={})
    _interrupted(cfg.daemon.state_dir)
    build = FlakyBuild(PointRig())
    d = Daemon(cfg, procedures=replace(_procedures(build.rig, Gate()), build_rig=build))
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    try:
        client = ControlClient(cfg.daemon.socket_path, timeout=10)
        st = _wait_state(client, "fault")
        assert st["recovered"] is None
        assert PersistedState(cfg.daemon.state_dir).load().activity == "inspecting"
        build.plugged = True
        client.request("clear_fault")
        st = client.request("status")
        assert st["state"] == "idle" and st["recovered"]["interrupted"] == "inspecting"
        assert [r["outcome"] for r in client.request("history", site="wall")["results"]] == ["aborted"]
    finally:
        d.request_stop("test end")
        t.join(10)
