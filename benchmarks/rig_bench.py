"""Emulated-rig figures: move completion vs emulated motion time, idle/wait CPU, fault reaction.

Runs the real drivers (CiA402Axis, ModbusAxis, TriggerBoard) against the device emulators
(daemon/emulated_rig.py). Targets (issue 4): a six-axis move is in position within the
emulated motion time + 100 ms; < 2 % of a core while holding or waiting for a move; every
injected fault ends with all axes stopped and an error naming device, axis and cause within 1 s.

    .venv/bin/python benchmarks/rig_bench.py [--moves 5] [--hold-s 5]

CPU is the whole process (drivers AND emulators, which on a real rig run in the devices), so
it is an upper bound on the drivers' share; a per-thread breakdown is written too.
Writes benchmarks/results/rig_bench.json.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import resource
import threading
import time
from pathlib import Path

import numpy as np

from acr.daemon.emulated_rig import EmulatedRig
from acr.drivers.errors import DriverError
from acr.firmware_protocols.motion_profile import trapezoid_duration
from acr.estimation.geometry import Pose, rotvec_to_R
from acr.firmware_protocols.trigger.emulator import TriggerFault

OUT = Path(__file__).resolve().parent / "results" / "rig_bench.json"


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _driver_threads(rig: EmulatedRig) -> set[int]:
    """Idents of the threads that run driver code (the rest belongs to the emulators)."""
    idents = set()
    for t in threading.enumerate():
        if t.name == "MainThread" or t.name.startswith(("axis-wait", "axis-stop", "hb-watch")):
            idents.add(t.ident)
    for ax in rig.axes.values():
        net = getattr(ax, "_network", None)           # CiA402Axis: its canopen notifier thread
        notifier = getattr(net, "notifier", None)
        for r in getattr(notifier, "_readers", []):
            if isinstance(r, threading.Thread):
                idents.add(r.ident)
    return idents


def _split_cpu(rig: EmulatedRig) -> tuple[float, float]:
    """(driver, emulator) CPU seconds so far, from each live thread's CPU clock."""
    drivers = _driver_threads(rig)
    d = e = 0.0
    for t in threading.enumerate():
        try:
            c = time.clock_gettime(time.pthread_getcpuclockid(t.ident))
        except (OSError, TypeError):
            continue
        if t.ident in drivers:
            d += c
        else:
            e += c
    return d, e


class CpuWindow:
    """CPU percent of one core over a window: whole process, driver threads, emulator threads."""

    def __init__(self, rig: EmulatedRig) -> None:
        self.rig = rig
        self.c0, self.w0 = _cpu_s(), time.monotonic()
        self.d0, self.e0 = _split_cpu(rig)

    def result(self) -> dict:
        dt = time.monotonic() - self.w0
        d1, e1 = _split_cpu(self.rig)
        return {"process": round((_cpu_s() - self.c0) / dt * 100, 2),
                "driver_threads": round((d1 - self.d0) / dt * 100, 2),
                "emulator_threads": round((e1 - self.e0) / dt * 100, 2), "window_s": round(dt, 2)}


def _motion_time(rig: EmulatedRig, targets: dict[str, float]) -> float:
    """Emulated time to 'in position': slowest axis profile + its settle time."""
    worst = 0.0
    for n, v in targets.items():
        m = rig.scene.rig.motion[n]
        d = v - rig.stage.plant(n).position()
        worst = max(worst, trapezoid_duration(d, m.speed, m.accel) + m.settle_s)
    return worst


def bench_moves(rig: EmulatedRig, n: int) -> dict:
    rng = np.random.default_rng(0)
    rows = []
    for i in range(n):
        T_ee_new = Pose(rotvec_to_R(rng.normal(0, math.radians(1.0), 3)), rng.normal(0, 0.003, 3))
        q = rig.axis_positions()
        inv = rig.chain.inverse(rig.chain.forward(q) @ T_ee_new, initial=q)
        emulated = _motion_time(rig, inv.positions)
        t0 = time.monotonic()
        rig.move_relative(T_ee_new, timeout=10.0)
        wall = time.monotonic() - t0
        rows.append({"emulated_s": round(emulated, 4), "in_position_s": round(wall, 4),
                     "overhead_ms": round((wall - emulated) * 1e3, 1)})
    over = [r["overhead_ms"] for r in rows]
    return {"moves": rows, "overhead_ms_max": max(over), "overhead_ms_median": float(np.median(over)),
            "target_ms": 100.0, "ok": max(over) < 100.0}


def _cpu_during_move(rig: EmulatedRig, targets: dict[str, float]) -> dict:
    """CPU while the owner waits for a move (the first 0.2 s, the command traffic, excluded)."""
    done = threading.Event()
    result = {}

    def measure():
        time.sleep(0.2)
        win = CpuWindow(rig)
        done.wait()
        result["wait"] = win.result()

    th = threading.Thread(target=measure, name="bench-measure")
    th.start()
    rig.move_axes(targets, timeout=30.0)
    done.set()
    th.join()
    rig.move_axes({n: 0.0 for n in rig.axes}, timeout=30.0)
    return result["wait"]


def bench_cpu(rig: EmulatedRig, hold_s: float) -> dict:
    time.sleep(0.5)
    w = CpuWindow(rig)
    time.sleep(hold_s)
    hold = w.result()
    short = _cpu_during_move(rig, {"x": 0.05, "y": -0.04, "z": 0.05, "yaw": math.radians(10),
                                   "pitch": math.radians(-8), "roll": math.radians(8)})        # ~2.5 s
    long = _cpu_during_move(rig, {"x": 0.15, "y": -0.12, "z": 0.15, "yaw": math.radians(25),
                                  "pitch": math.radians(-18), "roll": math.radians(18)})      # ~6.5 s
    waits = (short, long)
    return {"hold_percent_core": hold, "wait_percent_core": short, "wait_long_move_percent_core": long,
            "target_percent": 2.0,
            "ok_driver_threads": hold["driver_threads"] < 2.0 and all(w["driver_threads"] < 2.0 for w in waits),
            "ok_whole_process": hold["process"] < 2.0 and all(w["process"] < 2.0 for w in waits)}


def _recover(rig: EmulatedRig) -> None:
    for emu in rig.emulators.values():
        emu.clear_injections()
    rig.trigger_emulator.set_fault(TriggerFault.NONE)
    rig.enable_all()         # waits for a settling drive itself (no sleep)
    rig.move_axes({n: 0.0 for n in rig.axes}, timeout=20.0)


def bench_faults(rig: EmulatedRig) -> dict:
    targets = {"x": 0.03, "y": -0.03, "z": 0.03, "yaw": math.radians(8), "pitch": math.radians(-8),
               "roll": math.radians(8)}
    cases = []
    for axis in rig.axes:
        emu = rig.emulators[axis]
        off = emu.inject_off_bus if hasattr(emu, "inject_off_bus") else emu.inject_silent
        for cause, inject in (("drops off the bus", off), ("enters fault", emu.inject_fault),
                              ("stalls", emu.inject_stall)):
            cases.append((axis, cause, inject))
    rows = []
    for axis, cause, inject in cases:
        mark = {}

        def fire(inject=inject):
            mark["t"] = time.monotonic()
            inject()

        timer = threading.Timer(0.3, fire)
        timer.start()
        try:
            rig.move_axes(targets, timeout=10.0)
            err, named, cls = "no error raised", False, ""
        except DriverError as exc:
            err, named, cls = str(exc), exc.axis == axis and bool(exc.device), type(exc).__name__
        t_err = time.monotonic() - mark.get("t", time.monotonic())
        time.sleep(0.05)
        moving = [n for n in rig.axes if rig.stage.plant(n).is_moving()]
        rows.append({"axis": axis, "cause": cause, "error_class": cls, "error": err,
                     "seconds_to_error": round(t_err, 3), "moving_after": moving,
                     "ok": named and not moving and t_err < 1.0})
        _recover(rig)
    # the trigger board stops answering during a capture
    rig.trigger_emulator.set_fault(TriggerFault.SILENT)
    t0 = time.monotonic()
    try:
        rig.capture(timeout=10.0)
        err, ok = "no error raised", False
    except DriverError as exc:
        err, ok = str(exc), "trigger board" in str(exc)
    dt = time.monotonic() - t0
    rows.append({"axis": "-", "cause": "trigger board stops answering", "error": err,
                 "seconds_to_error": round(dt, 3), "moving_after": [], "ok": ok and dt < 1.0})
    _recover(rig)
    return {"cases": rows, "worst_seconds": max(r["seconds_to_error"] for r in rows),
            "ok": all(r["ok"] for r in rows)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--moves", type=int, default=5)
    ap.add_argument("--hold-s", type=float, default=5.0)
    args = ap.parse_args()
    logging.basicConfig(level=logging.CRITICAL)
    t0 = time.monotonic()
    with EmulatedRig(seed=1) as rig:
        start_s = time.monotonic() - t0
        res = {"start_s": round(start_s, 3), "moves": bench_moves(rig, args.moves),
               "cpu": bench_cpu(rig, args.hold_s), "faults": bench_faults(rig)}
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(res, indent=2))
    m, c, f = res["moves"], res["cpu"], res["faults"]
    print(f"start {res['start_s']:.2f} s")
    print(f"move overhead over emulated motion time: median {m['overhead_ms_median']:.1f} ms, "
          f"max {m['overhead_ms_max']:.1f} ms (target < 100) {'OK' if m['ok'] else 'FAIL'}")
    for label, key in (("holding", "hold_percent_core"), ("waiting for a 2.5 s move", "wait_percent_core"),
                       ("waiting for a 6.5 s move", "wait_long_move_percent_core")):
        x = c[key]
        print(f"CPU {label}: drivers {x['driver_threads']:.2f} %, emulators {x['emulator_threads']:.2f} %, "
              f"whole process {x['process']:.2f} % of a core over {x['window_s']:.1f} s (target < 2)")
    print(f"CPU target: driver threads {'OK' if c['ok_driver_threads'] else 'FAIL'}, "
          f"whole process {'OK' if c['ok_whole_process'] else 'FAIL'}")
    for r in f["cases"]:
        print(f"  {r['axis']:>5} {r['cause']:<30} {r['seconds_to_error']:.3f} s  "
              f"{'OK ' if r['ok'] else 'FAIL'} {r['error']}")
    print(f"faults: worst {f['worst_seconds']:.3f} s (target < 1) {'OK' if f['ok'] else 'FAIL'}")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
