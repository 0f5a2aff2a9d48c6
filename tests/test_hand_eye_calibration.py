"""`acr rig calibrate-hand-eye` through the daemon on the pure twin: X recovered and stored."""
from __future__ import annotations

import json
import math
import threading
from pathlib import Path

import numpy as np
import pytest

from daemon.cli import main
from daemon.config import parse_config
from daemon.control import ControlClient, ReplyError
from daemon.procedures import default_procedures
from daemon.service import Daemon
from estimation.geometry import R_to_rotvec
from estimation.hand_eye import HandEyeEstimate
from test_control import _wait_idle
from twin.scene import load_scene

SCENE = Path(__file__).resolve().parents[1] / "twin" / "scenes" / "ci_small.toml"


@pytest.fixture
def twin_daemon(tmp_path):
    data = {"rig": {"type": "twin", "scene": "ci_small", "seed": 2}, "sites": {"wall": {}},
            "recording": {"enabled": False}, "daemon": {"client_timeout_s": 5.0}}
    cfg = parse_config(data, tmp_path / "acr.toml", env={})
    d = Daemon(cfg, procedures=default_procedures())
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    client = _wait_idle(ControlClient(cfg.daemon.socket_path, timeout=90), timeout=120)
    yield d, client, str(cfg.daemon.socket_path)
    d.request_stop("test end")
    t.join(30)
    assert not t.is_alive()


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
