"""The rig's hand-eye record in the reference store: round trip, newest wins, corruption refused."""
from __future__ import annotations

import json

import numpy as np
import pytest

from acr.daemon.errors import CorruptBundleError, StoreError
from acr.daemon.store import HAND_EYE_DIR, ReferenceStore
from acr.estimation.geometry import Pose, rotvec_to_R
from acr.estimation.hand_eye import HandEyeEstimate


def _estimate(deg: float) -> HandEyeEstimate:
    X = Pose(rotvec_to_R(np.radians([deg, -1.0, 0.5])), np.array([0.05, -0.1, 0.02]))
    return HandEyeEstimate(X, np.diag([1e-5] * 3 + [1e-4] * 3), 1, 2, 0.8)


def test_round_trip_and_newest_wins(tmp_path):
    store = ReferenceStore(tmp_path)
    assert store.load_hand_eye() is None
    a = store.save_hand_eye({**_estimate(2.0).to_dict(), "source": "learned", "site": "north"})
    b = store.save_hand_eye({**_estimate(3.0).to_dict(), "source": "calibrated"})
    he_id, doc = store.load_hand_eye()
    assert he_id == b and a != b
    est = HandEyeEstimate.from_dict(doc)
    assert np.allclose(est.X.matrix(), _estimate(3.0).X.matrix(), atol=1e-15)
    assert np.allclose(est.cov, _estimate(3.0).cov) and doc["source"] == "calibrated"
    assert store.list_sites() == []              # not mistaken for a site


def test_corrupt_record_is_refused(tmp_path):
    store = ReferenceStore(tmp_path)
    he_id = store.save_hand_eye({**_estimate(2.0).to_dict(), "source": "learned"})
    path = tmp_path / HAND_EYE_DIR / he_id / "hand_eye.json"
    doc = json.loads(path.read_text())
    doc["X"]["t"][0] = 0.5                      # a changed number, same length class
    path.write_text(json.dumps(doc, indent=1))
    with pytest.raises(CorruptBundleError, match="checksum"):
        store.load_hand_eye()


def test_bad_record_is_refused_before_writing(tmp_path):
    store = ReferenceStore(tmp_path)
    with pytest.raises(StoreError, match="'X' and 'cov'"):
        store.save_hand_eye({"source": "learned"})
    with pytest.raises(StoreError, match="finite JSON"):
        store.save_hand_eye({**_estimate(2.0).to_dict(), "rms": float("nan")})
    assert store.load_hand_eye() is None


def test_malformed_estimate_names_the_problem():
    d = _estimate(2.0).to_dict()
    d["cov"] = [[1.0]]
    with pytest.raises(Exception, match="6x6 cov"):
        HandEyeEstimate.from_dict(d)


def _result(hand_eye: dict | None):
    from acr.daemon.records import InspectionResult, Outcome

    return InspectionResult("north", "i2acr-he", Outcome.CONVERGED, "", 2, 0.2, (), {}, None, 1.0, 1.0, 1.0, 0.0,
                            hand_eye=hand_eye)


def test_learned_hand_eye_is_kept_with_a_floor_and_seeds_the_next(tmp_path):
    """An i2acr-he result with a consistent estimate learned from pairs is stored (sigma floored
    at 0.1 deg / 3 mm) and is what the next inspection loads; a remount is reported; a result
    without pairs, or inconsistent, stores nothing."""
    from acr.daemon.hand_eye import keep_learned_hand_eye, load_stored_hand_eye

    store = ReferenceStore(tmp_path)
    assert load_stored_hand_eye(store) == (None, "")
    final = {**_estimate(2.0).to_dict(), "n_motion_pairs": 0}
    assert keep_learned_hand_eye(store, _result({"final": final, "final_consistent": True}), "r1") == []
    assert keep_learned_hand_eye(store, _result({"final": _estimate(2.0).to_dict(), "final_consistent": False}), "r1") == []
    assert keep_learned_hand_eye(store, _result(None), "r1") == []
    assert store.load_hand_eye() is None
    notes = keep_learned_hand_eye(store, _result({"final": _estimate(2.0).to_dict(), "final_consistent": True,
                                                  "remounted": True, "remount_reason": "rotation changed by 2 deg"}), "r2")
    assert "remount detected in north/r2: rotation changed by 2 deg" in notes[0] and "learned in north/r2" in notes[1]
    est, problem = load_stored_hand_eye(store)
    assert problem == "" and np.allclose(est.X.matrix(), _estimate(2.0).X.matrix())
    assert np.degrees(est.sigma_rot_rad) == pytest.approx(np.hypot(np.degrees(np.sqrt(1e-5)), 0.1), rel=1e-6)
    assert est.sigma_t_m == pytest.approx(np.hypot(1e-2, 3e-3), rel=1e-6)


def test_corrupt_stored_hand_eye_is_reported_not_used(tmp_path):
    from acr.daemon.hand_eye import load_stored_hand_eye

    store = ReferenceStore(tmp_path)
    he_id = store.save_hand_eye({**_estimate(2.0).to_dict(), "source": "learned"})
    (tmp_path / HAND_EYE_DIR / he_id / "hand_eye.json").write_text("{}")
    est, problem = load_stored_hand_eye(store)
    assert est is None and "checksum failed" in problem and "learning it again" in problem
