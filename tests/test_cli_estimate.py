"""`acr estimate pose` through the real CLI: the success path and every bad-input path."""
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from acr.daemon import exit_codes
from acr.daemon.cli import EXIT_USER_ERROR, main
from acr.estimation.geometry import direction_error_deg, rotation_error_deg, rotvec_to_R
from planar_scene import building, default_intrinsics, light_from, render

REPO = Path(__file__).resolve().parent.parent
INTR = default_intrinsics(480, 320)
R_TRUE = rotvec_to_R(np.radians([0.4, -0.9, 0.2]))
T_TRUE = np.array([0.06, 0.01, 0.02])


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("pose")
    scene = building(3)
    a, _ = render(scene, INTR, np.eye(3), np.zeros(3), light_from(0, 60), seed=1)
    b, _ = render(scene, INTR, R_TRUE, T_TRUE, light_from(0, 60), seed=2)
    cv2.imwrite(str(d / "ref.png"), a)
    cv2.imwrite(str(d / "cur.png"), b)
    (d / "K.json").write_text(json.dumps(INTR.to_dict()))
    return d


def _run(args, capsys):
    code = main(["estimate", "pose", *args])
    out, err = capsys.readouterr()
    return code, out, err


def _base(d, **over):
    args = {"--ref": d / "ref.png", "--cur": d / "cur.png", "--intrinsics": d / "K.json"}
    args.update(over)
    return [str(x) for kv in args.items() for x in kv]


def test_json_success_path_reports_the_pose(files, capsys):
    code, out, err = _run(_base(files) + ["--json"], capsys)
    assert code == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 1
    obj = json.loads(lines[0])
    assert {"R", "t", "method", "n_matches", "planes", "seconds"} <= set(obj)
    assert obj["method"] == "i2pe" and obj["planes"] >= 1 and obj["n_matches"] > 50
    # Fallback planes, 480 px. Bounds: 1.5 x the worst over n = 8 render-noise seed pairs of this
    # pair (benchmarks/tolerances.py): 0.034 deg and 0.47 deg (this pair 0.015, 0.32).
    assert rotation_error_deg(np.array(obj["R"]), R_TRUE) < 0.05
    assert direction_error_deg(np.array(obj["t"]), T_TRUE) < 0.7
    assert np.linalg.norm(obj["t"]) == pytest.approx(1.0)


# 1.5 x the worst rotation error over 8 seed pairs: 5pt 1.18 deg (a heavy tail: median 0.48,
# this pair 0.045), deh 0.47 deg (this pair 0.38).
@pytest.mark.parametrize("method, bound_deg", [("5pt", 1.8), ("deh", 0.7)])
def test_baselines_report_zero_planes(files, capsys, method, bound_deg):
    code, out, _ = _run(_base(files) + ["--method", method, "--json"], capsys)
    obj = json.loads(out)
    assert code == 0 and obj["method"] == method and obj["planes"] == 0
    assert rotation_error_deg(np.array(obj["R"]), R_TRUE) < bound_deg


def test_the_installed_acr_entry_point_runs(files):
    exe = REPO / ".venv" / "bin" / "acr"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "acr.daemon.cli"]
    p = subprocess.run(cmd + ["estimate", "pose"] + _base(files) + ["--json"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["method"] == "i2pe"
    p = subprocess.run(cmd + ["estimate", "pose"] + _base(files, **{"--ref": files / "nope.png"}),
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == EXIT_USER_ERROR
    assert p.stderr.strip().count("\n") == 0 and "no such file" in p.stderr and "Traceback" not in p.stderr


def _one_line_error(code, err, needle, expected=EXIT_USER_ERROR):
    assert code == expected
    line = err.strip()
    assert "\n" not in line and "Traceback" not in line
    assert needle in line, line


def test_missing_image(files, capsys):
    _one_line_error(*_run(_base(files, **{"--cur": files / "missing.png"}), capsys)[::2], "cur image")


def test_corrupt_image(files, capsys):
    bad = files / "corrupt.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    _one_line_error(*_run(_base(files, **{"--ref": bad}), capsys)[::2], "not a decodable image")


def test_size_disagrees_with_intrinsics(files, capsys):
    small = files / "small.png"
    cv2.imwrite(str(small), np.zeros((100, 120), np.uint8))
    _one_line_error(*_run(_base(files, **{"--cur": small}), capsys)[::2], "size 120x100 does not match")


@pytest.mark.parametrize("content,needle", [
    ("{not json", "not valid JSON"),
    ('{"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "width": 480}', "missing key 'height'"),
    ('{"K": [[1, 0], [0, 1]], "width": 480, "height": 320}', "3x3"),
    ('{"K": [[500, 0, 240], [0, 500, 160], [0, 0, 1]], "width": 480, "height": 320, "focal": 1}', "unknown key 'focal'"),
])
def test_malformed_intrinsics(files, capsys, content, needle):
    k = files / "bad_K.json"
    k.write_text(content)
    _one_line_error(*_run(_base(files, **{"--intrinsics": k}), capsys)[::2], needle)


def test_too_few_features(files, capsys):
    blank = files / "blank.png"
    cv2.imwrite(str(blank), np.full((INTR.height, INTR.width), 128, np.uint8))
    # the images are valid, the estimation fails: "failed" (docs/CLI.md), not a usage error
    _one_line_error(*_run(_base(files, **{"--cur": blank}), capsys)[::2], "keypoints found", exit_codes.FAILED)


def test_unknown_method(files, capsys):
    _one_line_error(*_run(_base(files) + ["--method", "sift"], capsys)[::2], "--method 'sift': unknown")


def test_aux_images_must_come_in_pairs(files, capsys):
    _one_line_error(*_run(_base(files) + ["--ref-aux", str(files / "ref.png")], capsys)[::2], "together")
