"""The stopping profile (motion_profile.stopping_segment) against the hand-computed ramp: the
emulated drives ramp to standstill on a stop instead of freezing. The rig and daemon level
(an interrupt during a move: every axis at standstill within the ramp + 100 ms) are in
test_safety_daemon.py."""
from __future__ import annotations

import pytest

from acr.firmware_protocols.motion_profile import (MotionLimits, ProfileGenerator, profile_velocity, stopping_time,
                                               trapezoid_duration)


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
