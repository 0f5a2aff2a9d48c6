"""The CLI contract (docs/CLI.md): distinct exit codes, --json errors on stdout, --version,
`acr status` in fault, history of a configured site without data, scene names for `acr sim run`,
reference replacement only with --force, and one clear line for every socket connect error (permission denied: tests/test_packaging.py)."""
from __future__ import annotations

import json
import re
import socket
import threading
from pathlib import Path

import pytest

from acr.daemon import exit_codes
from acr.daemon.cli import main
from acr.daemon.commands import sim as sim_command
from acr.daemon.errors import DaemonError
from acr.drivers.errors import DeviceFault
from test_control import _wait, daemon_env  # noqa: F401  (daemon_env is a fixture)
from acr.twin.scene import shipped_scene

from acr.daemon.error_kinds import ErrorKind, markdown_table
from acr.daemon.errors import ReplyError
from acr.daemon.faults import FAULT_TABLE, INTERNAL, classify, exit_code_for
from acr.daemon.states import DaemonState

DOC = Path(__file__).resolve().parents[1] / "docs" / "CLI.md"


def test_exit_codes_are_distinct_and_documented():
    named = [exit_codes.OK, exit_codes.NOT_CONVERGED, exit_codes.USAGE, exit_codes.INTERNAL, exit_codes.NOT_RUNNING,
             exit_codes.NOT_FOUND, exit_codes.BUSY, exit_codes.FAULT, exit_codes.FAILED, exit_codes.EXISTS,
             exit_codes.CONFIG, exit_codes.INTERRUPTED, exit_codes.PIPE_CLOSED]
    assert len(set(named)) == len(named)
    assert {k.exit_code for k in ErrorKind} <= set(named)
    rows = dict(re.findall(r"^\| (\d+) \| ([^|]+) \|", DOC.read_text(), re.M))
    assert {int(k) for k in rows} == set(named)            # the table in docs/CLI.md is complete


def test_the_error_kinds_table_is_the_enum():
    """docs/CLI.md's kinds table is daemon/error_kinds.py's output; every class the fault table
    names maps to one of those kinds, and an unknown wire name is FAILED, not a crash."""
    text = DOC.read_text()
    table = text.split("<!-- error-kinds:begin -->\n", 1)[1].split("<!-- error-kinds:end -->", 1)[0]
    assert table == markdown_table()
    assert {d.error_kind for _, d in FAULT_TABLE} | {INTERNAL.error_kind} <= set(ErrorKind)
    assert ErrorKind.named("a_kind_from_a_newer_daemon").exit_code == exit_codes.FAILED
    assert ErrorKind.named("disk").exit_code == exit_codes.FAILED          # the kind that had no code
    assert exit_code_for(ReplyError("limit", "x")) == (exit_codes.USAGE, "limit")
    assert exit_code_for(ValueError("a bug")) == (exit_codes.INTERNAL, "internal")
    assert classify(ValueError("x")).state is DaemonState.FAULT


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert re.fullmatch(r"acr \d+\.\d+\.\d+\S*\n", capsys.readouterr().out)


def _one_line(err: str) -> str:
    assert err.count("\n") == 1 and err.startswith("acr: error: ") and "internal error" not in err, err
    return err


def test_socket_connect_errors_are_one_line_exit_4(tmp_path, capsys):
    def run(path: Path, *extra: str) -> str:
        assert main(["status", "--socket", str(path), "--timeout", "0.5", *extra]) == exit_codes.NOT_RUNNING
        return _one_line(capsys.readouterr().err)

    assert "no daemon at" in run(tmp_path / "absent.sock")
    stale = socket.socket(socket.AF_UNIX)                    # bound, never listening: refused
    stale.bind(str(tmp_path / "stale.sock"))
    assert "Connection refused" in run(tmp_path / "stale.sock")
    assert "Connection refused" in run(tmp_path)              # a directory
    assert "cannot connect" in run(tmp_path / ("x" * 120 + ".sock"))     # over the AF_UNIX path limit
    full = socket.socket(socket.AF_UNIX)                      # backlog 0 and nobody accepting
    full.bind(str(tmp_path / "full.sock"))
    full.listen(0)
    first = socket.socket(socket.AF_UNIX)
    first.connect(str(tmp_path / "full.sock"))
    assert "backlog full" in run(tmp_path / "full.sock")
    silent = socket.socket(socket.AF_UNIX)                    # accepts, never answers
    silent.bind(str(tmp_path / "silent.sock"))
    silent.listen(4)
    accepted = []
    t = threading.Thread(target=lambda: accepted.append(silent.accept()), daemon=True)
    t.start()
    assert "no reply from the daemon" in run(tmp_path / "silent.sock")
    # --json: the error as one object on stdout as well
    assert main(["status", "--json", "--socket", str(tmp_path / "absent.sock")]) == exit_codes.NOT_RUNNING
    cap = capsys.readouterr()
    err = json.loads(cap.out)
    assert err["ok"] is False and err["error"] == "not_running" and err["exit_code"] == exit_codes.NOT_RUNNING
    assert "no daemon at" in err["message"] and err["hint"]
    for s in (stale, full, first, silent):
        s.close()


def test_exit_codes_against_a_daemon(daemon_env, capsys):  # noqa: F811
    d, client, rig, gate = daemon_env()
    sock = ["--socket", str(d.config.daemon.socket_path)]
    # a configured site without data is not "unknown"; an unconfigured one is not found
    assert main(["history", "wall", *sock]) == exit_codes.OK
    assert "configured but has no references" in capsys.readouterr().out
    assert main(["history", "nowhere", *sock]) == exit_codes.NOT_FOUND
    assert "unknown site 'nowhere'" in _one_line(capsys.readouterr().err)
    assert main(["inspect", "wall", *sock]) == exit_codes.NOT_FOUND            # no reference yet
    assert "has no reference" in capsys.readouterr().err
    # a reference capture never replaces the current one silently
    assert main(["reference", "capture", "wall", *sock]) == exit_codes.OK
    first = client.request("sites")["sites"][0]["current"]
    capsys.readouterr()
    assert main(["reference", "capture", "wall", "--json", *sock]) == exit_codes.EXISTS
    cap = capsys.readouterr()
    assert json.loads(cap.out)["error"] == "exists" and "--force" in _one_line(cap.err)
    assert client.request("sites")["sites"][0]["current"] == first
    assert main(["reference", "capture", "wall", "--force", *sock]) == exit_codes.OK
    assert client.request("sites")["sites"][0]["current"] != first
    capsys.readouterr()
    # busy while a job runs
    gate.proceed.clear()
    job_id = client.request("inspect", site="wall")["job_id"]
    assert gate.at_iteration.wait(5)
    assert main(["inspect", "wall", *sock]) == exit_codes.BUSY
    assert main(["rig", "jog", "x_mm=1", *sock]) == exit_codes.BUSY
    capsys.readouterr()
    gate.proceed.set()
    _wait(client, job_id)
    # a device fault: the job fails (exit 7), status exits 7, new jobs are refused with 7
    rig.fail_with = DeviceFault("following error", code=0x8611, text="following error", axis="x")
    assert main(["inspect", "wall", "--wait", *sock]) == exit_codes.FAULT
    assert main(["status", *sock]) == exit_codes.FAULT
    assert "fault: device_fault" in capsys.readouterr().out
    assert main(["inspect", "wall", *sock]) == exit_codes.FAULT
    assert "in fault" in _one_line(capsys.readouterr().err)
    rig.fail_with = None
    assert main(["clear-fault", *sock]) == exit_codes.OK
    assert main(["status", *sock]) == exit_codes.OK
    assert main(["inspect", "wall", "--wait", *sock]) == exit_codes.OK          # the in-test run converges
    assert main(["history", "wall", "--limit", "0", *sock]) == exit_codes.USAGE  # a bad request field
    capsys.readouterr()


def test_config_errors_exit_78(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[daemon]\nstate_dir = "s"\nfoo = 1\n[rig]\ntype = "twin"\n')
    assert main(["status", "--config", str(bad)]) == exit_codes.CONFIG
    assert "foo" in _one_line(capsys.readouterr().err)


def test_sim_run_accepts_scene_names(monkeypatch, capsys):
    seen = []

    def fake_run_sim(scene, *args, **kw):
        seen.append(scene)
        raise DaemonError("stop here")

    monkeypatch.setattr(sim_command, "run_sim", fake_run_sim)
    assert main(["sim", "run", "--scene", "ci_small"]) == exit_codes.FAILED
    assert main(["sim", "run", "--scene", "tune/cave_faces"]) == exit_codes.FAILED
    assert seen == [shipped_scene("ci_small"), shipped_scene("tune/cave_faces")]
    capsys.readouterr()
    assert main(["sim", "run", "--scene", "no_such_scene"]) == exit_codes.CONFIG
    assert "no_such_scene" in _one_line(capsys.readouterr().err)


def test_each_command_imports_only_its_module():
    """cli.COMMANDS names every command of every module (a command missing there would still
    work, through the import of all, but slowly)."""
    import argparse
    import importlib

    from acr.daemon.cli import COMMAND_MODULES, COMMANDS

    for module in COMMAND_MODULES:
        sub = argparse.ArgumentParser().add_subparsers()
        importlib.import_module(module).register(sub)
        assert sorted(sub.choices) == sorted(c for c, m in COMMANDS.items() if m == module), module


def test_the_control_path_module_imports_no_estimator():
    import subprocess
    import sys

    code = ("import sys\nimport acr.daemon.commands.service\n"
            "print(sorted(m for m in ('scipy', 'cv2', 'numpy', 'rerun') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "[]", out.stderr


@pytest.mark.parametrize("argv", [["status"], ["abort"], ["status", "--config", "CONFIG"]])
def test_control_path_commands_start_without_the_estimator(argv, tmp_path):
    """`acr status` / `acr abort` (the operator's control path) import neither SciPy nor OpenCV
    (seconds of start-up on the rig's 2 cores), also on the error path (no daemon, exit 3)."""
    import subprocess
    import sys

    cfg = tmp_path / "acr.toml"
    cfg.write_text(f'[rig]\ntype = "twin"\n[daemon]\nruntime_dir = "{tmp_path / "run"}"\n')
    argv = [str(cfg) if a == "CONFIG" else a for a in argv]
    if "--config" not in argv:
        argv += ["--socket", str(tmp_path / "none.sock")]
    code = ("import sys\nfrom acr.daemon.cli import main\nrc = main(%r)\n"
            "print(sorted(m for m in ('scipy', 'cv2', 'rerun') if m in sys.modules), rc)" % argv)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.split("\n")[-2] == f"[] {exit_codes.NOT_RUNNING}", (out.stdout, out.stderr)
    assert out.stderr.count("\n") == 1 and "not running" in out.stderr
