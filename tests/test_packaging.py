"""An installed (non-editable) package: the shipped configs and scenes are package data, `acr
status` without a daemon says so, a user who may not use the socket gets one line, and the
printed viewer command names an executable that exists."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from acr.daemon import profiles
from acr.daemon import exit_codes
from acr.daemon.cli import main
from acr.daemon.recorder import open_command

REPO = Path(__file__).resolve().parent.parent


def _build_lib(tmp_path: Path) -> Path:
    """What the wheel holds: setup.py's build_py (the same command `pip install .` runs)."""
    lib = tmp_path / "lib"
    r = subprocess.run([sys.executable, "setup.py", "-q", "build_py", "--build-lib", str(lib)],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return lib


def test_built_package_carries_the_profiles_and_scenes_and_finds_them(tmp_path):
    lib = _build_lib(tmp_path)
    for name in ("sim.toml", "example-hardware.toml"):
        assert (lib / "acr" / "daemon" / "shipped_config" / name).read_bytes() == (REPO / "config" / name).read_bytes()
    assert sorted(p.name for p in (lib / "acr" / "twin" / "scenes").glob("*.toml")) == \
        sorted(p.name for p in (REPO / "twin" / "scenes").glob("*.toml"))
    # -S: no .pth files, so not the editable install of this checkout (its finder is started by
    # a .pth); the dependencies from site-packages by PYTHONPATH; cwd outside the repository
    import numpy

    deps = Path(numpy.__file__).parents[1]
    code = ("import acr.daemon.profiles as p, acr.twin.scene as s; print(p.profile_path()); "
            "print(s.SCENES_DIR / 'ci_small.toml')")
    r = subprocess.run([sys.executable, "-S", "-c", code], cwd=tmp_path, capture_output=True, text=True,
                       env={"PYTHONPATH": f"{lib}{os.pathsep}{deps}", "PATH": os.environ.get("PATH", "")},
                       timeout=60)
    assert r.returncode == 0, r.stderr
    sim, scene = (Path(line) for line in r.stdout.split())
    assert sim == lib / "acr" / "daemon" / "shipped_config" / "sim.toml" and sim.is_file()
    assert scene.is_relative_to(lib) and scene.is_file()


def test_profile_path_prefers_package_data_then_the_checkout(monkeypatch, tmp_path):
    assert profiles.profile_path() == REPO / "config" / "sim.toml"      # editable install: the checkout
    monkeypatch.setattr(profiles, "SOURCE_DIR", tmp_path)
    with pytest.raises(profiles.ConfigError, match="shipped profile 'sim.toml' is missing"):
        profiles.profile_path()


def test_status_without_a_daemon_says_so_without_blaming_a_file(monkeypatch, tmp_path, capsys):
    import acr.daemon.commands.service as svc

    monkeypatch.delenv("RUNTIME_DIRECTORY", raising=False)
    monkeypatch.delenv("ACR_SOCKET", raising=False)
    monkeypatch.setattr(svc, "SOURCE_DIR", tmp_path / "no-checkout")      # as installed: no config/
    monkeypatch.setattr(svc, "SYSTEM_SOCKET", tmp_path / "run" / "control.sock")
    assert main(["status"]) == exit_codes.NOT_RUNNING
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "the daemon is not running" in err
    assert str(tmp_path / "run" / "control.sock") in err and "sim.toml" not in err


def _run_as(user: str, argv: list[str]) -> tuple[int, str]:
    """main(argv) in a forked child running as ``user`` (modules already imported); (code, stderr)."""
    import pwd

    pw = pwd.getpwnam(user)
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:                                   # child: drop to the user, run, report
        code = 99
        try:
            os.close(r)
            os.setgroups([])
            os.setgid(pw.pw_gid)
            os.setuid(pw.pw_uid)
            os.dup2(w, 2)
            sys.stderr = os.fdopen(2, "w", buffering=1)
            code = main(argv)
        finally:
            os._exit(code)
    os.close(w)
    with os.fdopen(r) as f:
        err = f.read()
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status), err


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to run the client as another user (nobody)")
def test_a_user_without_access_to_the_socket_gets_one_line(tmp_path):
    private = tmp_path / "run"
    private.mkdir(mode=0o700)
    os.chmod(tmp_path, 0o755)        # nobody may reach run/ but not enter it: like /run/acr (0750 acr:acr)
    path = private / "control.sock"
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(path))
    listener.listen(1)
    try:
        code, err = _run_as("nobody", ["status", "--socket", str(path)])
    finally:
        listener.close()
    assert code == exit_codes.NOT_RUNNING, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "no permission to use the daemon's socket" in lines[0], err
    assert "group acr" in lines[0] and "internal error" not in lines[0]


def test_open_command_names_this_environments_viewer(monkeypatch, tmp_path):
    venv_rerun = Path(sys.executable).parent / "rerun"
    if not venv_rerun.exists():
        pytest.skip(f"no rerun viewer beside {sys.executable}")
    monkeypatch.setenv("PATH", str(tmp_path))                # the venv is not activated
    cmd = open_command("/data/a b.rrd")
    assert cmd == f"{venv_rerun.absolute()} '/data/a b.rrd'"
    assert Path(cmd.split()[0]).exists()
    monkeypatch.setenv("PATH", str(venv_rerun.parent))       # activated: the short form works
    assert open_command("/data/x.rrd") == "rerun /data/x.rrd"
