"""The peers benchmarks/change_bench.py compares the detector with (FGCD tables)."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "change_bench.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("change_bench_under_test", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _pair():
    rng = np.random.default_rng(3)
    grey = cv2.GaussianBlur(rng.uniform(60, 200, (200, 240)).astype(np.float32), (0, 0), 2.0)
    ref = np.dstack([grey * 0.9, grey, grey * 0.8]).clip(0, 255).astype(np.uint8)
    shade = np.linspace(0.55, 1.0, 240, dtype=np.float32)[None, :, None]     # a new light: shading only
    cur = (ref.astype(np.float32) * shade).clip(0, 255)
    cur[80:104, 100:124] = (cur[80:104, 100:124] * np.array([0.5, 0.9, 1.3])).clip(0, 255)   # a stain
    truth = np.zeros(grey.shape, bool)
    truth[80:104, 100:124] = True
    return ref, cur.astype(np.uint8), truth


def test_chromaticity_peer_sees_a_stain_under_new_shading(bench):
    ref, cur, truth = _pair()
    valid = np.ones(truth.shape, bool)
    row = bench.peer_row(ref, cur, truth, valid)
    assert row["peer_chroma_oracle_f1"] > 0.8
    assert row["peer_chroma_f1"] > 0.5                       # at its tune-half threshold
    assert row["baseline_oracle_f1"] < row["peer_chroma_oracle_f1"]   # shading fools the grey difference


def test_peers_find_nothing_on_an_unchanged_pair(bench):
    ref, _, truth = _pair()
    sc = bench.peer_scores(ref, ref)
    assert float(sc["chroma"].max()) < bench.PEER_CHROMA_THRESHOLD
    assert float(np.abs(sc["ssim"]).max()) < 1e-3 and float(sc["absdiff"].max()) == 0.0
