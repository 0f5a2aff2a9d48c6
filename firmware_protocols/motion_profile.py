"""The stage controllers' point-to-point motion profile: rest-to-rest trapezoid in SI units.

Both device contracts (PROTOCOL.md's profile position mode, REGISTERS.md's move command) move an
axis along this profile. The Modbus driver uses ``trapezoid_duration`` to predict when a move
ends; the device emulators use ``ProfileGenerator`` as their demand generator; the twin's
mechanism (``twin/plant.py``) is a ``ProfileGenerator`` too. Pure arithmetic plus a lock: no I/O.
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Callable


@dataclass(frozen=True)
class MotionLimits:
    """Physical limits of one axis (SI: m, m/s, m/s^2 or rad, rad/s, rad/s^2)."""

    max_speed: float
    max_accel: float
    settle_s: float = 0.0     # time after the profile ends before the axis is 'in position'


@dataclass(frozen=True)
class ProfileSegment:
    """One rest-to-rest move: from ``start`` at time ``t0`` to ``target``."""

    start: float
    target: float
    t0: float
    speed: float
    accel: float
    duration: float           # profile duration, excluding settle


def trapezoid_duration(distance: float, speed: float, accel: float) -> float:
    """Time of a rest-to-rest trapezoidal (or triangular) profile over ``distance``."""
    d = abs(distance)
    if d == 0.0:
        return 0.0
    t_acc = speed / accel
    d_acc = 0.5 * accel * t_acc * t_acc
    if 2.0 * d_acc >= d:                       # triangular: never reaches cruise speed
        return 2.0 * math.sqrt(d / accel)
    return 2.0 * t_acc + (d - 2.0 * d_acc) / speed


def profile_position(seg: ProfileSegment, t: float) -> float:
    """Position on ``seg`` at time ``t`` (clamped to the segment's start and end)."""
    tau = min(max(t - seg.t0, 0.0), seg.duration)
    d = seg.target - seg.start
    sign = 1.0 if d >= 0 else -1.0
    dist = abs(d)
    a, v = seg.accel, seg.speed
    t_acc = v / a
    if 2.0 * 0.5 * a * t_acc * t_acc >= dist:  # triangular
        t_half = seg.duration / 2.0
        if tau <= t_half:
            s = 0.5 * a * tau * tau
        else:
            r = seg.duration - tau
            s = dist - 0.5 * a * r * r
    else:
        t_cruise = seg.duration - 2.0 * t_acc
        if tau <= t_acc:
            s = 0.5 * a * tau * tau
        elif tau <= t_acc + t_cruise:
            s = 0.5 * a * t_acc * t_acc + v * (tau - t_acc)
        else:
            r = seg.duration - tau
            s = dist - 0.5 * a * r * r
    return seg.start + sign * min(s, dist)


def profile_velocity(seg: ProfileSegment, t: float) -> float:
    """Signed velocity on ``seg`` at time ``t`` (0 before its start and after its end)."""
    tau = t - seg.t0
    if tau <= 0.0 or tau >= seg.duration:
        return 0.0
    d = seg.target - seg.start
    sign = 1.0 if d >= 0 else -1.0
    a, v = seg.accel, seg.speed
    t_acc = v / a
    if 2.0 * 0.5 * a * t_acc * t_acc >= abs(d):  # triangular
        speed = a * min(tau, seg.duration - tau)
    else:
        speed = min(a * tau, v, a * (seg.duration - tau))
    return sign * speed


def stopping_segment(seg: ProfileSegment, t: float, decel: float) -> ProfileSegment:
    """The ramp to standstill from where ``seg`` is at ``t``, decelerating at ``decel``.

    Expressed as the second half of a triangular rest-to-rest segment whose peak (velocity v0)
    is now: it starts v0/decel seconds ago, v0^2/(2 decel) behind, and ends as far ahead. So the
    one ``profile_position`` serves moves and stops alike.
    """
    p = profile_position(seg, t)
    v0 = profile_velocity(seg, t)
    if v0 == 0.0 or decel <= 0.0:
        return ProfileSegment(p, p, t, seg.speed, seg.accel, 0.0)
    sign = 1.0 if v0 > 0 else -1.0
    t_ramp = abs(v0) / decel
    half = 0.5 * decel * t_ramp * t_ramp
    return ProfileSegment(p - sign * half, p + sign * half, t - t_ramp, abs(v0), decel, 2.0 * t_ramp)


def stopping_time(limits: MotionLimits) -> float:
    """The longest ramp to standstill of an axis with these limits (from full speed), s."""
    return limits.max_speed / limits.max_accel


class ProfileGenerator:
    """Where a profile says an axis is, as a function of its clock. Thread-safe.

    ``command_move`` starts a profile from the current position; ``stop`` ramps down to
    standstill at the segment's deceleration (a controller's stop / CiA 402 halt: the axis keeps
    moving for up to ``stopping_time``); ``freeze`` stops it dead where it is (a blocked
    mechanism); ``set_position`` teleports (homing, disturbance).
    """

    def __init__(self, name: str, limits: MotionLimits, position: float = 0.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.name = name
        self.limits = limits
        self._clock = clock
        self._lock = threading.Lock()
        self._seg = ProfileSegment(position, position, clock(), limits.max_speed, limits.max_accel, 0.0)

    def command_move(self, target: float, speed: float | None = None, accel: float | None = None) -> float:
        """Start moving to ``target``; returns the profile duration in seconds (plus settle)."""
        v = min(speed or self.limits.max_speed, self.limits.max_speed)
        a = min(accel or self.limits.max_accel, self.limits.max_accel)
        if v <= 0 or a <= 0:
            raise ValueError(f"{self.name}: speed and acceleration must be positive")
        with self._lock:
            t = self._clock()
            start = profile_position(self._seg, t)
            dur = trapezoid_duration(target - start, v, a)
            self._seg = ProfileSegment(start, float(target), t, v, a, dur)
            return dur + self.limits.settle_s

    def stop(self) -> None:
        """Decelerate to standstill (at the running segment's acceleration) from where it is.
        At standstill (settling or settled) nothing changes: a stop does not restart the settle
        time (a STOP to a resting Modbus stage kept its moving bit for the 0.2 s settle, and
        every rig stop waited that long for the axes that were not moving)."""
        with self._lock:
            t = self._clock()
            if t >= self._seg.t0 + self._seg.duration:
                return
            self._seg = stopping_segment(self._seg, t, self._seg.accel)

    def freeze(self) -> None:
        """Stop dead at the current position (a blocked mechanism; no deceleration ramp)."""
        with self._lock:
            t = self._clock()
            p = profile_position(self._seg, t)
            self._seg = ProfileSegment(p, p, t, self.limits.max_speed, self.limits.max_accel, 0.0)

    def velocity(self) -> float:
        with self._lock:
            return profile_velocity(self._seg, self._clock())

    def set_position(self, position: float) -> None:
        with self._lock:
            self._seg = ProfileSegment(position, position, self._clock(), self.limits.max_speed,
                                       self.limits.max_accel, 0.0)

    def position(self) -> float:
        with self._lock:
            return profile_position(self._seg, self._clock())

    def target(self) -> float:
        with self._lock:
            return self._seg.target

    def is_moving(self) -> bool:
        with self._lock:
            return self._clock() < self._seg.t0 + self._seg.duration

    def in_position(self) -> bool:
        with self._lock:
            return self._clock() >= self._seg.t0 + self._seg.duration + self.limits.settle_s

    def remaining_seconds(self) -> float:
        """Time until in position (0 when there)."""
        with self._lock:
            return max(0.0, self._seg.t0 + self._seg.duration + self.limits.settle_s - self._clock())
