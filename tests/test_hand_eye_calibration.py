"""`acr rig calibrate-hand-eye` through the daemon on the pure twin: X recovered and stored."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from acr.daemon.cli import main
from acr.daemon.control import ReplyError
from acr.estimation.geometry import R_to_rotvec
from acr.estimation.hand_eye import HandEyeEstimate
from test_control import _wait, serve_daemon
from acr.twin.scene import load_scene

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


@pytest.fixture
def he_daemon(tmp_path):
    yield from serve_daemon({"rig": {"type": "twin", "scene": "ci_small", "seed": 4}, "sites": {"wall": {}},
                             "policy": {"method": "i2acr-he"}, "recording": {"enabled": False},
                             "daemon": {"client_timeout_s": 5.0}}, tmp_path)


@pytest.mark.slow            # ~3 inspections' worth on 2 cores
def test_daemon_keeps_the_learned_hand_eye_and_seeds_the_next_inspection(he_daemon):
    """method = "i2acr-he": the first inspection learns X from its pairs and the daemon stores it
    (source learned, rotation within 2 deg of ci_small's 2.6 deg); the second starts from it as
    its prior and ends with a smaller sigma."""
    d, client, sock = he_daemon
    assert _wait(client, client.request("reference_capture", site="wall")["job_id"], 300)["status"] == "done"
    client.request("sim_lighting", epoch="inspection")
    client.request("sim_disturb", seed=3)
    first = _wait(client, client.request("inspect", site="wall")["job_id"], 600)
    assert first["status"] == "done", first
    found = d.store.load_hand_eye()
    assert found is not None, first
    he_id, doc = found
    assert doc["source"] == "learned" and doc["site"] == "wall" and doc["n_motion_pairs"] >= 1
    X_true = load_scene(SCENE).T_ee_cam
    est = HandEyeEstimate.from_dict(doc)
    assert math.degrees(float(np.linalg.norm(R_to_rotvec(est.X.R @ X_true.R.T)))) < 2.0
    client.request("sim_disturb", seed=5)
    second = _wait(client, client.request("inspect", site="wall")["job_id"], 600)
    result, _ = d.store.load_result("wall", second["result_id"])
    he = result["hand_eye"]
    assert he["stored_used"] and not he["remounted"], he
    assert he["stored_sigma_rot_deg"] == pytest.approx(doc["sigma_rot_deg"], rel=1e-9)
    assert he["final"]["sigma_rot_deg"] < he["stored_sigma_rot_deg"]      # the second run added its pairs
    assert he["uses"][0]["source"] in ("stored", "identity")               # stored when already usable
