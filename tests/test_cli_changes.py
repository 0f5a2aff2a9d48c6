"""`acr estimate changes` through the real CLI: outputs in CUR's frame, and every bad input."""
import json

import cv2
import numpy as np
import pytest

from acr.daemon.cli import EXIT_USER_ERROR, main
from test_changes import H_SHIFT, PATCH, _changed, _shade, _texture, _warp


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("changes")
    alb = _texture(1)
    cv2.imwrite(str(d / "ref.png"), _shade(alb, 0.8, 0.0))
    cv2.imwrite(str(d / "cur.png"), _warp(_shade(_changed(alb), 0.6, 0.25)))
    (d / "junk.png").write_bytes(b"not a png")
    return d


def _run(args, capsys):
    code = main(["estimate", "changes", *[str(a) for a in args]])
    out, err = capsys.readouterr()
    return code, out, err


def test_writes_the_three_outputs_in_cur_frame(files, capsys):
    out = files / "out"
    code, stdout, err = _run(["--ref", files / "ref.png", "--cur", files / "cur.png", "--out", out,
                              "--distance-m", "3", "--json"], capsys)
    assert code == 0, err
    doc = json.loads(stdout.strip())
    cur = cv2.imread(str(files / "cur.png"))
    cmap = cv2.imread(str(out / "change_map.png"), cv2.IMREAD_UNCHANGED)
    prob = cv2.imread(str(out / "change_prob.png"), cv2.IMREAD_UNCHANGED)
    assert cmap.shape == prob.shape == cur.shape[:2] and cmap.dtype == np.uint8
    assert set(np.unique(cmap)) <= {0, 255}
    assert json.loads((out / "regions.json").read_text())["n_regions"] == doc["n_regions"] == 1
    r = doc["regions"][0]
    assert r["area_px"] == pytest.approx(PATCH[2] * PATCH[3], rel=0.35)   # outlines carry a ~1 px halo
    f = 1.2 * cur.shape[1]                                  # the assumed K
    assert r["area_mm2"] == pytest.approx(r["area_px"] * (3000 / f) ** 2, rel=1e-3)
    assert (cmap == 255).sum() == pytest.approx(r["area_px"], rel=0.05)
    assert doc["intrinsics"] == "assumed"
    assert np.abs(np.array(doc["H_cur_ref"]) - H_SHIFT).max() < 0.05


@pytest.mark.parametrize("change, message", [
    ({"--ref": "missing.png"}, "no such file"),
    ({"--cur": "junk.png"}, "not a decodable image"),
    ({"--out": "ref.png"}, "not a folder"),
    ({"--distance-m": "-2"}, "--distance-m"),
    ({"--intrinsics": "K_small.json"}, "does not match the intrinsics"),
    ({"--intrinsics": "nothere.json"}, "cannot read intrinsics"),
])
def test_bad_inputs_exit_with_one_line(files, capsys, change, message):
    (files / "K_small.json").write_text(json.dumps({"K": [[500, 0, 50], [0, 500, 40], [0, 0, 1]],
                                                    "width": 100, "height": 80}))
    args = {"--ref": "ref.png", "--cur": "cur.png", "--out": "out_bad"}
    args.update(change)
    argv = [x for k, v in args.items() for x in (k, files / v if k != "--distance-m" else v)]
    code, out, err = _run(argv, capsys)
    assert code == EXIT_USER_ERROR
    assert out == "" and len(err.strip().splitlines()) == 1 and message in err
    assert "Traceback" not in err
