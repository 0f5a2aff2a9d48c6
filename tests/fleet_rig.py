"""A rig daemon for the fleet tests, run as its own process (so that it can be killed -9):
the real ``Daemon`` (state machine, control socket, store, fleet link) with in-test procedures
on test_control's PointRig, which take a second, not the emulated rig's tens of seconds.

    python tests/fleet_rig.py CONFIG.toml

$ACR_TEST_ITERATION_S: time per ACR iteration (default 0.1 s; 3 iterations); each job writes a
recording of $ACR_TEST_RECORDING_BYTES random bytes (default 200 kB) into the logs directory.
"""
from __future__ import annotations

import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from acr.daemon.config import load_config  # noqa: E402
from acr.daemon.observer import InspectionObserver, IterationContext  # noqa: E402
from acr.daemon.procedures import Procedures  # noqa: E402
from acr.daemon.records import InspectionResult, IterationRecord, Outcome  # noqa: E402
from acr.daemon.service import Daemon  # noqa: E402
from acr.daemon.store import ReferenceStore  # noqa: E402
from acr.estimation.changes import ChangeRegion  # noqa: E402
from acr.estimation.geometry import Pose  # noqa: E402
from test_control import PointRig, capture_point_reference  # noqa: E402

ITERATIONS = 3


class FileRecorder(InspectionObserver):
    """Stands in for the Rerun recorder: one file of random bytes per job."""

    def __init__(self, logs_dir: Path, site: str, kind: str, size: int) -> None:
        self.path = str(logs_dir / f"{site}-{kind}-{time.time_ns()}.rrd")
        self.size = size

    def close(self) -> None:
        with open(self.path, "wb") as f:
            f.write(np.random.default_rng().bytes(self.size))


def procedures() -> Procedures:
    step_s = float(os.environ.get("ACR_TEST_ITERATION_S", "0.1"))
    size = int(os.environ.get("ACR_TEST_RECORDING_BYTES", "200000"))

    def run_inspection(rig, ref, config, observer, hand_eye=None):
        started = time.time()
        observer.on_phase("iterating", "test")
        records = []
        for i in range(1, ITERATIONS + 1):
            deadline = time.monotonic() + step_s
            while time.monotonic() < deadline:
                if observer.should_abort():
                    return InspectionResult(ref.site, "test", Outcome.ABORTED, "operator abort", i - 1, 1.0,
                                            tuple(records), rig.axis_positions(), None, 0, 0, time.time() - started,
                                            started)
                time.sleep(0.01)
            rig.move_relative(Pose(np.eye(3), np.array([0.001, 0, 0])))
            rec = IterationRecord(i, np.eye(3), np.zeros(3), 0.001, 50, 2, None, rig.axis_positions(), 4.0 / i, 0.0, 0.0)
            records.append(rec)
            observer.on_iteration(IterationContext(rec, ref, None, None, None))
        square = np.array([[10.0, 10.0], [15.0, 10.0], [15.0, 12.5], [10.0, 12.5]])
        changes = {"regions": [ChangeRegion(1, square, square, 12.5, None, (12.5, 11.25), 0.9).to_json()]}
        return InspectionResult(ref.site, "test", Outcome.CONVERGED, "stop rule", ITERATIONS, 4.0 / ITERATIONS,
                                tuple(records), rig.axis_positions(), np.full((48, 64), 90, np.uint8), 0, 0,
                                time.time() - started, started, changes=changes,
                                change_map=np.zeros((48, 64), bool))

    return Procedures(open_store=ReferenceStore, build_rig=lambda cfg: PointRig(),
                      make_recorder=lambda cfg, site, kind: FileRecorder(cfg.daemon.logs_dir, site, kind, size),
                      capture_reference=capture_point_reference, run_inspection=run_inspection)


def main() -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    logging.getLogger("acr.daemon.fleet").setLevel(logging.DEBUG)
    return Daemon(load_config(sys.argv[1]), procedures=procedures()).run()


if __name__ == "__main__":
    sys.exit(main())
