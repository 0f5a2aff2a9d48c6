"""How fast a CiA 402 drive's TPDO silence is seen, on the emulated rig (issue 18 target:
detected within 0.8 s, worst of 20 trials on a loaded machine).

Each trial moves axis x (a CiA 402 drive on the virtual CAN bus) far, silences its TPDOs 0.4 s
into the move (``inject_pdo_silence``: heartbeats go on), and times, from the injection:
``detected`` (the driver stores the CommunicationError naming the TPDO1 timeout) and ``ended``
(``move_axes`` raised, every axis stopped: the deceleration ramp included). Between trials the
injection is cleared and the rig re-armed.

    nice -n 5 .venv/bin/python benchmarks/tpdo_silence.py --trials 20
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from acr.drivers.errors import CommunicationError  # noqa: E402
from acr.daemon.emulated_rig import EmulatedRig  # noqa: E402

INJECT_AFTER_S = 0.4
FAR_M = 0.08
TARGET_S = 0.8


def trial(rig: EmulatedRig) -> tuple[float, float, str]:
    axis = rig.axes["x"]
    emu = rig.emulators["x"]
    detected: list[float] = []
    store = axis._store_locked                 # the driver's one place that records an error

    def timed_store(error):
        if not detected:
            detected.append(time.monotonic())
        store(error)

    axis._store_locked = timed_store
    outcome: dict = {}

    def move() -> None:
        try:
            rig.move_axes({"x": FAR_M if abs(rig.axis_positions()["x"]) < FAR_M / 2 else 0.0}, timeout=30)
            outcome["error"] = "the move finished"
        except CommunicationError as exc:
            outcome["error"] = str(exc)
        outcome["t"] = time.monotonic()

    t = threading.Thread(target=move)
    t.start()
    time.sleep(INJECT_AFTER_S)
    t0 = time.monotonic()
    emu.inject_pdo_silence()
    t.join(30)
    axis._store_locked = store
    emu.clear_injections()
    time.sleep(0.3)
    rig.clear_interrupt()
    rig.rearm()
    det = (detected[0] - t0) if detected else float("nan")
    return det, outcome.get("t", float("nan")) - t0, outcome.get("error", "")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=20)
    args = ap.parse_args()
    rig = EmulatedRig(seed=7)
    try:
        rig.enable_all()
        dets, ends = [], []
        for i in range(args.trials):
            det, end, err = trial(rig)
            dets.append(det)
            ends.append(end)
            print(f"trial {i + 1:2d}: detected {det:.3f} s, ended {end:.3f} s  load {os.getloadavg()[0]:.1f}  {err[:90]}")
    finally:
        rig.shutdown()
    print(f"n={len(dets)} detected: median {statistics.median(dets):.3f} s, worst {max(dets):.3f} s "
          f"(target <= {TARGET_S} s); ended: median {statistics.median(ends):.3f} s, worst {max(ends):.3f} s; "
          f"load {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    return 0 if max(dets) <= TARGET_S else 1


if __name__ == "__main__":
    sys.exit(main())
