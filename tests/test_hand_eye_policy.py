"""i2acr-he on the pure twin: fewer motions than i2acr with a large hand-eye, X learned close to
the truth, and a stored X that makes one motion enough."""
from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from acr.daemon.inspection import InspectionConfig, capture_reference, run_inspection
from acr.daemon.observer import InspectionObserver
from acr.estimation.acr_policy import I2ACRPolicy
from acr.estimation.geometry import R_to_rotvec
from acr.estimation.hand_eye_policy import I2ACRHandEyePolicy
from acr.twin.scene import parse_scene
from acr.twin.twin_rig import TwinRig

SCENE = Path(__file__).resolve().parents[1] / "twin" / "scenes" / "ci_small.toml"
HAND_EYE = {"rotvec_deg": [6.0, -5.0, 3.0], "t_mm": [90.0, -120.0, 60.0]}     # 8.4 deg, 161 mm


@pytest.fixture(scope="module")
def twin_runs():
    d = tomllib.loads(SCENE.read_text())
    d["hand_eye"] = copy.deepcopy(HAND_EYE)
    d["lights"]["inspection"] = dict(d["lights"]["reference"])
    scene = parse_scene(d, source="he-test", base_dir=SCENE.parent)
    config = InspectionConfig(afd_every_iteration=False, reference_planes=False)
    rig = TwinRig(scene, seed=0)
    reference = capture_reference(rig, "he", config, InspectionObserver())
    out = {}
    for name in ("i2acr", "i2acr-he", "stored"):
        rig.set_epoch("inspection")
        rig.disturb(1000, translation_m=0.04, rotation_rad=math.radians(3.0))
        policy = I2ACRPolicy() if name == "i2acr" else \
            I2ACRHandEyePolicy(stored=out["i2acr-he"][1].estimate if name == "stored" else None)
        out[name] = (run_inspection(rig, reference, policy, config, InspectionObserver()), policy)
    return out, scene


def test_learned_hand_eye_saves_motions(twin_runs):
    """i2acr needs 3 motions here (X = I off by 8.4 deg / 161 mm); i2acr-he 2, same final error
    class (both under 1 mm), the second motion with the learned X."""
    runs, _ = twin_runs
    base, (he, pol) = runs["i2acr"][0], runs["i2acr-he"]
    assert base.converged and he.converged
    assert he.iterations < base.iterations, (he.iterations, base.iterations)
    assert he.iterations <= 2
    assert he.final_error_mm < 1.0 and base.final_error_mm < 1.0
    assert [u.source for u in pol.uses][:2] == ["identity", "learned"]
    assert he.hand_eye["uses"][1]["source"] == "learned"
    assert he.per_iteration[1].hand_eye["sigma_rot_deg"] < 1.0


def test_learned_x_is_close_to_the_truth(twin_runs):
    """The X learned from one inspection: rotation within 1.5 deg of the 8.4 deg truth."""
    runs, scene = twin_runs
    est = runs["i2acr-he"][1].estimate
    err = math.degrees(float(np.linalg.norm(R_to_rotvec(est.X.R @ scene.T_ee_cam.R.T))))
    assert err < 1.5, err


def test_stored_hand_eye_makes_one_motion_enough(twin_runs):
    """Seeded by the learned X, the next inspection converges after one motion, no remount."""
    runs, _ = twin_runs
    res, pol = runs["stored"]
    assert res.converged and res.iterations == 1
    assert pol.uses[0].source == "stored"
    assert not pol.remounted
