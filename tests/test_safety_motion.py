"""Motion that stops when told: an interrupt during a move (what `acr abort`, SIGTERM and SIGINT
do in the daemon) ramps every axis of the emulated rig (CiA 402 and Modbus drives on their
emulators) to standstill within its deceleration time + 100 ms (issue 13's target), and the
stopping profile itself is checked against the hand-computed ramp."""
from __future__ import annotations

import math
import threading
import time

import pytest

from drivers.errors import MotionAborted
from firmware_protocols.motion_profile import (MotionLimits, ProfileGenerator, profile_velocity, stopping_time,
                                               trapezoid_duration)
from twin.emulated_rig import EmulatedRig

STANDSTILL_MARGIN_S = 0.1          # issue 13: standstill within the deceleration time + 100 ms


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_stop_ramps_down_at_the_profile_deceleration():
    """At cruise (v = 0.5, a = 2): stop() -> 0.25 s ramp, 0.0625 = v^2 / 2a further, then rest."""
    clock = _Clock()
    gen = ProfileGenerator("x", MotionLimits(0.5, 2.0), 0.0, clock)
    gen.command_move(1.0)
    clock.t = 1.0                                    # accel ends at 0.25 s (0.0625): cruise
    p0 = 0.0625 + 0.5 * 0.75
    assert gen.position() == pytest.approx(p0)
    assert gen.velocity() == pytest.approx(0.5)
    gen.stop()
    assert gen.is_moving()
    clock.t = 1.125                                  # half the ramp: v = 0.25
    assert gen.velocity() == pytest.approx(0.25)
    assert gen.position() == pytest.approx(p0 + 0.5 * 0.125 - 0.5 * 2.0 * 0.125**2)
    clock.t = 1.25
    assert not gen.is_moving() and gen.velocity() == 0.0
    assert gen.position() == pytest.approx(p0 + 0.0625)
    clock.t = 5.0
    assert gen.position() == pytest.approx(p0 + 0.0625) and gen.in_position()
    assert stopping_time(gen.limits) == pytest.approx(0.25)


def test_stop_during_acceleration_and_at_rest():
    clock = _Clock()
    gen = ProfileGenerator("r", MotionLimits(1.0, 4.0), 0.0, clock)
    gen.command_move(-2.0)                           # negative direction
    clock.t = 0.1                                    # accelerating: v = -0.4, p = -0.02
    assert gen.velocity() == pytest.approx(-0.4)
    gen.stop()
    clock.t = 0.2                                    # ramp of 0.1 s, 0.02 further
    assert not gen.is_moving()
    assert gen.position() == pytest.approx(-0.04)
    gen.stop()                                       # at rest: nothing changes
    assert gen.position() == pytest.approx(-0.04) and not gen.is_moving()


def test_freeze_stops_dead():
    clock = _Clock()
    gen = ProfileGenerator("x", MotionLimits(0.5, 2.0), 0.0, clock)
    gen.command_move(1.0)
    clock.t = 1.0
    p = gen.position()
    gen.freeze()
    clock.t = 1.1
    assert gen.position() == p and not gen.is_moving()


def test_velocity_matches_the_position_derivative():
    clock = _Clock()
    gen = ProfileGenerator("x", MotionLimits(0.3, 1.5), 0.0, clock)
    dur = gen.command_move(0.5)
    assert dur == pytest.approx(trapezoid_duration(0.5, 0.3, 1.5))
    for t in (0.05, 0.15, 0.5, 1.0, dur - 0.05):
        clock.t = t - 1e-6
        a = gen.position()
        clock.t = t + 1e-6
        b = gen.position()
        clock.t = t
        assert gen.velocity() == pytest.approx((b - a) / 2e-6, rel=1e-4, abs=1e-6)
        assert profile_velocity(gen._seg, t) == gen.velocity()


@pytest.fixture(scope="module")
def rig():
    r = EmulatedRig(seed=5)
    yield r
    r.shutdown()


def _standstill_after(rig, t_interrupt: float, bound_s: float) -> dict[str, float]:
    """Seconds from the interrupt until each plant stops moving (polled every 5 ms)."""
    stopped: dict[str, float] = {}
    deadline = t_interrupt + bound_s + 1.0
    while len(stopped) < len(rig.axes) and time.monotonic() < deadline:
        for n in rig.axes:
            if n not in stopped and not rig.stage.plant(n).is_moving():
                stopped[n] = time.monotonic() - t_interrupt
        time.sleep(0.005)
    return stopped


def test_interrupt_during_a_move_stops_every_axis_within_the_ramp(rig):
    rig.clear_interrupt()
    rig.move_axes({n: 0.0 for n in rig.axes}, timeout=30.0)
    targets = {n: (0.08 if rig.axes[n].kind.value == "linear" else math.radians(20)) for n in rig.axes}
    errors: list[BaseException] = []

    def move() -> None:
        try:
            rig.move_axes(targets, timeout=30.0)
        except BaseException as exc:  # noqa: BLE001 - handed to the test thread
            errors.append(exc)

    t = threading.Thread(target=move)
    t.start()
    time.sleep(0.8)                                       # every axis at cruise speed
    assert all(rig.stage.plant(n).is_moving() for n in rig.axes)
    ramps = {n: stopping_time(rig.stage.plant(n).limits) for n in rig.axes}
    t_int = time.monotonic()
    rig.interrupt("test abort")
    stopped = _standstill_after(rig, t_int, max(ramps.values()))
    t.join(10.0)
    assert not t.is_alive()
    assert len(errors) == 1 and isinstance(errors[0], MotionAborted), errors
    assert "test abort" in str(errors[0])
    assert set(stopped) == set(rig.axes), f"still moving: {set(rig.axes) - set(stopped)}"
    for n, s in stopped.items():
        assert s <= ramps[n] + STANDSTILL_MARGIN_S, (n, s, ramps[n])
    # short of the targets: the moves were really cut, not run to the end
    positions = rig.stage.positions()
    assert all(abs(positions[n] - targets[n]) > 1e-3 for n in rig.axes)
    # a later move is refused until the interrupt is cleared, then works
    with pytest.raises(MotionAborted):
        rig.move_axes({n: 0.0 for n in rig.axes}, timeout=30.0)
    rig.clear_interrupt()
    rig.move_axes({n: 0.0 for n in rig.axes}, timeout=30.0)
    assert all(abs(v) < 1e-4 for v in rig.axis_positions().values())
