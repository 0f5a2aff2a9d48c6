"""Property-based fuzzing (hypothesis) of every input the daemon and the CLI read: control-socket
requests (parsed, and sent to a live server), the daemon config, twin scene files, stored
reference bundles and K.json. The property everywhere: the input is accepted, or refused with the
layer's typed one-line error; never another exception (an "internal" error), never a hang (each
case has a deadline). The default run tries FUZZ_CASES per input kind; the slow run
(`-m slow`) tries FUZZ_CASES_SLOW (issue 13: 10,000 per input kind)."""
from __future__ import annotations

import json
import math
import socket
import string
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from acr.daemon.config import parse_config
from acr.daemon.control import MAX_REQUEST_BYTES, REQUESTS, ControlClient, ControlServer, parse_request
from acr.daemon.errors import DaemonError, RequestError, StoreError
from acr.drivers.errors import DriverError
from acr.estimation.errors import EstimationError, InputError

FUZZ_CASES = 60
FUZZ_CASES_SLOW = 10_000
# A case that spends more CPU than this is a hang (a loop); one that waits longer than the wall
# deadline is a hang too (a block). CPU time, because the 10,000-case runs go niced on a shared
# machine: two single cases took 3.4-3.7 s of wall time there and 10x less on their replay, and
# one bundle case 2.33 s of CPU once (a case takes milliseconds; none repeated it on replay).
CASE_CPU_DEADLINE_S = 10.0
CASE_WALL_DEADLINE_S = 30.0


def _settings(n: int):
    return settings(max_examples=n, deadline=None, database=None, derandomize=True,
                    suppress_health_check=list(HealthCheck))


class _Timed:
    """Counts cases and fails one that runs past CASE_CPU_DEADLINE_S or CASE_WALL_DEADLINE_S."""

    def __init__(self) -> None:
        self.n = 0

    def __enter__(self):
        self.t0, self.cpu0 = time.monotonic(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.n += 1
        cpu, wall = time.process_time() - self.cpu0, time.monotonic() - self.t0
        assert cpu < CASE_CPU_DEADLINE_S, f"case used {cpu:.2f} s of CPU (a hang)"
        assert wall < CASE_WALL_DEADLINE_S, f"case took {wall:.1f} s (a hang)"
        return False


# JSON-like values: scalars (with the awkward ones), nested lists/objects
_scalars = st.one_of(st.none(), st.booleans(), st.integers(min_value=-2**70, max_value=2**70),
                     st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=40))
_json = st.recursive(_scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(st.text(max_size=10), inner, max_size=4)),
                     max_leaves=12)


def _request_objects():
    """Mostly well-formed commands with wrong, missing or extra fields."""
    cmds = st.sampled_from(sorted(REQUESTS) + ["", "fly", "STATUS"])
    fields = st.dictionaries(st.sampled_from(["site", "note", "limit", "job_id", "seed", "epoch", "targets",
                                              "steps", "timeout_s", "id", "extra"]), _json, max_size=4)
    return st.builds(lambda c, f: {"cmd": c, **f}, cmds, fields)


def _request_lines():
    as_json = st.one_of(_request_objects(), _json).map(lambda o: json.dumps(o, allow_nan=True).encode())
    mutated = st.tuples(as_json, st.binary(max_size=8), st.integers(min_value=0, max_value=200)).map(
        lambda t: t[0][:t[2]] + t[1] + t[0][t[2]:])
    structural = st.sampled_from([b"[" * 5000, b"{" * 3000, b'{"cmd": "status", "cmd": "abort"}',
                                  b'{"cmd": "job", "job_id": ' + b"9" * 5000 + b"}", b"\xff\xfe", b'{"a":1e999}'])
    return st.one_of(as_json, mutated, st.binary(max_size=200), structural)


def _fuzz_parse(n: int) -> int:
    timed = _Timed()

    @_settings(n)
    @given(_request_lines())
    def case(line: bytes) -> None:
        with timed:
            try:
                req = parse_request(line)
            except RequestError as exc:
                assert exc.message and "\n" not in exc.message
                return
            assert req.cmd in REQUESTS

    case()
    return timed.n


def test_fuzz_request_parser():
    assert _fuzz_parse(FUZZ_CASES) >= FUZZ_CASES // 2


@pytest.mark.slow
def test_fuzz_request_parser_10k():
    assert _fuzz_parse(FUZZ_CASES_SLOW) >= FUZZ_CASES_SLOW // 2


def _fuzz_live_socket(tmp_path: Path, n: int) -> int:
    """Bytes sent to a live server: every reply is one JSON line, ok or a named error that is
    never 'internal'; the server answers status after all of it."""
    kinds: list[str] = []

    def handler(req):
        return {"echo": req.cmd}

    srv = ControlServer(tmp_path / "f.sock", handler, kind_of=lambda e: "request", workers=2, timeout=1.0)
    srv.start()
    client = ControlClient(tmp_path / "f.sock", timeout=5.0)
    timed = _Timed()
    try:
        @_settings(n)
        @given(_request_lines())
        def case(line: bytes) -> None:
            line = line.replace(b"\n", b" ")
            assume(line.strip())                  # a blank line is skipped by design (no reply)
            with timed:
                reply = client.raw(line + b"\n")
                assert isinstance(reply, dict) and isinstance(reply.get("ok"), bool)
                if not reply["ok"]:
                    kinds.append(reply["error"])
                    assert reply["error"] == "request" and reply["message"]

        case()
        assert client.request("status")["echo"] == "status"
    finally:
        srv.close()
    assert "internal" not in kinds
    return timed.n


def test_fuzz_live_socket(tmp_path):
    assert _fuzz_live_socket(tmp_path, FUZZ_CASES) >= FUZZ_CASES // 2


@pytest.mark.slow
def test_fuzz_live_socket_10k(tmp_path):
    assert _fuzz_live_socket(tmp_path, FUZZ_CASES_SLOW) >= FUZZ_CASES_SLOW // 2


# ----------------------------------------------------------------------------- config
_SECTIONS = {
    "daemon": ["state_dir", "logs_dir", "runtime_dir", "queue_inspections", "max_queue", "max_clients",
               "client_timeout_s", "safe_pose"],
    "estimation": ["depth_route", "pose_method", "capture_timeout_s", "move_timeout_s", "aux_translation_mm",
                   "features", "pose"],
    "policy": ["method", "max_iterations"],
    "recording": ["enabled", "image_max_side", "live_url"],
    "rig": ["type", "scene"],
    "sites": ["demo"],
}
_toml_scalar = st.one_of(st.booleans(), st.integers(min_value=-2**63, max_value=2**63 - 1),
                         st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20))
_toml_value = st.recursive(_toml_scalar, lambda inner: st.one_of(
    st.lists(inner, max_size=3), st.dictionaries(st.text(string.ascii_lowercase + "_", max_size=8), inner,
                                                 max_size=3)), max_leaves=8)


def _configs():
    def section(name):
        keys = st.sampled_from(_SECTIONS[name] + ["unknown_key"])
        return st.dictionaries(keys, _toml_value, max_size=4)

    base = st.fixed_dictionaries({}, optional={k: section(k) for k in _SECTIONS})
    return st.one_of(base, st.dictionaries(st.text(max_size=8), _toml_value, max_size=3))


def _fuzz_config(tmp_path: Path, n: int) -> int:
    timed = _Timed()

    @_settings(n)
    @given(_configs())
    def case(data: dict) -> None:
        with timed:
            try:
                parse_config(data, tmp_path / "fuzz.toml", env={})
            except DaemonError as exc:               # ConfigError names the key
                assert exc.message and "\n" not in exc.message

    case()
    return timed.n


def test_fuzz_config(tmp_path):
    assert _fuzz_config(tmp_path, FUZZ_CASES) >= FUZZ_CASES // 2


@pytest.mark.slow
def test_fuzz_config_10k(tmp_path):
    assert _fuzz_config(tmp_path, FUZZ_CASES_SLOW) >= FUZZ_CASES_SLOW // 2


# ----------------------------------------------------------------------------- scene files
def _scene_base() -> dict:
    from acr.twin.scene import shipped_scene

    return tomllib.loads(shipped_scene("ci_small").read_text())


def _mutations(base: dict):
    """The shipped CI scene with one value (at any depth) replaced, or a key added/removed."""
    paths = []

    def walk(d, prefix):
        if isinstance(d, dict):
            for k, v in d.items():
                paths.append(prefix + (k,))
                walk(v, prefix + (k,))
        elif isinstance(d, list):
            for i, v in enumerate(d):
                paths.append(prefix + (i,))
                walk(v, prefix + (i,))

    walk(base, ())

    def apply(path, value, op):
        import copy

        d = copy.deepcopy(base)
        node = d
        for p in path[:-1]:
            node = node[p]
        last = path[-1]
        if op == 0:
            node[last] = value
        elif op == 1 and isinstance(node, dict):
            del node[last]
        elif isinstance(node, dict):
            node[f"{last}_extra"] = value
        else:
            node[last] = value
        return d

    return st.builds(apply, st.sampled_from(paths), _toml_value, st.integers(0, 2))


def _fuzz_scene(n: int) -> int:
    from acr.twin.scene import parse_scene

    base = _scene_base()
    timed = _Timed()

    @_settings(n)
    @given(_mutations(base))
    def case(d: dict) -> None:
        with timed:
            try:
                parse_scene(d, source="fuzz")
            except (DriverError, EstimationError) as exc:     # SceneError is a DriverConfigError
                assert str(exc) and "\n" not in str(exc)

    case()
    return timed.n


def test_fuzz_scene_files():
    assert _fuzz_scene(FUZZ_CASES) >= FUZZ_CASES // 2


@pytest.mark.slow
def test_fuzz_scene_files_10k():
    assert _fuzz_scene(FUZZ_CASES_SLOW) >= FUZZ_CASES_SLOW // 2


# ----------------------------------------------------------------------------- reference bundles
def _saved_bundle(root: Path):
    from test_control import PointRig, _features
    from acr.daemon.records import ReferenceData
    from acr.daemon.store import ReferenceStore

    img = (np.arange(48 * 64) % 251).astype(np.uint8).reshape(48, 64)
    store = ReferenceStore(root)
    ref_id = store.save_reference(ReferenceData("wall", img, img, np.array([0.0, 0.04, 0.0]), PointRig().intrinsics,
                                                {"x": 0.0, "y": 0.0}, _features(20, 1), _features(20, 2)))
    bundle = root / "wall" / "references" / ref_id
    return store, bundle, {p.name: p.read_bytes() for p in bundle.iterdir()}


def _fuzz_bundles(tmp_path: Path, n: int) -> int:
    store, bundle, original = _saved_bundle(tmp_path / "store")
    names = sorted(original)
    timed = _Timed()

    @_settings(n)
    @given(st.sampled_from(names), st.integers(0, 3), st.integers(0, 1 << 20), st.binary(min_size=1, max_size=16))
    def case(name: str, op: int, at: int, junk: bytes) -> None:
        with timed:
            data = original[name]
            pos = at % (len(data) + 1)
            new = [data[:pos] + junk + data[pos + len(junk):], data[:pos], junk * 50, data + junk][op]
            if name == "manifest.json" and op == 0:       # keep it JSON sometimes: the members' checks
                try:
                    m = json.loads(data)
                    key = sorted(m["members"])[at % len(m["members"])]
                    m["members"][key]["bytes"] = at
                    new = json.dumps(m).encode()
                except Exception:  # noqa: BLE001
                    pass
            (bundle / name).write_bytes(new)
            try:
                store.load_reference("wall")
            except StoreError as exc:                    # CorruptBundleError names file and check
                assert exc.message and "\n" not in exc.message
            finally:
                (bundle / name).write_bytes(data)

    case()
    store.load_reference("wall")                         # intact again
    return timed.n


def test_fuzz_reference_bundles(tmp_path):
    assert _fuzz_bundles(tmp_path, FUZZ_CASES) >= FUZZ_CASES // 2


@pytest.mark.slow
def test_fuzz_reference_bundles_10k(tmp_path):
    assert _fuzz_bundles(tmp_path, FUZZ_CASES_SLOW) >= FUZZ_CASES_SLOW // 2


# ----------------------------------------------------------------------------- K.json
def _k_documents():
    good = {"K": [[3000.0, 0.0, 2999.5], [0.0, 3000.0, 1999.5], [0.0, 0.0, 1.0]], "width": 6000, "height": 4000}
    keys = ["K", "width", "height", "dist", "aux_baseline_ref", "aux_baseline_cur", "rms_px", "calibration", "x"]
    replaced = st.builds(lambda k, v: {**good, k: v}, st.sampled_from(keys), _json)
    matrices = st.lists(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=0, max_size=4),
                        min_size=0, max_size=4).map(lambda K: {**good, "K": K})
    scaled = st.floats(min_value=1e-12, max_value=1e300).map(
        lambda f: {**good, "K": [[f, 0, 2999.5], [0, f, 1999.5], [0, 0, 1]]})
    dist = st.lists(st.floats(-1e7, 1e7), min_size=0, max_size=15).map(lambda d: {**good, "dist": d})
    as_text = st.one_of(replaced, matrices, scaled, dist, _json).map(lambda d: json.dumps(d, allow_nan=True).encode())
    return st.one_of(as_text, st.binary(max_size=300))


def _fuzz_k(tmp_path: Path, n: int) -> int:
    from acr.fileio.camera_file import load_camera_file

    path = tmp_path / "K.json"
    timed = _Timed()

    @_settings(n)
    @given(_k_documents())
    def case(raw: bytes) -> None:
        with timed:
            path.write_bytes(raw)
            try:
                cam = load_camera_file(path)
            except InputError as exc:
                assert str(exc) and "\n" not in str(exc)
                return
            K = cam.intrinsics.K
            assert np.all(np.isfinite(K)) and abs(np.linalg.det(K)) > 0
            assert math.isfinite(cam.intrinsics.horizontal_fov_deg())

    case()
    return timed.n


def test_fuzz_k_json(tmp_path):
    assert _fuzz_k(tmp_path, FUZZ_CASES) >= FUZZ_CASES // 2


@pytest.mark.slow
def test_fuzz_k_json_10k(tmp_path):
    assert _fuzz_k(tmp_path, FUZZ_CASES_SLOW) >= FUZZ_CASES_SLOW // 2
