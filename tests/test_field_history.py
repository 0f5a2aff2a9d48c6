"""What an operator looks at after a year (issue 19): `acr history SITE` names each job's
recording and change map, `--trend` prints the series and writes a PNG plot, `acr inspect
--follow` re-attaches to a running job, `acr camera board --json`."""
from __future__ import annotations

import json
import threading
import time

import cv2
import numpy as np

from test_control import _wait, daemon_env  # noqa: F401 (fixture)
from test_retention import NOW

from acr.daemon.change_history import result_files, trend
from acr.daemon.cli import main
from acr.daemon.records import InspectionResult, Outcome
from acr.daemon.retention import DAY_S
from acr.daemon.store import ReferenceStore


def _results(tmp_path, n=3):
    store = ReferenceStore(tmp_path / "store")
    logs = tmp_path / "logs"
    logs.mkdir()
    for i in range(n):
        rec = logs / f"wall-inspection-{i}.rrd"
        if i:                                        # the oldest recording was deleted by retention
            rec.write_bytes(b"rrd")
        changed = np.zeros((40, 60), bool)
        changed[:4 * (i + 1), :6] = True             # 1 %, 2 %, 3 % of the image
        res = InspectionResult("wall", "i2acr", Outcome.CONVERGED, "stop rule", i + 1, 0.1 * (i + 1), (), {}, None,
                               0.0, 0.0, 20.0 + i, NOW + i * 30 * DAY_S, recording=str(rec),
                               changes={"regions": [], "n_regions": 0, "changed_fraction": float(changed.mean())},
                               change_map=changed)
        store.save_result("wall", res)
    return store, logs


def test_each_result_names_its_recording_and_change_map_and_the_trend_is_its_series(tmp_path):
    store, logs = _results(tmp_path)
    infos = store.results("wall")
    files = [result_files(r) for r in infos]
    assert [f["recording_exists"] for f in files] == [False, True, True]
    assert all(f["change_map"] and cv2.imread(f["change_map"], cv2.IMREAD_GRAYSCALE) is not None for f in files)
    points = trend(infos)
    assert [p.motions for p in points] == [1, 2, 3]
    np.testing.assert_allclose([p.afd_px for p in points], [0.1, 0.2, 0.3])
    np.testing.assert_allclose([p.changed_percent for p in points], [1.0, 2.0, 3.0])
    np.testing.assert_allclose([p.duration_s for p in points], [20.0, 21.0, 22.0])


def test_history_cli_lists_files_and_writes_the_trend_plot(daemon_env, tmp_path, capsys):
    d, client, rig, gate = daemon_env()
    assert _wait(client, client.request("reference_capture", site="wall")["job_id"])["status"] == "done"
    for _ in range(2):
        assert _wait(client, client.request("inspect", site="wall")["job_id"])["status"] == "done"
    sock = str(d.config.daemon.socket_path)
    png = tmp_path / "wall-trend.png"
    assert main(["history", "wall", "--socket", sock, "--trend", "--trend-png", str(png)]) == 0
    out = capsys.readouterr().out
    assert "trend of wall (2 inspections):" in out and f"plot: {png}" in out
    assert out.count("converged") >= 4                # two result lines, two trend lines
    img = cv2.imread(str(png))
    assert img is not None and img.shape[1] == 900 and (img < 250).any()
    assert main(["history", "wall", "--socket", sock, "--json", "--trend", "--trend-png", str(png)]) == 0
    h = json.loads(capsys.readouterr().out)
    assert len(h["trend"]) == 2 and h["trend_png"] == str(png)
    assert all("recording" in r and "change_map" in r for r in h["results"])


def test_follow_reattaches_to_the_running_job(daemon_env, capsys):
    d, client, rig, gate = daemon_env()
    assert _wait(client, client.request("reference_capture", site="wall")["job_id"])["status"] == "done"
    gate.proceed.clear()
    job_id = client.request("inspect", site="wall")["job_id"]        # started by another client (a timer)
    assert gate.at_iteration.wait(10)
    codes = []
    t = threading.Thread(target=lambda: codes.append(main(["inspect", "--follow", "--socket",
                                                           str(d.config.daemon.socket_path), "--json"])))
    t.start()
    time.sleep(0.5)
    assert t.is_alive()                               # waiting on the job
    gate.proceed.set()
    t.join(30)
    assert codes == [0]
    res = json.loads(capsys.readouterr().out)
    assert res["job_id"] == job_id and res["outcome"] == "converged"
    assert main(["inspect", "--follow", "--socket", str(d.config.daemon.socket_path)]) == 5   # nothing runs now


def test_camera_board_json(tmp_path, capsys):
    out = tmp_path / "board.png"
    assert main(["camera", "board", "--board", "chessboard", "--squares-x", "7", "--squares-y", "5",
                 "--square-mm", "30", "--px-per-square", "40", "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["file"] == str(out) and doc["width_px"] == 280 and doc["height_px"] == 200
    assert doc["square_mm"] == 30 and cv2.imread(str(out)) is not None


def test_failure_hook_says_when_the_failed_run_stored_no_result(daemon_env, capsys):
    """The hook (acr-inspect-failed@.service) runs `acr history SITE --limit 1 --fresh-s 2400`:
    after a run refused as busy the newest result is an earlier success, and the hook says so."""
    from test_systemd_units import UNITS, unit_settings

    hook = unit_settings(UNITS / "acr-inspect-failed@.service")["ExecStart"][0]
    fresh = float(hook.split("--fresh-s")[1].split()[0])
    d, client, rig, gate = daemon_env()
    assert _wait(client, client.request("reference_capture", site="wall")["job_id"])["status"] == "done"
    assert _wait(client, client.request("inspect", site="wall")["job_id"])["status"] == "done"
    sock = str(d.config.daemon.socket_path)
    assert main(["history", "wall", "--limit", "1", "--socket", sock, "--fresh-s", str(fresh)]) == 0
    assert "NO RESULT" not in capsys.readouterr().out           # just now: it is this run's
    assert main(["history", "wall", "--limit", "1", "--socket", sock, "--fresh-s", "0"]) == 0
    out = capsys.readouterr().out                               # older than the run: not this run's
    assert "NO RESULT from the failed run" in out and "converged" in out   # old: the success shown as is
