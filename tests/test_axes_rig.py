"""AxesRig composition: IK, limits before motion, concurrent waits, fault -> all stopped.

The axes here are a minimal Axis over the shared AxisPlant (the motion model the device
emulators use); the same rig over the real CiA 402 / Modbus drivers and protocol emulators is
tested in tests/test_emulated_rig.py.
"""
from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np
import pytest

from drivers.axes_rig import AxesRig
from drivers.axis import Axis, AxisKind, AxisStatus, TravelLimits
from drivers.camera import Camera
from drivers.errors import DeviceFault, LimitError, MotionTimeout
from drivers.kinematics import KinematicChain
from drivers.sim.plant import AxisPlant, PlantLimits
from estimation.camera_model import Intrinsics
from estimation.geometry import Pose, rotvec_to_R


class PlantAxis(Axis):
    def __init__(self, spec, speed: float) -> None:
        super().__init__(spec.name, spec.kind, spec.limits)
        self.plant = AxisPlant(spec.name, PlantLimits(speed, speed * 10, 0.01), spec.home)
        self._cond = threading.Condition()
        self._fault = ""
        self.stalled = False
        self.stops = 0
        self.stop_raises = False

    def enable(self) -> None: ...

    def home(self, timeout: float) -> None: ...

    def _start_move(self, position: float) -> None:
        self.plant.command_move(position)

    def position(self) -> float:
        return self.plant.position()

    def wait_in_position(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                if self._fault:
                    raise DeviceFault("drive in fault", code=0x4210, text=self._fault, device="test drive")
                rem = self.plant.remaining_seconds()
                if rem == 0.0 and not self.stalled:
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    raise MotionTimeout("not in position", axis=self.name)
                self._cond.wait(min(rem, left) if rem > 0 else left)

    def inject_fault(self, text: str) -> None:
        with self._cond:
            self._fault = text
            self.plant.stop()
            self._cond.notify_all()

    def stop(self) -> None:
        self.stops += 1
        self.plant.stop()
        with self._cond:
            self._cond.notify_all()
        if self.stop_raises:
            raise RuntimeError("bus gone")

    def status(self) -> AxisStatus:
        return AxisStatus(self.position(), self.plant.in_position(), True, True, bool(self._fault), self._fault)

    def _shutdown(self) -> None:
        self.stop()


class NoCamera(Camera):
    intrinsics = Intrinsics(np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]]), 100, 100)

    def capture(self, timeout: float = 10.0):
        raise AssertionError("not used")

    def _shutdown(self) -> None: ...


def _rig(chain: KinematicChain, speed: float = 0.2) -> AxesRig:
    axes = {j.name: PlantAxis(j, speed if j.kind is AxisKind.LINEAR else speed * 5) for j in chain.joints}
    return AxesRig(axes, chain, NoCamera())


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
        assert ei.value.axis == "z" and ei.value.code == 0x4210
        assert "axis z" in str(ei.value) and "motor over temperature" in str(ei.value)
        assert dt < 0.4
        for n in ("x", "y"):
            ax = rig.axes[n]
            assert ax.stops >= 1 and not ax.plant.is_moving() and ax.position() < 0.01


def test_stalled_axis_times_out_naming_it_and_everything_stops():
    chain = KinematicChain.default()
    with _rig(chain) as rig:
        rig.axes["pitch"].stalled = True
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
    assert rig.axes["x"].stops == 2                          # retried once
    assert all(ax.stops == 1 for n, ax in rig.axes.items() if n != "x")
    assert "axis x: stop failed (attempt 2 of 2)" in caplog.text
    rig.shutdown()
    rig.shutdown()                                            # idempotent
