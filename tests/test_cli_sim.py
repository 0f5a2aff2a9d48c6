"""`acr sim run` (daemon/commands/sim.py) through the real entry point: JSON fields with numbers,
the Rerun recording, the human output, and one-line errors naming the scene key."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from acr.daemon import exit_codes
from acr.daemon.cli import main

CI_SCENE = Path(__file__).resolve().parent.parent / "twin" / "scenes" / "ci_small.toml"


def test_sim_run_json_and_recording(tmp_path, capsys):
    rc = main(["sim", "run", "--scene", str(CI_SCENE), "--json", "--seed", "2", "--recording", str(tmp_path)])
    out = capsys.readouterr().out
    d = json.loads(out)                   # exactly one JSON object on stdout
    assert rc == 0 and d["converged"] is True, d["reason"]
    for key in ("iterations", "afd_px", "final_error_mm", "final_error_deg", "sim_seconds", "compute_seconds",
                "converged", "per_iteration"):
        assert key in d
    assert 1 <= d["iterations"] <= 6
    assert len(d["per_iteration"]) == d["iterations"] + 1
    assert d["per_iteration"][0]["true_error_mm"] == pytest.approx(40.0, abs=5.0)   # 40 mm ee + 3 deg x hand-eye lever
    assert d["final_error_mm"] < 3.0 and d["final_error_deg"] < 0.06
    assert 0 < d["afd_px"] < 0.5
    assert d["sim_seconds"] > 0 and d["compute_seconds"] > 0
    # the twin's truth beside the estimate (issue 17 item 5)
    assert 0 <= d["true_displacement_px"] < 0.5 <= d["per_iteration"][0]["true_displacement_px"]
    assert d["true_displacement_max_px"] >= d["true_displacement_px"]
    assert d["true_error_mm"] == d["final_error_mm"] and d["true_error_deg"] == d["final_error_deg"]
    assert all(r["true_displacement_max_px"] >= r["true_displacement_px"] for r in d["per_iteration"])
    rec = Path(d["recording"])
    assert rec.parent == tmp_path and rec.suffix == ".rrd" and rec.stat().st_size > 10_000


def _bad_scene(tmp_path: Path, old: str, new: str) -> Path:
    text = CI_SCENE.read_text()
    assert old in text
    p = tmp_path / "bad.toml"
    p.write_text(text.replace(old, new, 1))
    return p


def test_bad_scene_file_is_one_line_naming_the_key(tmp_path, capsys):
    p = _bad_scene(tmp_path, "width = 640", "width = -640")
    rc = main(["sim", "run", "--scene", str(p)])
    err = capsys.readouterr().err.strip()
    assert rc == exit_codes.CONFIG
    assert len(err.splitlines()) == 1 and err.startswith("acr: error:")
    assert "width" in err


def test_unknown_scene_key_and_missing_file(tmp_path, capsys):
    p = _bad_scene(tmp_path, "hfov_deg = 50.0", "hfov_deg = 50.0\nfocal_mm = 35")
    assert main(["sim", "run", "--scene", str(p)]) == exit_codes.CONFIG
    err = capsys.readouterr().err
    assert "focal_mm" in err and err.count("\n") == 1
    assert main(["sim", "run", "--scene", str(tmp_path / "nope.toml")]) == exit_codes.CONFIG
    assert "nope.toml" in capsys.readouterr().err


def test_unknown_method_is_refused_by_the_parser(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["sim", "run", "--scene", str(CI_SCENE), "--method", "bisect"])
    assert exc.value.code == 2
    assert "bisect" in capsys.readouterr().err
