"""AxesRig composition: IK, limits before motion, concurrent waits, fault -> all stopped.

The axes here are VirtualAxis (driver = "twin": the Axis interface over the shared AxisPlant);
the same rig over the real CiA 402 / Modbus drivers and protocol emulators is tested in
tests/test_emulated_rig.py.
"""
from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np
import pytest

from acr.daemon.composition import axis_from_table
from acr.drivers.axes_rig import AxesRig
from acr.drivers.axis import AxisKind
from acr.drivers.camera import Camera
from acr.drivers.errors import DeviceFault, DriverConfigError, LimitError, MotionTimeout
from acr.drivers.kinematics import KinematicChain
from acr.firmware_protocols.motion_profile import MotionLimits
from acr.twin.virtual_axis import VirtualAxis
from acr.estimation.camera_model import Intrinsics
from acr.estimation.geometry import Pose, rotvec_to_R


class CountingAxis(VirtualAxis):
    """VirtualAxis that counts stop() calls and can be told to fail them."""

    def __init__(self, spec, speed: float) -> None:
        super().__init__(spec.name, spec.kind, spec.limits, MotionLimits(speed, speed * 10, 0.01), spec.home)
        self.stops = 0
        self.stop_raises = False

    def stop(self) -> None:
        self.stops += 1
        super().stop()
        if self.stop_raises:
            raise RuntimeError("bus gone")


class NoCamera(Camera):
    intrinsics = Intrinsics(np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]]), 100, 100)

    def capture(self, timeout: float = 10.0):
        raise AssertionError("not used")

    def _shutdown(self) -> None: ...


def _rig(chain: KinematicChain, speed: float = 0.2) -> AxesRig:
    axes = {j.name: CountingAxis(j, speed if j.kind is AxisKind.LINEAR else speed * 5) for j in chain.joints}
    rig = AxesRig(axes, chain, NoCamera())
    rig.enable_all()
    return rig


def test_move_relative_reaches_forward_composed_pose():
    chain = KinematicChain.default()
    with _rig(chain) as rig:
        T0 = chain.forward(rig.axis_positions())
        T_ee_new = Pose(rotvec_to_R([0.02, -0.03, 0.01]), [0.004, -0.002, 0.006])
        rep = rig.move_relative(T_ee_new, timeout=5.0)
        T1 = chain.forward(rig.axis_positions())
    expect = T0 @ T_ee_new
    assert np.linalg.norm(T1.t - expect.t) < 1e-9
    assert (T1.inverse() @ expect).rotation_angle() < 1e-9
    assert rep.unexecuted is None and 0.0 < rep.seconds < 1.0


def test_limits_refused_before_anything_moves():
    chain = KinematicChain.default()
    with _rig(chain) as rig:
        before = rig.axis_positions()
        with pytest.raises(LimitError, match=r"axis yaw: target 45 deg outside travel limits \[-30, 30\] deg"):
            rig.move_relative(Pose(rotvec_to_R([0, -math.radians(45), 0]), [0.003, 0, 0]))
        with pytest.raises(LimitError, match="axis z"):
            rig.move_axes({"x": 0.01, "z": 0.5})
        assert all(ax.plant.target() == before[n] for n, ax in rig.axes.items())


def test_short_chain_reports_unexecuted_rotation():
    cfg = KinematicChain.default_config()
    cfg = {"axes": cfg["axes"][:3]}
    chain = KinematicChain.from_config(cfg)
    with _rig(chain) as rig:
        rep = rig.move_relative(Pose(rotvec_to_R([0.0, 0.05, 0.0]), [0.002, 0.0, 0.0]), timeout=5.0)
    assert rep.unexecuted is not None
    assert rep.unexecuted.rotation_angle() == pytest.approx(0.05, abs=1e-9)
    assert rep.reached_positions["x"] == pytest.approx(0.002, abs=1e-9)


def test_fault_during_move_stops_all_and_names_axis():
    chain = KinematicChain.default()
    with _rig(chain, speed=0.02) as rig:                      # 20 mm at 20 mm/s: ~1 s
        threading.Timer(0.15, rig.axes["z"].inject_fault, args=("motor over temperature",)).start()
        t0 = time.monotonic()
        with pytest.raises(DeviceFault) as ei:
            rig.move_axes({"x": 0.02, "y": 0.02, "z": 0.02}, timeout=5.0)
        dt = time.monotonic() - t0
        assert ei.value.axis == "z" and ei.value.device == "virtual axis z"
        assert "axis z" in str(ei.value) and "motor over temperature" in str(ei.value)
        assert dt < 0.4
        for n in ("x", "y"):
            ax = rig.axes[n]
            assert ax.stops >= 1 and not ax.plant.is_moving() and ax.position() < 0.01


def test_stalled_axis_times_out_naming_it_and_everything_stops():
    chain = KinematicChain.default()
    with _rig(chain) as rig:
        rig.axes["pitch"].inject_stall()
        t0 = time.monotonic()
        with pytest.raises(MotionTimeout, match="axis pitch"):
            rig.move_axes({"pitch": 0.01, "x": 0.001}, timeout=0.3)
        assert time.monotonic() - t0 < 0.6
        assert all(ax.stops >= 1 for ax in rig.axes.values())


def test_stop_never_raises_and_stops_the_others(caplog):
    chain = KinematicChain.default()
    rig = _rig(chain)
    rig.axes["x"].stop_raises = True
    with caplog.at_level(logging.ERROR):
        rig.stop()
    assert all(ax.stops == 1 for ax in rig.axes.values())    # no retry: the drivers' stop is thread-safe
    assert "axis x: stop failed" in caplog.text
    rig.shutdown()
    rig.shutdown()                                            # idempotent


def test_virtual_axis_from_a_table_and_unknown_key():
    ax = axis_from_table("pan", {"driver": "twin", "kind": "rotary", "travel_min_deg": -30, "travel_max_deg": 30,
                                         "speed_deg_s": 90, "accel_deg_s2": 900, "position_deg": 5})
    assert ax.limits.high == pytest.approx(math.radians(30)) and ax.position() == pytest.approx(math.radians(5))
    with pytest.raises(DriverConfigError, match=r"^\[pan\] option 'speed' = 1: unknown key"):
        axis_from_table("pan", {"driver": "twin", "kind": "rotary", "travel_min_deg": -30, "travel_max_deg": 30,
                                        "speed_deg_s": 90, "accel_deg_s2": 900, "speed": 1})
    ax.enable()
    t0 = time.monotonic()
    ax.move_to(math.radians(10))
    ax.wait_in_position(2.0)
    dt = time.monotonic() - t0
    expect = 2 * math.sqrt(math.radians(5) / math.radians(900))     # triangular profile
    assert ax.position() == pytest.approx(math.radians(10)) and expect <= dt < expect + 0.05
