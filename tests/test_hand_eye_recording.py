"""The recording of an i2acr-he inspection: X and its 1-sigma per iteration."""
from __future__ import annotations

import numpy as np

from acr.daemon.observer import ObserverGroup
from acr.daemon.recorder import RerunRecorder
from test_recorder import NOW, column, run_inspection


def _state(i: int) -> dict:
    est = {"rotvec_deg": [3.0, 4.0, 0.0], "t_mm": [60.0, 0.0, 80.0], "sigma_rot_deg": 0.5 / (i + 1),
           "sigma_t_mm": 40.0 / (i + 1)}
    return {"iteration": i, "source": "identity" if i == 0 else "learned", "reason": "",
            "rotvec_deg": [0.0, 0.0, 0.0] if i == 0 else est["rotvec_deg"], "t_mm": [0.0, 0.0, 0.0] if i == 0 else est["t_mm"],
            "estimate": est}


def test_hand_eye_and_sigma_per_iteration(tmp_path):
    rec = RerunRecorder(tmp_path, "north-wall", image_max_side=64, now=NOW)
    run_inspection(ObserverGroup(rec), hand_eye=[_state(i) for i in range(4)])
    assert column(rec.path, "/metrics/hand_eye/sigma_rotation_deg", "iteration") == [0, 1, 2, 3]
    sig = np.concatenate(column(rec.path, "/metrics/hand_eye/sigma_rotation_deg", "Scalars:scalars"))
    assert np.allclose(sig, [0.5, 0.25, 0.5 / 3, 0.125])
    assert np.allclose(np.concatenate(column(rec.path, "/metrics/hand_eye/rotation_deg", "Scalars:scalars")), 5.0)
    assert np.allclose(np.concatenate(column(rec.path, "/metrics/hand_eye/translation_mm", "Scalars:scalars")), 100.0)
    texts = [t for t in column(rec.path, "/log", "TextLog:text") if "hand-eye" in str(t)]
    assert any("hand-eye learned" in str(t) and "1 sigma 0.25 deg / 20 mm" in str(t) for t in texts), texts


def test_no_hand_eye_entities_for_x_identity_policies(tmp_path):
    rec = RerunRecorder(tmp_path, "north-wall", image_max_side=64, now=NOW)
    run_inspection(ObserverGroup(rec))
    assert column(rec.path, "/metrics/hand_eye/rotation_deg", "iteration") == []
