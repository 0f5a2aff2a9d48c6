"""firmware_protocols/motion_profile.py against hand-computed rest-to-rest profiles.

Trapezoid with v = 0.05 m/s, a = 0.2 m/s^2: ramps of t_a = v/a = 0.25 s covering 6.25 mm each.
- 20 mm: cruise 7.5 mm at 0.05 m/s = 0.15 s, total 0.65 s; at 0.1 s s = a t^2/2 = 1 mm, at
  0.325 s (mid-cruise) s = 6.25 + 0.05 * 0.075 = 10 mm, at 0.55 s s = 20 - 0.2 * 0.1^2 / 2 = 19 mm.
- 5 mm (< 12.5 mm): triangular, total 2 sqrt(d/a) = 2 sqrt(0.025) = 0.31623 s, peak speed
  sqrt(a d) = 0.031623 m/s, at the midpoint s = 2.5 mm.
"""
from __future__ import annotations

import math

import pytest

from acr.firmware_protocols.motion_profile import (MotionLimits, ProfileGenerator, ProfileSegment, profile_position,
                                               trapezoid_duration)

V, A = 0.05, 0.2


@pytest.mark.parametrize("distance, seconds", [
    (0.02, 0.65), (-0.02, 0.65), (0.0125, 0.5), (0.01, 2 * math.sqrt(0.05)), (0.005, 2 * math.sqrt(0.025)),
    (0.0, 0.0),
])
def test_duration_by_hand(distance, seconds):
    assert trapezoid_duration(distance, V, A) == pytest.approx(seconds, rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("t, s_mm", [
    (0.0, 0.0), (0.1, 1.0), (0.25, 6.25), (0.325, 10.0), (0.4, 13.75), (0.55, 19.0), (0.65, 20.0), (9.0, 20.0),
])
def test_trapezoid_positions_by_hand(t, s_mm):
    seg = ProfileSegment(start=0.1, target=0.12, t0=0.0, speed=V, accel=A, duration=0.65)
    assert profile_position(seg, t) == pytest.approx(0.1 + s_mm * 1e-3, abs=1e-12)


def test_triangular_profile_and_negative_direction_by_hand():
    T = 2 * math.sqrt(0.025)
    seg = ProfileSegment(start=0.0, target=-0.005, t0=1.0, speed=V, accel=A, duration=T)
    assert profile_position(seg, 1.0 + T / 2) == pytest.approx(-0.0025, abs=1e-12)
    assert profile_position(seg, 1.0 + 0.1) == pytest.approx(-0.5 * A * 0.1 ** 2, abs=1e-12)   # -1 mm
    assert profile_position(seg, 1.0 + T) == pytest.approx(-0.005, abs=1e-12)
    assert profile_position(seg, 0.0) == 0.0                 # before the start: clamped


def test_generator_on_a_manual_clock():
    now = [10.0]
    gen = ProfileGenerator("x", MotionLimits(V, A, settle_s=0.1), position=0.0, clock=lambda: now[0])
    assert gen.command_move(0.02) == pytest.approx(0.65 + 0.1)
    now[0] = 10.325
    assert gen.position() == pytest.approx(0.010, abs=1e-12) and gen.is_moving()
    now[0] = 10.7                                            # profile done, settling
    assert gen.position() == pytest.approx(0.02) and not gen.is_moving() and not gen.in_position()
    assert gen.remaining_seconds() == pytest.approx(0.05)
    now[0] = 10.75
    assert gen.in_position()
    gen.command_move(0.0, speed=1.0)                         # capped at the limit speed
    now[0] = 10.75 + 0.1
    assert gen.position() == pytest.approx(0.02 - 0.001, abs=1e-12)
    # stop at 0.02 m/s: a ramp at 0.2 m/s^2 of 0.1 s and v^2 / 2a = 1 mm
    gen.stop()
    now[0] = 10.85 + 0.05
    assert gen.position() == pytest.approx(0.019 - (0.02 * 0.05 - 0.5 * A * 0.05 ** 2), abs=1e-12)   # 18.25 mm
    now[0] = 20.0
    assert gen.position() == pytest.approx(0.018, abs=1e-12) and gen.target() == pytest.approx(0.018)
    gen.command_move(0.03)
    now[0] = 20.1
    gen.freeze()                                             # dead stop where it is: 18 + 1 mm
    now[0] = 30.0
    assert gen.position() == pytest.approx(0.019, abs=1e-12)


def test_a_stop_at_standstill_does_not_restart_the_settle_time():
    """A STOP to a resting axis (every rig stop sends one to every axis) kept a Modbus stage's
    moving bit for its whole settle time, so each rig stop waited 0.3 s for axes that never moved
    (issue 18: TPDO silence on one axis ended the move 0.86 s after it began, worst 0.91 s)."""
    now = [10.0]
    gen = ProfileGenerator("x", MotionLimits(V, A, settle_s=0.2), position=0.0, clock=lambda: now[0])
    now[0] = 11.0
    assert gen.in_position()
    gen.stop()
    assert gen.in_position() and gen.remaining_seconds() == 0.0
    gen.command_move(0.02)
    now[0] = 11.66                                           # profile done (0.65 s), settling
    gen.stop()
    assert gen.remaining_seconds() == pytest.approx(0.19)     # the settle goes on, not restarted
