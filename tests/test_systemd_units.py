"""The systemd units: `systemd-analyze verify` clean, security exposure, sysusers/tmpfiles, and
the sandbox itself (MemoryDenyWriteExecute, the system-call filter and the address families)
checked against the daemon's real native-code workload.

verify needs every ExecStart= binary to exist: the unmodified units are verified in a scratch
root laid out as systemd/README.md installs them (``verify --root``, with an executable at
/usr/local/bin/acr and the host's own units for sysinit.target and friends). The security
figures are taken on copies whose /usr/local/bin/acr is replaced by this venv's ``acr`` script.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
UNITS = REPO / "systemd"
INSTALLED_ACR = "/usr/local/bin/acr"
MAX_EXPOSURE = 3.0          # target of the brief for acr.service
MAX_CLIENT_EXPOSURE = 1.0   # the inspect client has no devices or network at all

ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed on this machine")


def unit_settings(path: Path) -> dict[str, list[str]]:
    """key -> every value assigned in the unit (repeated keys accumulate, like systemd)."""
    out: dict[str, list[str]] = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith(("#", ";", "[")) and "=" in line:
            key, value = line.split("=", 1)
            out.setdefault(key.strip(), []).append(value.strip())
    return out


@pytest.fixture
def unit_dir(tmp_path) -> Path:
    """The units as installed, ExecStart pointed at an existing acr, one site instantiated."""
    acr = Path(sys.executable).parent / "acr"
    if not acr.exists():
        pytest.skip(f"{acr} is missing: install the package (pip install -e .) to verify ExecStart=")
    d = tmp_path / "units"
    d.mkdir()
    for name in ("acr.service", "acr-inspect@.service", "acr-inspect@.timer"):
        text = (UNITS / name).read_text()
        (d / name).write_text(text.replace(INSTALLED_ACR, str(acr)))
    (d / "acr-inspect@north-wall.service").symlink_to("acr-inspect@.service")
    (d / "acr-inspect@north-wall.timer").symlink_to("acr-inspect@.timer")
    dropin = d / "acr-inspect@north-wall.timer.d"
    dropin.mkdir()
    (dropin / "schedule.conf").write_text("[Timer]\nOnCalendar=*-*-* 10:00:00\n")
    return d


def analyze(unit_dir: Path, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, SYSTEMD_UNIT_PATH=f"{unit_dir}:", SYSTEMD_LOG_COLOR="0")
    return subprocess.run([ANALYZE, *args], capture_output=True, text=True, env=env, timeout=60)


UNIT_FILES = ("acr.service", "acr-inspect@.service", "acr-inspect@.timer", "acr-inspect-failed@.service")
HOST_UNITS = Path("/usr/lib/systemd/system")      # sysinit.target, timers.target, ... for --root


@pytest.fixture
def install_root(tmp_path) -> Path:
    """A scratch root with the units installed as systemd/README.md does, byte for byte, and an
    executable at /usr/local/bin/acr (the README's symlink; here a copy of this venv's script,
    because verify resolves links inside the root)."""
    acr = Path(sys.executable).parent / "acr"
    if not acr.exists():
        pytest.skip(f"{acr} is missing: install the package (pip install -e .) to verify ExecStart=")
    if not HOST_UNITS.is_dir():
        pytest.skip(f"{HOST_UNITS} is missing: verify --root needs the system's own units")
    root = tmp_path / "root"
    (root / "usr/lib/systemd").mkdir(parents=True)
    shutil.copytree(HOST_UNITS, root / "usr/lib/systemd/system", symlinks=True)
    (root / "lib").symlink_to("usr/lib")
    system = root / "etc/systemd/system"
    system.mkdir(parents=True)
    for name in UNIT_FILES:
        shutil.copy2(UNITS / name, system / name)
    (root / "usr/local/bin").mkdir(parents=True)
    shutil.copy2(acr, root / INSTALLED_ACR.lstrip("/"))
    return root


def verify_root(root: Path, *units: str) -> subprocess.CompletedProcess:
    return subprocess.run([ANALYZE, "verify", f"--root={root}", *units], capture_output=True, text=True,
                          env=dict(os.environ, SYSTEMD_LOG_COLOR="0"), timeout=120, cwd=root)


@needs_analyze
def test_verify_is_clean_on_the_unmodified_units(install_root):
    for name in UNIT_FILES:
        assert (install_root / "etc/systemd/system" / name).read_bytes() == (UNITS / name).read_bytes()
    r = verify_root(install_root, "acr.service", "acr-inspect@north-wall.service", "acr-inspect@north-wall.timer",
                    "acr-inspect-failed@north-wall.service")
    assert r.returncode == 0, r.stderr
    assert r.stderr.strip() == "" and r.stdout.strip() == ""


@needs_analyze
def test_missing_executable_is_what_verify_reports(install_root):
    """The check above can fail: without the installed acr, verify names the ExecStart=."""
    (install_root / INSTALLED_ACR.lstrip("/")).unlink()
    r = verify_root(install_root, "acr.service")
    assert r.returncode != 0 and f"Command {INSTALLED_ACR} is not executable" in r.stderr


@needs_analyze
def test_timer_default_is_monthly_and_a_dropin_replaces_it(install_root):
    timer = unit_settings(UNITS / "acr-inspect@.timer")
    assert timer["OnCalendar"] == ["*-*-01 10:00:00"]
    r = subprocess.run([ANALYZE, "calendar", "--iterations=3", timer["OnCalendar"][0]], capture_output=True,
                       text=True, timeout=30, env=dict(os.environ, SYSTEMD_LOG_COLOR="0"))
    assert r.returncode == 0, r.stderr
    elapses = re.findall(r"\w{3} (\d{4})-(\d{2})-(\d{2}) 10:00:00", r.stdout)
    assert len(elapses) == 3 and all(day == "01" for _, _, day in elapses)
    months = [int(y) * 12 + int(m) for y, m, _ in elapses]
    assert [b - a for a, b in zip(months, months[1:])] == [1, 1]       # one a month
    dropin = install_root / "etc/systemd/system/acr-inspect@north-wall.timer.d"
    dropin.mkdir()
    (dropin / "schedule.conf").write_text("[Timer]\nOnCalendar=\nOnCalendar=Mon *-*-1..7 10:00\n")
    r = verify_root(install_root, "acr-inspect@north-wall.timer")
    assert r.returncode == 0 and r.stderr.strip() == "", r.stderr


def exposure(unit_dir: Path, unit: str) -> float:
    r = analyze(unit_dir, "security", "--offline=true", str(unit_dir / unit))
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d)", r.stdout)
    assert m, r.stdout[-500:] + r.stderr
    return float(m.group(1))


@needs_analyze
def test_security_exposure(unit_dir):
    daemon = exposure(unit_dir, "acr.service")
    client = exposure(unit_dir, "acr-inspect@north-wall.service")
    print(f"exposure: acr.service {daemon}, acr-inspect@.service {client}")
    assert daemon <= MAX_EXPOSURE
    assert client <= MAX_CLIENT_EXPOSURE


def test_daemon_unit_settings():
    s = unit_settings(UNITS / "acr.service")
    one = {k: v[-1] for k, v in s.items()}
    assert (one["Type"], one["NotifyAccess"], one["Restart"]) == ("notify", "main", "on-failure")
    assert (one["User"], one["Group"]) == ("acr", "acr")
    assert one["ExecStart"] == f"{INSTALLED_ACR} daemon --config /etc/acr/acr.toml"
    assert one["WatchdogSec"] == "30s"
    for key in ("StateDirectory", "LogsDirectory", "RuntimeDirectory", "ConfigurationDirectory"):
        assert one[key] == "acr"
    assert one["CapabilityBoundingSet"] == "" and one["NoNewPrivileges"] == "yes"
    assert set(one["RestrictAddressFamilies"].split()) == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_CAN"}
    assert {v.split()[0] for v in s["DeviceAllow"]} == {"char-ttyUSB", "char-ttyACM", "char-ttyS", "char-video4linux"}
    assert one["DevicePolicy"] == "closed" and one["MemoryDenyWriteExecute"] == "yes"
    client = {k: v[-1] for k, v in unit_settings(UNITS / "acr-inspect@.service").items()}
    assert client["ExecStart"] == f"{INSTALLED_ACR} inspect %i --wait --queue"
    assert (client["Type"], client["User"], client["Requisite"], client["After"]) == ("oneshot", "acr", "acr.service", "acr.service")
    assert one["RestartPreventExitStatus"] == "78"          # daemon/commands/service.py EXIT_CONFIG
    assert client["OnFailure"] == "acr-inspect-failed@%i.service"
    hook = unit_settings(UNITS / "acr-inspect-failed@.service")
    assert hook["ExecStart"] == [f"{INSTALLED_ACR} history %i --limit 1 --fresh-s 2400", f"-{INSTALLED_ACR} status"]
    assert (hook["SyslogLevel"], hook["User"], hook["Type"]) == (["err"], ["acr"], ["oneshot"])
    timer = {k: v[-1] for k, v in unit_settings(UNITS / "acr-inspect@.timer").items()}
    assert timer["Persistent"] == "true" and timer["Unit"] == "acr-inspect@%i.service"


@pytest.mark.skipif(shutil.which("systemd-sysusers") is None or shutil.which("systemd-tmpfiles") is None,
                    reason="systemd-sysusers/systemd-tmpfiles are not installed")
def test_sysusers_and_tmpfiles_in_a_scratch_root(tmp_path):
    root = tmp_path / "root"
    (root / "etc").mkdir(parents=True)
    for f in ("passwd", "group", "shadow", "gshadow"):
        (root / "etc" / f).touch()
    r = subprocess.run(["systemd-sysusers", f"--root={root}", str(UNITS / "acr.sysusers")],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    user = next(line for line in (root / "etc/passwd").read_text().splitlines() if line.startswith("acr:"))
    name, _, uid, gid, _, home, shell = user.split(":")
    group = next(line for line in (root / "etc/group").read_text().splitlines() if line.startswith("acr:"))
    assert int(uid) < 1000 and group.split(":")[2] == gid           # a system user with its own group
    assert (home, shell) == ("/var/lib/acr", "/usr/sbin/nologin")
    if os.geteuid() != 0:
        pytest.skip("creating root:acr /etc/acr needs root")
    r = subprocess.run(["systemd-tmpfiles", f"--root={root}", "--create", str(UNITS / "acr.tmpfiles")],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    st = (root / "etc/acr").stat()
    assert (oct(st.st_mode & 0o777), st.st_uid, st.st_gid) == ("0o750", 0, int(gid))


# ---------------------------------------------------------------- the sandbox vs the workload

# The native code the daemon runs, in one process: if this survives the unit's restrictions,
# the libraries do. (The daemon's own loop is pure Python above these.)
WORKLOAD = textwrap.dedent("""
    import ctypes, os, socket, sys
    from pathlib import Path
    import numpy as np
    out, tests = Path(sys.argv[1]), sys.argv[2]
    rng = np.random.default_rng(0)
    a = rng.random((300, 300)); np.linalg.svd(a @ a.T)                       # OpenBLAS threads
    import cv2
    img = (rng.random((240, 320)) * 255).astype(np.uint8)
    kp, des = cv2.SIFT_create(200).detectAndCompute(cv2.GaussianBlur(img, (5, 5), 1.0), None)
    cv2.findHomography(np.float32(rng.random((20, 2))), np.float32(rng.random((20, 2))), cv2.USAC_MAGSAC, 3.0)
    cv2.imdecode(cv2.imencode(".png", img)[1], cv2.IMREAD_UNCHANGED)
    import onnx, onnx.helper as oh, onnxruntime as ort
    T = onnx.TensorProto.FLOAT
    g = oh.make_graph([oh.make_node("Conv", ["x", "w"], ["c"], pads=[1, 1, 1, 1]), oh.make_node("Relu", ["c"], ["y"])],
                      "g", [oh.make_tensor_value_info("x", T, [1, 1, 32, 32])], [oh.make_tensor_value_info("y", T, [1, 2, 32, 32])],
                      [oh.make_tensor("w", T, [2, 1, 3, 3], rng.random(18).astype(np.float32).tolist())])
    model = oh.make_model(g, opset_imports=[oh.make_opsetid("", 17)]); model.ir_version = 8
    opts = ort.SessionOptions(); opts.intra_op_num_threads = 2
    sess = ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    assert sess.run(None, {"x": rng.random((1, 1, 32, 32)).astype(np.float32)})[0].shape == (1, 2, 32, 32)
    import can
    with can.Bus(interface="virtual", channel="acr-sandbox") as b1, can.Bus(interface="virtual", channel="acr-sandbox") as b2:
        b1.send(can.Message(arbitration_id=0x601, data=[0x40, 0x41, 0x60, 0, 0, 0, 0, 0], is_extended_id=False))
        assert b2.recv(1.0) is not None
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()   # SocketCAN where the kernel has it
    except OSError:
        pass
    import serial
    master, slave = os.openpty()
    with serial.Serial(os.ttyname(slave), 115200, timeout=0.2) as s:
        s.write(b"ping"); assert os.read(master, 16) == b"ping"
    CMP = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_int), ctypes.POINTER(ctypes.c_int))
    arr = (ctypes.c_int * 5)(5, 1, 4, 2, 3)
    ctypes.CDLL(None).qsort(arr, 5, ctypes.sizeof(ctypes.c_int), CMP(lambda p, q: p[0] - q[0]))  # libffi closure
    assert list(arr) == [1, 2, 3, 4, 5]
    sys.path.insert(0, tests)
    from test_recorder import run_inspection
    from test_store import make_reference
    from acr.daemon.recorder import RerunRecorder
    from acr.daemon.sdnotify import Notifier
    from acr.daemon.store import ReferenceStore
    rec = RerunRecorder(out / "logs", "north-wall", image_max_side=64)
    run_inspection(rec, n_iter=2)
    store = ReferenceStore(out / "store"); store.save_reference(make_reference()); store.load_reference("north-wall")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM); srv.bind(str(out / "notify"))
    Notifier({"NOTIFY_SOCKET": str(out / "notify")}).ready("ok"); assert srv.recv(64) == b"READY=1\\nSTATUS=ok"
    print("workload ok")
""")

# systemd 252's MemoryDenyWriteExecute=yes is this seccomp filter (src/shared/seccomp-util.c):
# mmap with PROT_WRITE|PROT_EXEC, mprotect/pkey_mprotect with PROT_EXEC and shmat with SHM_EXEC
# fail with EPERM. Newer systemd may use prctl(PR_SET_MDWE), which refuses the same gains.
MDWE_C = r"""
#include <errno.h>
#include <linux/audit.h>
#include <linux/filter.h>
#include <linux/seccomp.h>
#include <stddef.h>
#include <stdio.h>
#include <sys/mman.h>
#include <sys/prctl.h>
#include <sys/shm.h>
#include <sys/syscall.h>
#include <unistd.h>
#if defined(__x86_64__)
#define ARCH AUDIT_ARCH_X86_64
#elif defined(__aarch64__)
#define ARCH AUDIT_ARCH_AARCH64
#else
#error "unsupported architecture"
#endif
#define ARG2 (offsetof(struct seccomp_data, args) + 2 * sizeof(__u64))
#define DENY BPF_STMT(BPF_RET | BPF_K, SECCOMP_RET_ERRNO | (EPERM & SECCOMP_RET_DATA))
#define ALLOW BPF_STMT(BPF_RET | BPF_K, SECCOMP_RET_ALLOW)
#define IS(nr, skip) BPF_JUMP(BPF_JMP | BPF_JEQ | BPF_K, nr, 0, skip)
#define ARG2_HAS(bits) BPF_STMT(BPF_LD | BPF_W | BPF_ABS, ARG2), BPF_STMT(BPF_ALU | BPF_AND | BPF_K, bits), \
                       BPF_JUMP(BPF_JMP | BPF_JEQ | BPF_K, bits, 0, 1), DENY, ALLOW
int main(int argc, char **argv) {
    struct sock_filter f[] = {
        BPF_STMT(BPF_LD | BPF_W | BPF_ABS, offsetof(struct seccomp_data, arch)),
        BPF_JUMP(BPF_JMP | BPF_JEQ | BPF_K, ARCH, 1, 0), ALLOW,
        BPF_STMT(BPF_LD | BPF_W | BPF_ABS, offsetof(struct seccomp_data, nr)),
        IS(__NR_mmap, 5), ARG2_HAS(PROT_WRITE | PROT_EXEC),
        BPF_JUMP(BPF_JMP | BPF_JEQ | BPF_K, __NR_mprotect, 1, 0),
        IS(__NR_pkey_mprotect, 5), ARG2_HAS(PROT_EXEC),
        IS(__NR_shmat, 5), ARG2_HAS(SHM_EXEC),
        ALLOW,
    };
    struct sock_fprog prog = {sizeof f / sizeof f[0], f};
    if (argc < 2) return 2;
    if (prctl(PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) || prctl(PR_SET_SECCOMP, SECCOMP_MODE_FILTER, &prog)) {
        perror("mdwe: seccomp"); return 2;
    }
    execvp(argv[1], argv + 1);
    perror("mdwe: exec"); return 127;
}
"""

# Proves the wrapper really refuses what MemoryDenyWriteExecute refuses (and allows the rest).
PROBE = textwrap.dedent("""
    import ctypes, mmap
    libc = ctypes.CDLL(None, use_errno=True)
    libc.mmap.restype = ctypes.c_void_p
    libc.mmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_long]
    libc.mprotect.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    FAILED = ctypes.c_void_p(-1).value
    def mm(prot):
        return "refused" if libc.mmap(None, 4096, prot, mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS, -1, 0) in (None, FAILED) else "allowed"
    p = libc.mmap(None, 4096, mmap.PROT_READ | mmap.PROT_WRITE, mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS, -1, 0)
    print(mm(mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC), mm(mmap.PROT_READ | mmap.PROT_WRITE),
          "refused" if libc.mprotect(p, 4096, mmap.PROT_READ | mmap.PROT_EXEC) else "allowed",
          "refused" if libc.mprotect(p, 4096, mmap.PROT_READ) else "allowed")
""")


def _run_workload(tmp_path: Path, prefix: list[str]) -> subprocess.CompletedProcess:
    script = tmp_path / "workload.py"
    script.write_text(WORKLOAD)
    out = tmp_path / "out"
    out.mkdir()
    env = dict(os.environ, OMP_NUM_THREADS="2")
    return subprocess.run([*prefix, sys.executable, str(script), str(out), str(REPO / "tests")],
                          capture_output=True, text=True, timeout=120, env=env, cwd=REPO)


@pytest.mark.skipif(shutil.which("gcc") is None or not sys.platform.startswith("linux"),
                    reason="needs gcc and Linux seccomp headers to build the MemoryDenyWriteExecute filter")
def test_workload_survives_memory_deny_write_execute(tmp_path):
    src = tmp_path / "mdwe.c"
    src.write_text(MDWE_C)
    exe = tmp_path / "mdwe"
    r = subprocess.run(["gcc", "-O2", "-Wall", "-Werror", "-o", str(exe), str(src)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    probe = tmp_path / "probe.py"
    probe.write_text(PROBE)
    p = subprocess.run([str(exe), sys.executable, str(probe)], capture_output=True, text=True, timeout=30)
    assert p.stdout.split() == ["refused", "allowed", "refused", "allowed"], p.stderr
    w = _run_workload(tmp_path, [str(exe)])
    assert w.returncode == 0 and "workload ok" in w.stdout, w.stderr[-3000:]


def _syscall_groups() -> dict[str, set[str]]:
    out = subprocess.run([ANALYZE, "syscall-filter"], capture_output=True, text=True, timeout=30).stdout
    groups: dict[str, set[str]] = {}
    current = None
    for line in out.splitlines():
        if line.startswith("@"):
            current = line.strip()
            groups[current] = set()
        elif current and line.strip() and not line.strip().startswith("#"):
            groups[current].add(line.strip())
    return groups


def _resolve(groups: dict[str, set[str]], name: str) -> set[str]:
    res: set[str] = set()
    for m in groups.get(name, ()):
        res |= _resolve(groups, m) if m.startswith("@") else {m}
    return res


@needs_analyze
@pytest.mark.skipif(shutil.which("strace") is None, reason="strace is not installed")
def test_workload_stays_inside_syscall_filter_and_address_families(tmp_path):
    trace = tmp_path / "trace.txt"
    w = _run_workload(tmp_path, ["strace", "-f", "-qq", "-o", str(trace)])
    if w.returncode != 0 and "ptrace" in w.stderr:
        pytest.skip(f"strace cannot trace here: {w.stderr.strip().splitlines()[-1]}")
    assert w.returncode == 0 and "workload ok" in w.stdout, w.stderr[-3000:]
    used, families, outside, refused_families = check_trace(trace)
    print(f"{len(used)} distinct system calls, socket families {sorted(families)}")
    assert outside == set()
    assert refused_families == set()
    assert "AF_NETLINK" not in families


def allowed_syscalls(unit: Path = UNITS / "acr.service") -> set[str]:
    """What the unit's SystemCallFilter= lines allow (plus systemd's always-allowed @default)."""
    groups = _syscall_groups()
    allowed = set(_resolve(groups, "@default"))
    for entry in unit_settings(unit)["SystemCallFilter"]:
        names = entry.lstrip("~").split()
        resolved = set().union(*(_resolve(groups, n) if n.startswith("@") else {n} for n in names))
        allowed = allowed - resolved if entry.startswith("~") else allowed | resolved
    return allowed


def check_trace(trace: Path, unit: Path = UNITS / "acr.service") -> tuple[set[str], set[str], set[str], set[str]]:
    """(system calls used, socket families, calls outside the filter, families outside the unit's)."""
    used, families = set(), set()
    for line in trace.read_text().splitlines():
        m = re.match(r"^\d+\s+([a-z0-9_]+)\((.*)", line)
        if m:
            used.add(m.group(1))
            if m.group(1) == "socket":
                families.add(m.group(2).split(",")[0])
    # SQLite (onnxruntime's device-id database under $HOME/.cache) chowns its journal only when
    # running as root; the unit runs as user acr.
    explained = {"fchown"} if os.geteuid() == 0 else set()
    permitted = set(unit_settings(unit)["RestrictAddressFamilies"][-1].split())
    return used, families, used - allowed_syscalls(unit) - explained, families - permitted


def main(argv: list[str]) -> int:
    """Run any command (e.g. `.venv/bin/acr demo`) under the MemoryDenyWriteExecute filter and
    strace, then check its system calls and socket families against acr.service."""
    import tempfile

    if not argv:
        print("usage: python tests/test_systemd_units.py COMMAND [ARGS...]", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        (tmp / "mdwe.c").write_text(MDWE_C)
        subprocess.run(["gcc", "-O2", "-o", str(tmp / "mdwe"), str(tmp / "mdwe.c")], check=True)
        trace = tmp / "trace.txt"
        rc = subprocess.run(["strace", "-f", "-qq", "-o", str(trace), str(tmp / "mdwe"), *argv]).returncode
        used, families, outside, bad_families = check_trace(trace)
    print(f"exit code {rc} under MemoryDenyWriteExecute; {len(used)} distinct system calls; "
          f"socket families {sorted(families)}; outside SystemCallFilter: {sorted(outside) or 'none'}; "
          f"outside RestrictAddressFamilies: {sorted(bad_families) or 'none'}")
    return 1 if rc or outside or bad_families else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))


def test_config_error_exits_78_which_the_unit_does_not_restart(tmp_path, capsys):
    from acr.daemon.cli import main

    bad = tmp_path / "acr.toml"
    bad.write_text('[daemon]\nqueue_inspection = true\n[rig]\ntype = "emulated"\n')       # misspelt key
    assert main(["daemon", "--config", str(bad)]) == 78
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "queue_inspection" in err[0] and err[0].startswith("acr: config error:")
    assert main(["daemon", "--config", str(tmp_path / "missing.toml")]) == 78
    restart_prevent = unit_settings(UNITS / "acr.service")["RestartPreventExitStatus"]
    assert restart_prevent == ["78"]
