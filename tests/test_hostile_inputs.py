"""Hostile or careless inputs, config and environment (issue 18, cases 4-8): each gives a named
one-line error and its documented exit code (docs/CLI.md), never a traceback, and leaves a
running daemon as it was. docs/SAFETY.md "Hostile inputs" lists the cases and their figures.

Cases that hang or eat memory on the code before (reading /dev/zero, a FIFO) run in a child
process with an address-space limit and a timeout, so that the test fails there instead of
taking the machine down.
"""
from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from acr.daemon import exit_codes
from acr.daemon.cli import main
from acr.daemon.config import parse_config
from acr.daemon.control import ControlClient, ReplyError
from acr.daemon.error_kinds import ErrorKind
from acr.daemon.errors import ConfigError, InstanceLockedError
from acr.daemon.service import Daemon

REPO = Path(__file__).resolve().parent.parent
K_EXAMPLE = REPO / "config" / "K.example.json"      # 640 x 480
CHILD_MEMORY_BYTES = 3 << 30                          # the child's address space (imports need ~1.5 GiB)


def _one_line(err: str) -> str:
    line = err.strip()
    assert line and "\n" not in line and "Traceback" not in line, err
    return line


def _acr_child(args: list[str], timeout: float = 60.0, **kw) -> subprocess.CompletedProcess:
    """`acr ARGS` in a child with a bounded address space and time (a hang is a failure)."""
    import resource

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (CHILD_MEMORY_BYTES, CHILD_MEMORY_BYTES))

    kw.setdefault("stdout", subprocess.PIPE)
    try:
        return subprocess.run([sys.executable, "-m", "acr.daemon.cli", *args], cwd=REPO, stderr=subprocess.PIPE,
                              text=True, timeout=timeout, preexec_fn=limit, **kw)
    except subprocess.TimeoutExpired:
        pytest.fail(f"`acr {' '.join(args)}` did not end within {timeout} s")


def _png_header_only(path: Path, w: int, h: int) -> None:
    """A PNG that claims w x h (its pixel data cut short): decoders allocate before they read."""
    def chunk(t: bytes, d: bytes) -> bytes:
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(b"\x00" * 1000)) + chunk(b"IEND", b""))


def _jpeg_header_only(path: Path, w: int, h: int) -> None:
    sof = b"\xff\xc0" + struct.pack(">HBHHB", 17, 8, h, w, 3) + b"\x01\x11\x00\x02\x11\x00\x03\x11\x00"
    path.write_bytes(b"\xff\xd8" + b"\xff\xe0" + struct.pack(">H", 16) + b"JFIF\x00\x01\x01\x00\x00\x01\x00\x01\x00\x00"
                     + sof + b"\xff\xd9")


@pytest.fixture
def image(tmp_path) -> Path:
    p = tmp_path / "a.png"
    cv2.imwrite(str(p), np.full((480, 640, 3), 127, np.uint8))
    return p


# ------------------------------------------------------------------ case 5: unbounded reads
def test_an_endless_intrinsics_file_is_refused_at_once(image):
    """/dev/zero (st_size 0, never ends: read to 21 GB before): refused before reading, exit 2,
    one line naming the file (in a child: 3 GiB of address space, 30 s)."""
    r = _acr_child(["estimate", "pose", "--ref", str(image), "--cur", str(image), "--intrinsics", "/dev/zero"],
                   timeout=30)
    assert r.returncode == exit_codes.USAGE, r.stderr
    line = _one_line(r.stderr)
    assert "/dev/zero" in line and "not a regular file" in line


def test_a_fifo_as_intrinsics_is_refused_without_waiting(tmp_path, image, capsys):
    """A FIFO without a writer blocked the open for ever; now refused at once. A helper opens
    the writing end after 5 s so that the code before ends (and fails) instead of hanging."""
    fifo = tmp_path / "k.fifo"
    os.mkfifo(fifo)
    done = threading.Event()

    def unblock() -> None:
        if not done.wait(5.0):
            os.close(os.open(fifo, os.O_RDWR))     # O_RDWR never blocks on a FIFO (Linux)

    threading.Thread(target=unblock, daemon=True).start()
    t0 = time.monotonic()
    code = main(["estimate", "pose", "--ref", str(image), "--cur", str(image), "--intrinsics", str(fifo)])
    done.set()
    assert code == exit_codes.USAGE and time.monotonic() - t0 < 4.0
    assert "not a regular file" in _one_line(capsys.readouterr().err)


def test_a_huge_intrinsics_file_is_refused_by_its_size(tmp_path, image, capsys):
    big = tmp_path / "K.json"
    with open(big, "wb") as f:
        f.truncate(3 << 30)                   # sparse: 3 GiB claimed, nothing on disk
    assert main(["estimate", "pose", "--ref", str(image), "--cur", str(image), "--intrinsics", str(big)]) == 2
    assert "3072.0 MiB is more than an intrinsics file (K.json) may hold (1.0 MiB)" in _one_line(capsys.readouterr().err)


def test_image_dimensions_are_checked_from_the_header_before_decoding(tmp_path, capsys):
    """A 20000 x 20000 image claimed by its header (PNG, JPEG) is refused before a decoder
    allocates its 1.2 GB (859 MB were spent on a PNG before)."""
    png, jpeg = tmp_path / "big.png", tmp_path / "big.jpg"
    _png_header_only(png, 20000, 20000)
    _jpeg_header_only(jpeg, 20000, 20000)
    assert main(["estimate", "pose", "--ref", str(png), "--cur", str(jpeg), "--intrinsics", str(K_EXAMPLE)]) == 2
    assert "big.png': 20000x20000 px (400 MP) is larger than a camera image may be" in _one_line(capsys.readouterr().err)
    from acr.estimation.errors import InputError
    from acr.fileio.limits import decode_image

    with pytest.raises(InputError, match=r"20000x20000 px \(400 MP\) is larger"):
        decode_image(jpeg.read_bytes(), "big.jpg")


def test_header_sizes_of_every_format_read():
    from acr.fileio.limits import image_header_size

    img = np.zeros((37, 53, 3), np.uint8)
    for ext in (".png", ".jpg", ".tif", ".bmp", ".ppm"):
        ok, buf = cv2.imencode(ext, img)
        assert ok and image_header_size(buf.tobytes()) == (53, 37), ext
    assert image_header_size(b"GIF89a....") is None


def test_other_readers_are_bounded_too(tmp_path):
    """Config, scene file and a bundle member read through the same bounded reader."""
    from acr.daemon.config import load_config
    from acr.twin.scene import SceneError, load_scene

    with pytest.raises(ConfigError, match="not a regular file"):
        load_config("/dev/zero")
    with pytest.raises(SceneError, match="not a regular file"):
        load_scene("/dev/zero")
    big = tmp_path / "big.toml"
    with open(big, "wb") as f:
        f.truncate(5 << 20)
    with pytest.raises(ConfigError, match="more than a config file may hold"):
        load_config(big)
    with pytest.raises(SceneError, match="more than a scene file may hold"):
        load_scene(big)


def test_nan_in_intrinsics_is_named(tmp_path, image, capsys):
    d = json.loads(K_EXAMPLE.read_text())
    d["K"][0][0] = float("nan")
    k = tmp_path / "K.json"
    k.write_text(json.dumps(d))                 # json writes the NaN token
    assert main(["estimate", "pose", "--ref", str(image), "--cur", str(image), "--intrinsics", str(k)]) == 2
    assert "NaN in the file" in _one_line(capsys.readouterr().err)


# ------------------------------------------------------------------ case 4: positions in the wrong unit
def _sim_config(tmp_path: Path, daemon_extra: str = "", name: str = "acr.toml") -> Path:
    p = tmp_path / name
    p.write_text(f'[daemon]\nstate_dir = "state"\nlogs_dir = "logs"\nruntime_dir = "run"\n{daemon_extra}\n'
                 '[rig]\ntype = "twin"\nscene = "ci_small"\n[recording]\nenabled = false\n[sites.wall]\n')
    return p


@pytest.mark.parametrize("pose, words", [
    ("{ x_deg = 10 }", "[daemon.safe_pose] option 'x_deg' = 10: axis x is linear: its unit is mm or m, not deg"),
    ("{ yaw_mm = 1 }", "[daemon.safe_pose] option 'yaw_mm' = 1: axis yaw is rotary: its unit is deg or rad, not mm"),
    ("{ x_mm = 500 }", "[daemon.safe_pose] option 'x_mm' = 500: outside the travel of axis x [-200, 200] mm"),
    ("{ pitch_deg = -45 }", "option 'pitch_deg' = -45: outside the travel of axis pitch [-20, 20] deg"),
])
def test_safe_pose_is_checked_against_each_axis(tmp_path, capsys, pose, words):
    """`safe_pose = { x_deg = 10 }` on a linear axis drove x to 174.5 mm at fault recovery:
    refused by `acr config check` (78) and at daemon start, naming the key, before any motion."""
    cfg_path = _sim_config(tmp_path, f"safe_pose = {pose}")
    assert main(["config", "check", str(cfg_path)]) == exit_codes.CONFIG
    assert words in _one_line(capsys.readouterr().err)
    cfg = parse_config(__import__("tomllib").loads(cfg_path.read_text()), cfg_path, env={})
    with pytest.raises(ConfigError) as e:
        Daemon(cfg).run()
    assert words in str(e.value)


def test_a_safe_pose_within_travel_in_its_unit_passes(tmp_path, capsys):
    cfg_path = _sim_config(tmp_path, "safe_pose = { x_mm = 200, y_m = -0.1, yaw_deg = 30, pitch_rad = 0.1 }")
    assert main(["config", "check", str(cfg_path)]) == 0


# ------------------------------------------------------------------ case 6: shared directories
def _run_daemon(cfg):
    d = Daemon(cfg)
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    client = ControlClient(cfg.daemon.socket_path, timeout=30)
    deadline = time.monotonic() + 60
    while True:
        try:
            if client.request("status")["state"] == "idle":
                return d, t, client
        except Exception:
            pass
        assert time.monotonic() < deadline, "daemon did not start"
        time.sleep(0.05)


def _config_dict(state: Path, logs: Path, run: Path) -> dict:
    return {"daemon": {"state_dir": str(state), "logs_dir": str(logs), "runtime_dir": str(run)},
            "rig": {"type": "twin", "scene": "ci_small"}, "recording": {"enabled": False}, "sites": {"wall": {}}}


@pytest.mark.parametrize("shared", ["logs_dir", "runtime_dir", "state_dir"])
def test_a_second_daemon_sharing_a_directory_refuses_to_start(tmp_path, shared):
    """Its own state directory but the first's logs directory: it truncated the first's live
    recording (start-up repairs .rrd files without a footer). Now it stops at start, naming the
    shared directory and the holder; the first daemon's recording is untouched and it answers."""
    first = {k: tmp_path / f"a-{k}" for k in ("state_dir", "logs_dir", "runtime_dir")}
    second = {k: (first[k] if k == shared else tmp_path / f"b-{k}") for k in first}
    a = parse_config(_config_dict(first["state_dir"], first["logs_dir"], first["runtime_dir"]), tmp_path / "a.toml", env={})
    b = parse_config(_config_dict(second["state_dir"], second["logs_dir"], second["runtime_dir"]), tmp_path / "b.toml", env={})
    d, t, client = _run_daemon(a)
    try:
        live = first["logs_dir"] / "wall-inspection-20261224T000000Z.rrd"
        live.write_bytes(b"RRF2" + os.urandom(4096))            # a recording being written: no footer yet
        before = live.read_bytes()
        what = {"logs_dir": "logs directory", "runtime_dir": "runtime directory", "state_dir": "state directory"}[shared]
        refusal = _second_daemon_refusal(Daemon(b), what)
        assert f"pid {os.getpid()}" in str(refusal) and f"uses the {what} " in str(refusal)
        assert live.read_bytes() == before
        assert client.request("status")["state"] == "idle"
    finally:
        d.request_stop("test end")
        t.join(30)


def _second_daemon_refusal(second: Daemon, what: str) -> InstanceLockedError:
    """Run ``second`` on a thread: it must refuse at once; one that starts is stopped, then fails."""
    outcome: list = []

    def run_second() -> None:
        try:
            outcome.append(second.run())
        except BaseException as exc:     # noqa: BLE001 - the refusal is the expected outcome
            outcome.append(exc)

    t = threading.Thread(target=run_second, daemon=True)
    t.start()
    t.join(30)
    if t.is_alive():                     # it started beside the first one: stop it, then fail
        second.request_stop("test end")
        t.join(30)
        pytest.fail(f"a second daemon sharing the {what} started")
    assert isinstance(outcome[0], InstanceLockedError), outcome
    return outcome[0]


def test_a_recording_name_is_claimed_exclusively(tmp_path):
    from acr.daemon.recorder import claim_recording_path

    (tmp_path / "s-inspection-t.rrd").write_bytes(b"another's")
    assert claim_recording_path(tmp_path, "s-inspection-t").name == "s-inspection-t-1.rrd"
    assert claim_recording_path(tmp_path, "s-inspection-t").name == "s-inspection-t-2.rrd"
    assert (tmp_path / "s-inspection-t.rrd").read_bytes() == b"another's"


# ------------------------------------------------------------------ case 7: bad environment
@pytest.mark.parametrize("case", ["state_file", "logs_file", "runtime_proc", "runtime_proc_root", "latin1"])
def test_a_bad_environment_is_a_named_config_error(tmp_path, case, capsys, monkeypatch):
    """Each exited 3 (internal error) before: a state or logs path that is a file, a runtime
    directory under /proc, a config that is not UTF-8. Now one line, exit 78 (acr.service does
    not restart on it)."""
    (tmp_path / "afile").write_text("x")
    dirs = {"state_dir": "s", "logs_dir": "l", "runtime_dir": "r"}
    key, words = {"state_file": ("state_dir", "is a file, not a directory"),
                  "logs_file": ("logs_dir", "is a file, not a directory"),
                  "runtime_proc": ("runtime_dir", "cannot create the runtime directory /proc/acr"),
                  "runtime_proc_root": ("runtime_dir", "cannot write in the runtime directory /proc"),
                  "latin1": ("", "not UTF-8 text")}[case]
    if key:
        dirs[key] = {"state_dir": "afile", "logs_dir": "afile", "runtime_dir": "/proc/acr"}[key]
        if case == "runtime_proc_root":
            dirs[key] = "/proc"
    text = "".join(f'{k} = "{v}"\n' for k, v in dirs.items())
    cfg = tmp_path / "acr.toml"
    cfg.write_bytes(("# caf\xe9\n" if case == "latin1" else "").encode("latin-1")
                    + f'[daemon]\n{text}[rig]\ntype = "twin"\n'.encode())
    for name in ("STATE_DIRECTORY", "LOGS_DIRECTORY", "RUNTIME_DIRECTORY"):
        monkeypatch.delenv(name, raising=False)
    code, err = _main_off_the_main_thread(["daemon", "--config", str(cfg)], capsys)
    assert code == exit_codes.CONFIG, err
    line = _one_line(err.strip().splitlines()[-1])
    assert "internal error" not in err and words in line, err
    if key:
        assert key in line
    if case in ("latin1", "state_file", "logs_file"):       # `acr config check` says so too (it creates nothing)
        assert main(["config", "check", str(cfg)]) == exit_codes.CONFIG
        assert words in _one_line(capsys.readouterr().err)


def _main_off_the_main_thread(argv: list[str], capsys) -> tuple[int, str]:
    """`acr ARGV` in-process on a thread: `acr daemon` installs signal handlers on the main thread only."""
    out: list[int] = []
    t = threading.Thread(target=lambda: out.append(main(argv)))
    t.start()
    t.join(60)
    assert out, "did not return"
    return out[0], capsys.readouterr().err


def test_a_closed_stdout_ends_quietly(tmp_path):
    """`acr history | head -1`: the reader leaves; the command ends with the SIGPIPE status and
    nothing on stderr (before: exit 3, "internal error: BrokenPipeError")."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        r = _acr_child(["config", "check", str(REPO / "config" / "sim.toml")], stdout=write_end)
    finally:
        os.close(write_end)
    assert r.returncode == exit_codes.PIPE_CLOSED and r.stderr == "", r.stderr


# ------------------------------------------------------------------ case 8: smaller
@pytest.fixture(scope="module")
def twin_daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("twin")
    cfg = parse_config({"rig": {"type": "twin", "scene": "ci_small", "seed": 3}, "sites": {"wall": {}},
                        "recording": {"enabled": False}, "daemon": {"client_timeout_s": 5.0}}, tmp / "acr.toml", env={})
    d, t, client = _run_daemon(cfg)
    yield d, client, str(cfg.daemon.socket_path)
    d.request_stop("test end")
    t.join(30)


def test_a_tiny_timeout_fails_that_request_not_the_daemon(twin_daemon):
    """A 1 ms --timeout-s put the daemon in FAULT; now that request fails (kind 'deadline',
    exit 8), the rig is stopped, the daemon stays idle and the next request works (the capture
    case on the emulated rig: tests/test_rig_commands.py)."""
    d, client, sock = twin_daemon
    with pytest.raises(ReplyError) as e:
        client.request("rig_move", timeout_s=0.001, targets={"x_mm": 30.0})
    assert e.value.kind == "deadline" and "--timeout-s 0.001 s ran out" in str(e.value)
    assert ErrorKind.named(e.value.kind).exit_code == exit_codes.FAILED
    assert client.request("status")["state"] == "idle"
    assert client.request("rig_move", targets={"x_mm": 1.0})["reached"]["x_mm"] == pytest.approx(1.0, abs=2e-3)


def test_a_tiny_timeout_through_the_cli_exits_8(twin_daemon, capsys):
    d, client, sock = twin_daemon
    assert main(["rig", "move", "x_mm=40", "--timeout-s", "0.001", "--socket", sock]) == exit_codes.FAILED
    assert "ran out" in _one_line(capsys.readouterr().err)
    assert client.request("status")["state"] == "idle"


def test_an_implausible_distance_is_refused_with_its_bound(image, tmp_path, capsys):
    assert main(["estimate", "changes", "--ref", str(image), "--cur", str(image), "--distance-m", "99",
                 "--out", str(tmp_path / "out")]) == exit_codes.USAGE
    assert "--distance-m 99: outside the plausible 0.05-30 m" in _one_line(capsys.readouterr().err)


def test_every_exit_code_a_command_returns_is_in_its_row():
    """docs/CLI.md's command table lists the codes the tests see: `acr sim run` 8 (a run that
    fails), the rig commands 8 (their own --timeout-s ran out), `acr estimate` 2 and 8."""
    rows = {}
    for line in (REPO / "docs" / "CLI.md").read_text().splitlines():
        if line.startswith("| `acr "):
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[cells[0]] = {int(x) for x in __import__("re").findall(r"\b(\d+)\b(?![^(]*\))", cells[-1])}
    sim = next(v for k, v in rows.items() if k.startswith("`acr sim run"))
    move = next(v for k, v in rows.items() if k.startswith("`acr rig home`"))
    est = next(v for k, v in rows.items() if k.startswith("`acr estimate pose"))
    assert exit_codes.FAILED in sim and exit_codes.FAILED in move and {2, 8} <= est
    assert exit_codes.PIPE_CLOSED in {int(r) for r in __import__("re").findall(
        r"^\| (\d+) \|", (REPO / "docs" / "CLI.md").read_text(), flags=__import__("re").M)}



def test_hostile_cases_leave_a_running_job_untouched(tmp_path, capsys, image):
    """While an inspection runs (held between iterations): a second daemon sharing only the logs
    directory is refused, a commissioning request with a tiny --timeout-s is refused busy, and
    the CLI's bad inputs fail alone; the job then ends converged, its result stored."""
    from test_control import Gate, PointRig, _procedures, _wait, _wait_idle, hold_inspection

    gate = Gate()
    data = {"rig": {"type": "test"}, "sites": {"wall": {}}, "daemon": {"client_timeout_s": 2.0}}
    cfg = parse_config(data, tmp_path / "a" / "acr.toml", env={})
    d = Daemon(cfg, procedures=_procedures(PointRig(), gate))
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    try:
        client = _wait_idle(ControlClient(cfg.daemon.socket_path, timeout=10))
        job_id = hold_inspection(client, gate)
        other = parse_config({**data, "daemon": {"logs_dir": str(cfg.daemon.logs_dir)}}, tmp_path / "b" / "acr.toml",
                             env={})
        _second_daemon_refusal(Daemon(other, procedures=_procedures(PointRig(), Gate())), "logs directory")
        with pytest.raises(ReplyError) as e:
            client.request("rig_move", timeout_s=0.001, targets={"x_mm": 1.0})
        assert e.value.kind == "busy"
        k = tmp_path / "K.json"
        k.write_text(K_EXAMPLE.read_text().replace("614.4221641443179", "NaN", 1))
        assert main(["estimate", "pose", "--ref", str(image), "--cur", str(image), "--intrinsics", str(k)]) == 2
        capsys.readouterr()
        assert client.request("status")["state"] == "inspecting"
        gate.proceed.set()
        job = _wait(client, job_id)
        assert job["status"] == "done" and job["result"]["converged"] is True
        assert [r["outcome"] for r in client.request("history", site="wall")["results"]] == ["converged"]
    finally:
        gate.proceed.set()
        d.request_stop("test end")
        t.join(10)


def _hardware_config(tmp_path: Path, **edits: str) -> Path:
    """config/example-hardware.toml with its folders under tmp_path and ``edits`` (old -> new text)."""
    import shutil

    text = (REPO / "config" / "example-hardware.toml").read_text()
    (tmp_path / "incoming").mkdir()
    shutil.copy(K_EXAMPLE, tmp_path / "K.example.json")
    text = text.replace('"/var/lib/acr/incoming"', f'"{tmp_path / "incoming"}"')
    for d in ("/var/lib/acr", "/var/log/acr", "/run/acr"):
        text = text.replace(f'"{d}"', f'"{tmp_path / d.strip("/").replace("/", "-")}"')
    for old, new in edits.items():
        assert old in text, old
        text = text.replace(old, new, 1)
    p = tmp_path / "hw.toml"
    p.write_text(text)
    return p


def test_a_hardware_safe_pose_is_checked_against_the_chain_travel(tmp_path, capsys):
    """On a hardware rig the travel is the chain's limits (within the drive's): x's chain stops at
    100 mm, so a safe pose at 150 mm (inside the drive's 200) is refused; 90 mm passes."""
    ok = _hardware_config(tmp_path, **{"limits_mm = [-200, 200]": "limits_mm = [-200, 100]",
                                       "x_mm = 0.0,": "x_mm = 90.0,"})
    assert main(["config", "check", str(ok)]) == 0
    capsys.readouterr()
    bad = ok.read_text().replace("x_mm = 90.0,", "x_mm = 150.0,")
    ok.write_text(bad)
    assert main(["config", "check", str(ok)]) == exit_codes.CONFIG
    assert "option 'x_mm' = 150: outside the travel of axis x [-200, 100] mm" in _one_line(capsys.readouterr().err)

