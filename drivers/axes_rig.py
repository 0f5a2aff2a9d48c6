"""``AxesRig``: the Rig over axis drivers, a kinematic chain and a camera.

Frames: ``base`` (fixed rig base), ``ee`` (end effector). ``move_relative(T_ee_new)`` moves the
end effector to T_base_ee_cur @ T_ee_new (T_ee_new: new ee pose in the current ee frame).

Safety order (CONTRIBUTING.md, one shutdown path): every target is checked against the chain's and the
axis driver's travel limits before any axis moves; then all axes start, and all are waited on
concurrently against one deadline, so the first fault of any axis is seen at once. Any error
during a move (fault, lost communication, timeout) stops every axis through ``stop()`` and is
raised naming the axis.
"""
from __future__ import annotations

import concurrent.futures as cf
import logging
import threading
import time
from typing import Mapping

from acr.estimation.geometry import Pose

from .axis import Axis, AxisKind
from .camera import Camera
from .errors import DeviceFault, DriverConfigError, DriverError, LimitError, MotionAborted, MotionTimeout
from .kinematics import LIMIT_TOL_M, LIMIT_TOL_RAD, KinematicChain
from .rig import AxisReport, Frame, MoveReport, Rig, TriggerPing

log = logging.getLogger(__name__)

# How long stop() waits for the axes' stop commands, which run in parallel, beyond the longest
# deceleration ramp: a healthy drive answers in milliseconds and reports standstill at the end
# of its ramp plus its settle time; a dead one blocks until its own reply timeout (0.3 s by
# default), and must not delay the others.
STOP_WAIT_S = 1.0
# The drivers raise their own MotionTimeout (naming device and target) at the deadline; the rig
# waits this much longer so that the more specific error wins over its own.
WAIT_GRACE_S = 0.05


def _with_axis(exc: DriverError, axis: str) -> DriverError:
    """The same error, naming ``axis`` if the driver did not (message and code kept)."""
    if exc.axis:
        return exc
    new = exc.__class__.__new__(exc.__class__)
    Exception.__init__(new, f"axis {axis}, {exc}")
    new.__dict__.update(exc.__dict__)
    new.axis = axis
    return new


def _full_pool(n: int, prefix: str) -> cf.ThreadPoolExecutor:
    """A ThreadPoolExecutor with all ``n`` threads started now. A lazy one adds a thread when a
    task is submitted before the last worker reports idle (a race a new move wins under load),
    so a long-running daemon's thread count crept up; a full pool stays flat."""
    pool = cf.ThreadPoolExecutor(max_workers=n, thread_name_prefix=prefix)
    if n > 0:
        gate = threading.Barrier(n)         # each task holds its thread until all n exist
        for f in [pool.submit(gate.wait) for _ in range(n)]:
            f.result()
    return pool


class AxesRig(Rig):
    """One owner thread calls the public methods; waits run on a small pool (one per axis)."""

    def __init__(self, axes: Mapping[str, Axis], chain: KinematicChain, camera: Camera) -> None:
        missing = [n for n in chain.names if n not in axes]
        extra = [n for n in axes if n not in chain.names]
        if missing or extra:
            raise DriverConfigError(f"rig axes must match the chain: missing drivers {missing}, "
                                    f"drivers not in the chain {extra}")
        self.axes: dict[str, Axis] = {n: axes[n] for n in chain.names}
        self.chain = chain
        self.camera = camera
        self._pool = _full_pool(2 * len(self.axes), "axis-wait")
        self._stop_pool = _full_pool(2 * len(self.axes), "axis-stop")
        # completed by interrupt(): a Future, so that the waits below block on it together with
        # the axes' futures (no polling), and completing it is safe from a signal handler
        self._interrupted: cf.Future = cf.Future()

    # -- interruption (any thread) ----------------------------------------------------------
    def interrupt(self, reason: str) -> None:
        try:
            self._interrupted.set_result(reason)
        except cf.InvalidStateError:
            pass                               # already interrupted: the first reason stays

    def clear_interrupt(self) -> None:
        if self._interrupted.done():
            self._interrupted = cf.Future()

    def _raise_if_interrupted(self, what: str) -> None:
        if self._interrupted.done():
            self.stop()
            raise MotionAborted(f"{what} interrupted ({self._interrupted.result()}); all axes stopped")

    # -- preparation ----------------------------------------------------------------------
    def enable_all(self) -> None:
        for ax in self.axes.values():
            try:
                ax.enable()
            except DriverError as exc:
                self.stop()
                raise _with_axis(exc, ax.name) from None

    def rearm(self) -> None:
        """Fault reset and enable every axis (the drivers reconnect after a lost connection:
        CiA 402 fault reset + the enable sequence, Modbus CLEAR_FAULT + ENABLE), then read each
        back: enabled and not in fault, or DeviceFault naming the axis that refuses."""
        self.clear_interrupt()
        self.enable_all()
        for n, ax in self.axes.items():
            try:
                st = ax.status()
            except DriverError as exc:
                raise _with_axis(exc, n) from None
            if st.fault or not st.enabled:
                raise DeviceFault(f"still {'in fault' if st.fault else 'disabled'} after reset and enable"
                                  + (f": {st.fault_text}" if st.fault_text else ""), axis=n)

    def home_all(self, timeout: float = 60.0) -> None:
        """Home every axis (concurrently), one deadline; any failure stops all and raises."""
        self._run_all({n: (lambda ax=ax, t=timeout: ax.home(t)) for n, ax in self.axes.items()}, timeout,
                      what="homing")

    def home(self, timeout: float = 120.0) -> None:
        self.home_all(timeout)

    def axes_report(self) -> list[AxisReport]:
        out = []
        for n, ax in self.axes.items():
            try:
                st = ax.status()
            except DriverError as exc:
                raise _with_axis(exc, n) from None
            j = self.chain.joint(n).limits
            out.append(AxisReport(n, ax.kind is AxisKind.LINEAR, st.position,
                                  (max(j.low, ax.limits.low), min(j.high, ax.limits.high)), st.homed, st.enabled,
                                  st.fault_text or ("fault" if st.fault else ""), getattr(ax, "device", "")))
        return out

    def ping_trigger(self) -> TriggerPing:
        return self.camera.ping_trigger()

    # -- Rig ------------------------------------------------------------------------------
    def capture(self, timeout: float = 10.0) -> Frame:
        return self.camera.capture(timeout)

    def capture_exposure(self, scale: float, timeout: float = 10.0) -> Frame:
        return self.camera.capture_exposure(scale, timeout)

    @property
    def intrinsics(self):
        return self.camera.intrinsics

    def axis_positions(self) -> dict[str, float]:
        out = {}
        for n, ax in self.axes.items():
            try:
                out[n] = ax.position()
            except DriverError as exc:
                raise _with_axis(exc, n) from None
        return out

    def move_relative(self, T_ee_new: Pose, timeout: float = 60.0) -> MoveReport:
        """Move to T_base_ee_cur @ T_ee_new. The part of the motion the chain cannot produce is
        returned as ``unexecuted`` (T_reached_target, in the reached ee frame)."""
        q = self.axis_positions()
        T_base_target = self.chain.forward(q) @ T_ee_new
        inv = self.chain.inverse(T_base_target, initial=q)
        report = self._move(inv.positions, timeout)
        return MoveReport(report.target_positions, report.reached_positions, report.seconds, inv.residual)

    def move_axes(self, positions: dict[str, float], timeout: float = 60.0) -> MoveReport:
        unknown = [n for n in positions if n not in self.axes]
        if unknown:
            raise LimitError(f"no such axis (axes: {', '.join(self.axes)})", axis=unknown[0])
        return self._move(dict(positions), timeout)

    def _check(self, targets: Mapping[str, float]) -> None:
        self.chain.check_limits(targets)
        for n, v in targets.items():
            ax = self.axes[n]
            tol = LIMIT_TOL_M if ax.kind is AxisKind.LINEAR else LIMIT_TOL_RAD
            if not ax.limits.contains(v, tol):
                unit = "m" if ax.kind is AxisKind.LINEAR else "rad"
                raise LimitError(f"target {v:.6g} {unit} outside the drive's travel limits "
                                 f"[{ax.limits.low:.6g}, {ax.limits.high:.6g}] {unit}", axis=n)

    def _move(self, targets: dict[str, float], timeout: float) -> MoveReport:
        self._check(targets)                       # nothing has moved yet
        self._raise_if_interrupted("move")
        t0 = time.monotonic()
        deadline = t0 + timeout
        for n, v in targets.items():
            ax = self.axes[n]
            # Clamp IK round-off at a limit edge into the drive's range (checked above within tol).
            v = min(max(v, ax.limits.low), ax.limits.high)
            try:
                ax.move_to(v)
            except DriverError as exc:
                self.stop()
                raise _with_axis(exc, n) from None
        self._run_all({n: (lambda ax=self.axes[n]: ax.wait_in_position(max(0.0, deadline - time.monotonic())))
                       for n in targets}, timeout, what="move", deadline=deadline)
        seconds = time.monotonic() - t0
        return MoveReport(dict(targets), self.axis_positions(), seconds, None)

    def _run_all(self, jobs: dict[str, object], timeout: float, *, what: str, deadline: float | None = None) -> None:
        """Run blocking per-axis jobs concurrently; the first error stops all axes and is raised."""
        deadline = time.monotonic() + timeout if deadline is None else deadline
        futures = {self._pool.submit(fn): n for n, fn in jobs.items()}  # type: ignore[arg-type]
        pending = set(futures)
        interrupted = self._interrupted
        while pending:
            remaining = deadline - time.monotonic()
            done, pending = cf.wait(pending | {interrupted}, timeout=max(0.0, remaining) + WAIT_GRACE_S,
                                    return_when=cf.FIRST_COMPLETED)
            pending.discard(interrupted)
            if interrupted.done():
                # stop() halts every axis and waits for standstill; the waiters then end
                # (MotionTimeout "halted") and their errors are not the news
                self._raise_if_interrupted(what)
            for fut in done - {interrupted}:
                exc = fut.exception()
                if exc is None:
                    continue
                name = futures[fut]
                # The failing driver has already halted its own axis (both drivers do on
                # error); stop everything, but do not wait on the one that may be dead.
                self._stop_axes(dont_wait={name})
                if isinstance(exc, DriverError):
                    raise _with_axis(exc, name) from None
                raise DeviceFault(f"{what} failed: {type(exc).__name__}: {exc}", axis=name) from exc
            if pending and time.monotonic() >= deadline + WAIT_GRACE_S:
                self.stop()
                names = sorted(futures[f] for f in pending)
                raise MotionTimeout(f"{what} not finished within {timeout:.3g} s by axes {', '.join(names)}",
                                    axis=names[0])

    def stop(self) -> None:
        """Stop every axis in parallel and wait for their standstill (at most the longest ramp
        plus STOP_WAIT_S); never raises."""
        self._stop_axes(dont_wait=set())

    @staticmethod
    def _stop_one(name: str, ax: Axis) -> None:
        # One attempt: the drivers' stop() is safe while the axis' waiter thread talks to the
        # same drive (CiA402Axis serialises SDO/RPDO under its axis lock; ModbusAxis its client),
        # so a failure here is the device's, and retrying would only delay the other axes.
        try:
            ax.stop()
        except Exception:                      # never raises: this is the shutdown path
            log.exception("axis %s: stop failed", name)

    def _stop_axes(self, dont_wait: set[str]) -> None:
        try:
            futures = {self._stop_pool.submit(self._stop_one, n, ax): n for n, ax in self.axes.items()}
        except RuntimeError:                   # pool already shut down: stop one by one
            for n, ax in self.axes.items():
                self._stop_one(n, ax)
            return
        wait_for = [f for f, n in futures.items() if n not in dont_wait]
        limit = STOP_WAIT_S + max((ax.stopping_seconds() for ax in self.axes.values()), default=0.0)
        _, late = cf.wait(wait_for, timeout=limit)
        for f in late:
            log.error("axis %s: stop not confirmed within %.1f s", futures[f], limit)

    def _shutdown(self) -> None:
        for n, ax in self.axes.items():
            try:
                ax.shutdown()
            except Exception:
                log.exception("axis %s: shutdown failed", n)
        try:
            self.camera.shutdown()
        except Exception:
            log.exception("camera: shutdown failed")
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._stop_pool.shutdown(wait=False, cancel_futures=True)
