"""The rig's hand-eye record in the reference store: round trip, newest wins, corruption refused."""
from __future__ import annotations

import json

import numpy as np
import pytest

from daemon.errors import CorruptBundleError, StoreError
from daemon.store import HAND_EYE_DIR, ReferenceStore
from estimation.geometry import Pose, rotvec_to_R
from estimation.hand_eye import HandEyeEstimate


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
