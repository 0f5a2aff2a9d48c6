"""`acr rig calibrate-hand-eye` through the daemon on the pure twin: X recovered and stored."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from daemon.cli import main
from daemon.control import ReplyError
from estimation.geometry import R_to_rotvec
from estimation.hand_eye import HandEyeEstimate
from test_control import serve_daemon
from twin.scene import load_scene

SCENE = Path(__file__).resolve().parents[1] / "twin" / "scenes" / "ci_small.toml"


@pytest.fixture
def twin_daemon(tmp_path):
    yield from serve_daemon({"rig": {"type": "twin", "scene": "ci_small", "seed": 2}, "sites": {"wall": {}},
                             "recording": {"enabled": False}, "daemon": {"client_timeout_s": 5.0}}, tmp_path)


@pytest.mark.slow            # ~35 s alone on 2 cores: 8 motions, 9 renders, 5 SIFT passes
def test_calibration_recovers_and_stores_x(twin_daemon, capsys):
    """ci_small's X (2.6 deg, 49 mm): rotation within 0.5 deg, translation within 30 mm, the
    stage back where it started, the record the newest in the store."""
    d, client, sock = twin_daemon
    before = client.request("rig_positions")["positions"]
    assert main(["rig", "calibrate-hand-eye", "--json", "--socket", sock]) == 0
    reply = json.loads(capsys.readouterr().out)
    X_true = load_scene(SCENE).T_ee_cam
    est = HandEyeEstimate.from_dict(reply)
    rot_err = math.degrees(float(np.linalg.norm(R_to_rotvec(est.X.R @ X_true.R.T))))
    assert rot_err < 0.5, rot_err
    assert float(np.linalg.norm(est.X.t - X_true.t)) < 0.03
    assert len(reply["report"]["motions"]) == 3 and not reply["report"]["skipped"]
    he_id, doc = d.store.load_hand_eye()
    assert he_id == reply["hand_eye_id"] and doc["source"] == "calibrated"
    after = client.request("rig_positions")["positions"]
    assert after == pytest.approx(before, abs=1e-2)                 # mm / deg: back home
    with pytest.raises(ReplyError, match="rotation must be 0.5-15 deg"):
        client.request("rig_calibrate_hand_eye", rotation_deg=30.0)
