"""Axis driver figures against the emulated devices: arrival latency, CPU while holding and
waiting, fault reaction time.

    .venv/bin/python benchmarks/axes_bench.py [--moves 8] [--hold-s 3]

For each of CiA 402 (python-can virtual bus), Modbus TCP (loopback) and Modbus RTU (pty pair):
- latency: wall time from move_to() until wait_in_position() returns, minus the emulated
  profile time (target: < 100 ms);
- CPU over a hold of ``--hold-s`` seconds and over one long move, as % of one core (target:
  < 2 %): the driver's own threads (per-thread CPU clocks) and the whole process (driver,
  emulator and bus together, time.process_time);
- faults: time from the injection until the driver raises, whether the plant is stopped then,
  and the message (target: < 1 s, stopped, names device, axis and cause).
Results are printed and written to benchmarks/results/axes_bench.json.
"""
from __future__ import annotations

import argparse
import itertools
import json
import logging
import math
import statistics
import threading
import time
from pathlib import Path
from typing import Callable

from acr.daemon.composition import axis_from_table
from acr.drivers.axes.cia402 import CiA402Axis
from acr.drivers.axis import Axis
from acr.drivers.errors import DriverError
from acr.twin.plant import AxisPlant
from acr.firmware_protocols.motion_profile import MotionLimits, trapezoid_duration
from acr.firmware_protocols.cia402.emulator import CiA402Emulator, CiA402EmulatorConfig
from acr.firmware_protocols.modbus_stage.emulator import ModbusStageEmulator, ModbusStageRtuEmulator

RESULTS = Path(__file__).resolve().parent / "results"
_ids = itertools.count()


class Setup:
    """One emulator + driver pair; ``speed``/``accel`` in SI; ``unit`` scales SI for display."""

    def __init__(self, name: str, make: Callable[[AxisPlant], tuple[object, Axis]], speed: float, accel: float,
                 span: float, unit: float, unit_name: str) -> None:
        self.name, self.make, self.speed, self.accel, self.span = name, make, speed, accel, span
        self.unit, self.unit_name = unit, unit_name


def cia402(plant: AxisPlant) -> tuple[object, Axis]:
    channel = f"bench-cia402-{next(_ids)}"
    emu = CiA402Emulator(channel, 3, plant, CiA402EmulatorConfig(1e6)).start()
    axis = axis_from_table("x", dict(driver="cia402", interface="virtual", channel=channel, node_id=3, kind="linear",
                                            increments_per_mm=1000, travel_min_mm=-10, travel_max_mm=300,
                                            speed_mm_s=50, accel_mm_s2=200, heartbeat_ms=100))
    return emu, axis


def modbus_section(base: dict) -> dict:
    return dict(base, travel_min_deg=-180, travel_max_deg=180, speed_deg_s=30, accel_deg_s2=120, timeout_s=0.2)


def modbus_tcp(plant: AxisPlant) -> tuple[object, Axis]:
    emu = ModbusStageEmulator(plant).start()
    return emu, axis_from_table("pan", modbus_section(dict(driver="modbus-tcp", host="127.0.0.1", port=emu.port)))


def modbus_rtu(plant: AxisPlant) -> tuple[object, Axis]:
    emu = ModbusStageRtuEmulator(plant).start()
    return emu, axis_from_table("pan", modbus_section(dict(driver="modbus-rtu", serial_port=emu.client_port)))


SETUPS = (
    Setup("cia402-virtual", cia402, 0.05, 0.2, 0.25, 1e3, "mm"),
    Setup("modbus-tcp", modbus_tcp, math.radians(30), math.radians(120), math.radians(170), 180 / math.pi, "deg"),
    Setup("modbus-rtu", modbus_rtu, math.radians(30), math.radians(120), math.radians(170), 180 / math.pi, "deg"),
)
FAULTS = ("fault", "stall", "off_bus", "late", "garbage")


def driver_threads(axis: Axis) -> list[threading.Thread]:
    """The threads that belong to the driver: the caller's, and for CiA 402 its notifier
    reader and heartbeat watchdog (the Modbus driver has none of its own)."""
    threads = [threading.main_thread()]
    if isinstance(axis, CiA402Axis) and axis._network is not None:
        threads += [t for t in axis._network.notifier._readers if isinstance(t, threading.Thread)]
        if axis._watchdog is not None:
            threads.append(axis._watchdog)
    return threads


def thread_cpu(threads: list[threading.Thread]) -> float:
    return sum(time.clock_gettime(time.pthread_getcpuclockid(t.ident)) for t in threads if t.is_alive())


def cpu_percent(fn: Callable[[], None], axis: Axis) -> tuple[float, float, float]:
    """(whole process %, driver threads %, wall seconds) of one core while ``fn`` runs."""
    threads = driver_threads(axis)
    c0, d0, t0 = time.process_time(), thread_cpu(threads), time.monotonic()
    fn()
    wall = time.monotonic() - t0
    return 100.0 * (time.process_time() - c0) / wall, 100.0 * (thread_cpu(threads) - d0) / wall, wall


def run_setup(setup: Setup, moves: int, hold_s: float) -> dict:
    plant = AxisPlant("bench", MotionLimits(max_speed=10.0, max_accel=50.0), 0.0)
    emu, axis = setup.make(plant)
    out: dict = {"latency_ms": [], "moves": []}
    try:
        axis.enable()
        pos = 0.0
        for i in range(moves):
            target = setup.span * (0.05 + 0.9 * ((i * 0.37) % 1.0))
            expected = trapezoid_duration(target - pos, setup.speed, setup.accel)
            t0 = time.monotonic()
            axis.move_to(target)
            axis.wait_in_position(expected + 5.0)
            over = time.monotonic() - t0 - expected
            err = abs(axis.position() - target) * setup.unit
            out["latency_ms"].append(1e3 * over)
            out["moves"].append({"distance": abs(target - pos) * setup.unit, "profile_s": expected,
                                 "over_ms": 1e3 * over, "position_error": err})
            pos = target
        out["hold_cpu_pct"], out["hold_driver_cpu_pct"], _ = cpu_percent(lambda: time.sleep(hold_s), axis)
        far = 0.0 if pos > setup.span / 2 else setup.span
        long_move = trapezoid_duration(far - pos, setup.speed, setup.accel)

        def wait_move() -> None:
            axis.move_to(far)
            axis.wait_in_position(long_move + 5.0)
        out["wait_cpu_pct"], out["wait_driver_cpu_pct"], out["wait_s"] = cpu_percent(wait_move, axis)
    finally:
        axis.shutdown()
        emu.stop()
    out["faults"] = {f: run_fault(setup, f) for f in FAULTS}
    return out


def run_fault(setup: Setup, fault: str) -> dict:
    plant = AxisPlant("bench", MotionLimits(max_speed=10.0, max_accel=50.0), 0.0)
    emu, axis = setup.make(plant)
    try:
        axis.enable()
        target = setup.span * 0.8
        axis.move_to(target)
        time.sleep(0.3)
        inject = {"fault": emu.inject_fault, "stall": emu.inject_stall, "late": emu.inject_late,
                  "garbage": emu.inject_garbage,
                  "off_bus": getattr(emu, "inject_off_bus", None) or getattr(emu, "inject_silent")}[fault]
        t0 = time.monotonic()
        inject()
        try:
            axis.wait_in_position(10.0)
            if fault == "late":      # SDO/Modbus answers late: the next request shows it
                axis.position()
            return {"raised": False, "message": "no error"}
        except DriverError as exc:
            dt = time.monotonic() - t0
            time.sleep(0.05)
            p = plant.position()
            time.sleep(0.1)
            return {"raised": True, "seconds": dt, "error": type(exc).__name__, "message": str(exc),
                    "stopped": plant.position() == p and not plant.is_moving()}
    finally:
        axis.shutdown()
        emu.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--moves", type=int, default=8)
    ap.add_argument("--hold-s", type=float, default=3.0)
    args = ap.parse_args()
    logging.basicConfig(level=logging.CRITICAL)      # pymodbus logs every injected timeout
    results = {}
    for setup in SETUPS:
        r = run_setup(setup, args.moves, args.hold_s)
        results[setup.name] = r
        lat = r["latency_ms"]
        print(f"{setup.name}: arrival after profile end: median {statistics.median(lat):.1f} ms, "
              f"max {max(lat):.1f} ms over {len(lat)} moves; max position error "
              f"{max(m['position_error'] for m in r['moves']):.4f} {setup.unit_name}")
        print(f"  CPU % of one core, driver threads / whole process (driver + emulator + bus): "
              f"holding {r['hold_driver_cpu_pct']:.2f} / {r['hold_cpu_pct']:.2f}, waiting for a "
              f"{r['wait_s']:.1f} s move {r['wait_driver_cpu_pct']:.2f} / {r['wait_cpu_pct']:.2f}")
        for name, f in r["faults"].items():
            if f["raised"]:
                print(f"  {name:8s} {1e3 * f['seconds']:6.0f} ms stopped={f['stopped']}  {f['error']}: {f['message']}")
            else:
                print(f"  {name:8s} NOT RAISED")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "axes_bench.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
