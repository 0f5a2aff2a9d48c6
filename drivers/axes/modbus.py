"""Modbus rotary-stage controller (register map: firmware_protocols/modbus_stage/REGISTERS.md).

pymodbus 3.16 sync clients over TCP or RTU (serial). Every reply is checked: a transport failure
or an undecodable answer is a CommunicationError, a Modbus exception response a DeviceFault with
the exception code, a set fault bit a DeviceFault with the controller's fault code and text; each
names the device and the axis. pymodbus clients are not thread-safe: one lock serialises them.

Modbus has no unsolicited frames, so waiting means polling; the poll interval is half the
predicted remaining profile time (the controller's trapezoidal profile, REGISTERS.md), clamped
to [10 ms, 250 ms]: slow while cruising, 10 ms just before the predicted end, then every 30 ms
while the stage settles (its settle time is the controller's, unknown here); nothing while
holding. The sleep is an ``Event.wait`` that ``stop()`` and ``shutdown()`` cut short: blocking,
never spinning.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.exceptions import ModbusException, ModbusIOException
from pymodbus.pdu import ExceptionResponse

from acr.drivers.axis import Axis, AxisKind, AxisStatus, TravelLimits
from acr.drivers.errors import (CommunicationError, DeviceFault, DriverError,
                            FirmwareVersionError, MotionTimeout)
from acr.firmware_protocols.motion_profile import trapezoid_duration
from acr.firmware_protocols.modbus_stage import registers



logger = logging.getLogger(__name__)

MDEG_PER_RAD = 180.0 / math.pi * registers.UNITS_PER_DEGREE
MIN_PROTOCOL_MINOR = 1                  # the protocol 2.x minor this driver needs
#: Poll bounds while waiting: 100 ms bounds how late a fault is seen, so that a silent
#: controller is seen within 0.1 + 0.3 s (its reply timeout) and the rig's stop still fits issue
#: 13's 1 s (at 250 ms the job ended 1.74 s after the controller fell silent, under load);
#: 10 ms how late the predicted end is seen. Each poll costs the driver ~0.2 ms of CPU:
#: 10 Hz while cruising is ~0.2 % of a core.
POLL_SLOW_S = 0.1
POLL_FAST_S = 0.01
POLL_FRACTION = 0.5                     # of the predicted remaining time
#: After the predicted profile end: settling (0.2-0.3 s on the emulated stages); 30 ms keeps the
#: arrival within the brief's 100 ms while polling 3x less than at POLL_FAST_S.
POLL_SETTLING_S = 0.03
POLL_UNKNOWN_S = 0.05
# The stage reports standstill (moving bit clear) at the end of its deceleration ramp
# (speed / accel): this much beyond it before stop() gives up.
STANDSTILL_MARGIN_S = 1.0                   # homing: the end cannot be predicted
EXCEPTION_TEXTS = {1: "illegal function", 2: "illegal data address", 3: "illegal data value",
                   4: "device failure (not possible in the present state)", 5: "acknowledge",
                   6: "device busy", 11: "gateway target failed to respond"}


@dataclass(frozen=True)
class ModbusSettings:
    transport: str                     # "tcp" or "rtu"
    host: str
    port: int
    serial_port: str
    baudrate: int
    parity: str
    device_id: int
    limits: TravelLimits               # rad
    speed: float                       # rad/s
    accel: float                       # rad/s^2
    following_window: float            # rad
    timeout_s: float
    retries: int

    @property
    def device(self) -> str:
        where = f"{self.host}:{self.port}" if self.transport == "tcp" else self.serial_port
        return f"Modbus {self.transport.upper()} {where} device {self.device_id}"


class ModbusAxis(Axis):
    """A rotary stage on a Modbus controller, positions in radians. Call ``enable()`` first."""

    def __init__(self, name: str, settings: ModbusSettings) -> None:
        super().__init__(name, AxisKind.ROTARY, settings.limits)
        self.settings = settings
        self.device = settings.device
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop_helper: threading.Thread | None = None   # the STOP sent after a communication error
        self._helper_stop_failed = False
        self._client: ModbusTcpClient | ModbusSerialClient | None = None
        self._move_end: float | None = None      # monotonic time the profile should end
        self._move_target: float | None = None

    # -- errors ------------------------------------------------------------------------------------
    def _comm(self, message: str) -> CommunicationError:
        return CommunicationError(message, device=self.device, axis=self.name)

    def _fault(self, message: str, code: int = 0, text: str = "") -> DeviceFault:
        return DeviceFault(message, code=code, text=text, device=self.device, axis=self.name)

    def _call(self, what: str, fn: Callable[[Any], Any], count: int | None = None) -> Any:
        """One request; its reply checked. ``count``: registers a read must return."""
        if self._client is None:
            raise self._comm(f"{what}: not connected (call enable())")
        with self._lock:
            try:
                reply = fn(self._client)
            except ModbusIOException as exc:
                # RTU frames carry no transaction id; an answer arriving after its timeout is
                # dropped by pymodbus's serial send(), which discards waiting input before each
                # request (tests/test_modbus_stage.py::test_late_answer_times_out guards it).
                if "No response" in str(exc):
                    raise self._comm(f"no answer to {what} within {self.settings.timeout_s:g} s "
                                     f"({self.settings.retries} retries)") from exc
                raise self._comm(f"invalid answer to {what}: {exc}") from exc
            except ModbusException as exc:
                raise self._comm(f"{what} failed: {exc}") from exc
        if reply is None:
            raise self._comm(f"no answer to {what}")
        if reply.isError():
            if isinstance(reply, ExceptionResponse):
                code = int(reply.exception_code)
                raise self._fault(f"{what} refused (Modbus exception)", code=code,
                                  text=EXCEPTION_TEXTS.get(code, "unknown exception"))
            raise self._comm(f"error reply to {what}: {reply}")
        if count is not None and len(reply.registers) != count:
            raise self._comm(f"{what}: {len(reply.registers)} registers in the reply, expected {count}")
        return reply

    def _read(self, address: int, count: int, what: str) -> list[int]:
        dev = self.settings.device_id
        reply = self._call(what, lambda c: c.read_holding_registers(address, count=count, device_id=dev), count)
        return list(reply.registers)

    def _write(self, address: int, values: list[int], what: str) -> None:
        # FC 16 even for one register: its reply (address, count) is checkable, FC 6's echo is not
        dev = self.settings.device_id
        reply = self._call(what, lambda c: c.write_registers(address, values, device_id=dev))
        if (reply.address, reply.count) != (address, len(values)):
            raise self._comm(f"{what}: reply confirms {reply.count} registers at {reply.address}, "
                             f"wrote {len(values)} at {address}")

    def _command(self, command: registers.Command) -> None:
        self._write(registers.COMMAND.address, [int(command)], f"command {command.name}")

    # -- connection ------------------------------------------------------------------------------
    def connect(self) -> None:
        """Open the transport, check the protocol version, write limits and profile."""
        if self._client is not None:
            return
        s = self.settings
        if s.transport == "tcp":
            client: Any = ModbusTcpClient(s.host, port=s.port, timeout=s.timeout_s, retries=s.retries)
        else:
            client = ModbusSerialClient(s.serial_port, baudrate=s.baudrate, parity=s.parity,
                                        timeout=s.timeout_s, retries=s.retries)
        if not client.connect():
            client.close()
            raise self._comm("cannot connect")
        self._client = client
        try:
            self._configure()
        except BaseException:
            self._close()
            raise

    def _configure(self) -> None:
        s = self.settings
        proto, firmware = self._read(registers.PROTOCOL_VERSION.address, 2, "read protocol/firmware version")
        major, minor = registers.decode_version(proto)
        if major != registers.PROTOCOL_MAJOR or minor < MIN_PROTOCOL_MINOR:
            fw = "%d.%d" % registers.decode_version(firmware)
            raise FirmwareVersionError(f"controller protocol {major}.{minor} (firmware {fw}), driver needs "
                                       f"{registers.PROTOCOL_MAJOR}.{MIN_PROTOCOL_MINOR} or a later {registers.PROTOCOL_MAJOR}.x",
                                       device=self.device, axis=self.name)
        lo, hi = round(s.limits.low * MDEG_PER_RAD), round(s.limits.high * MDEG_PER_RAD)
        window = min(0xFFFF, max(1, round(s.following_window * MDEG_PER_RAD)))
        self._write(registers.LIMIT_MIN.address, registers.to_words(lo, True) + registers.to_words(hi, True) + [window],
                    "write software limits and following error window")
        self._write(registers.SPEED.address, self._profile_words(), "write speed and acceleration")

    def _profile_words(self) -> list[int]:
        s = self.settings
        return (registers.to_words(max(1, round(s.speed * MDEG_PER_RAD)), False)
                + registers.to_words(max(1, round(s.accel * MDEG_PER_RAD)), False))

    def _close(self) -> None:
        if self._client is not None:
            with self._lock:
                self._client.close()
            self._client = None

    # -- reading state -----------------------------------------------------------------------------
    def _poll(self) -> tuple[int, int, float]:
        """(status bits, fault code, actual position in rad) in one request."""
        st, fault, hi, lo = self._read(*registers.STATUS_BLOCK, "read status")
        return st, fault, registers.from_words([hi, lo], True) / MDEG_PER_RAD

    def _check_fault(self, st: int, fault: int) -> None:
        if st & registers.ST_FAULT:
            raise self._fault("controller in fault", code=fault, text=registers.fault_text(fault))

    # -- Axis ----------------------------------------------------------------------------------------
    def enable(self) -> None:
        self.connect()
        st, fault, _ = self._poll()
        if st & registers.ST_FAULT:
            logger.info("%s: clearing fault %d (%s)", self.device, fault, registers.fault_text(fault))
            self._command(registers.Command.CLEAR_FAULT)
        self._command(registers.Command.ENABLE)
        st, fault, _ = self._poll()
        self._check_fault(st, fault)
        if not st & registers.ST_ENABLED:
            raise self._fault("controller did not enable")
        self._move_end = None

    def home(self, timeout: float) -> None:
        self._wake.clear()
        self._command(registers.Command.HOME)
        self._move_end = None                    # the index mark's distance is unknown
        self._wait(lambda st: bool(st & registers.ST_HOMED) and not st & registers.ST_MOVING, timeout, "homing")

    def _start_move(self, position: float) -> None:
        st, fault, current = self._poll()
        self._check_fault(st, fault)
        target = round(position * MDEG_PER_RAD)
        values = registers.to_words(target, True) + self._profile_words() + [int(registers.Command.MOVE_ABSOLUTE)]
        self._wake.clear()
        self._write(registers.TARGET_POSITION.address, values, f"move to {math.degrees(position):.3f} deg")
        self._move_end = time.monotonic() + trapezoid_duration(position - current, self.settings.speed,
                                                               self.settings.accel)
        self._move_target = position

    def wait_in_position(self, timeout: float) -> None:
        target = "" if self._move_target is None else f" {math.degrees(self._move_target):.3f} deg"
        self._wait(lambda st: bool(st & registers.ST_IN_POSITION) and not st & registers.ST_MOVING, timeout, f"target{target}")

    def _wait(self, done: Callable[[int], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        try:
            while True:
                st, fault, _ = self._poll()
                self._check_fault(st, fault)
                if done(st):
                    return
                now = time.monotonic()
                if now >= deadline:
                    raise MotionTimeout(f"{what} not reached within {timeout:g} s", device=self.device, axis=self.name)
                interval = self._poll_interval(now)
                if self._wake.wait(min(interval, deadline - now)):
                    raise MotionTimeout(f"{what} not reached: stopped (stop() or shutdown()) while waiting",
                                        device=self.device, axis=self.name)
        except CommunicationError:
            # The controller does not answer (or garbles): a STOP would wait out another reply
            # timeout before the error reaches the caller (the rig stops the other axes only
            # then). Send it from a helper thread; the error is raised at once.
            helper = threading.Thread(target=self._stop_quietly, name=f"modbus-stop-{self.name}", daemon=True)
            self._stop_helper = helper
            helper.start()
            raise
        except DriverError:
            self._stop_quietly()
            raise

    def _poll_interval(self, now: float) -> float:
        end = self._move_end
        if end is None:
            return POLL_UNKNOWN_S
        if now >= end:
            return POLL_SETTLING_S
        return min(POLL_SLOW_S, max(POLL_FAST_S, (end - now) * POLL_FRACTION))

    def _stop_quietly(self) -> None:
        self._helper_stop_failed = False
        try:
            self._command(registers.Command.STOP)
        except DriverError as exc:
            self._helper_stop_failed = True
            logger.warning("%s: stop after error not sent: %s", self.device, exc)

    def stop(self) -> None:
        """STOP (the controller ramps down at its acceleration) and wait until the moving bit
        clears, at most the ramp plus STANDSTILL_MARGIN_S; a waiter on this axis then raises."""
        self._wake.set()
        helper = self._stop_helper
        if helper is not None and helper.is_alive():
            # the STOP sent after a communication error is still waiting for its answer: a
            # second one would queue behind it on the lock and double the reply timeout
            helper.join(self.settings.timeout_s * (self.settings.retries + 1) + 0.1)
            if self._helper_stop_failed:
                raise self._comm("STOP after the communication error not answered")
        else:
            self._command(registers.Command.STOP)
        self._move_end = None
        deadline = time.monotonic() + self.stopping_seconds() + STANDSTILL_MARGIN_S
        pause = threading.Event()          # never set: a bounded sleep between polls
        while True:
            st, fault, _ = self._poll()
            self._check_fault(st, fault)
            if not st & registers.ST_MOVING:
                return
            now = time.monotonic()
            if now >= deadline:
                raise MotionTimeout(f"still moving {self.stopping_seconds() + STANDSTILL_MARGIN_S:.2g} s after STOP",
                                    device=self.device, axis=self.name)
            pause.wait(min(POLL_SETTLING_S, deadline - now))

    def stopping_seconds(self) -> float:
        return self.settings.speed / self.settings.accel

    def position(self) -> float:
        return self._poll()[2]

    def status(self) -> AxisStatus:
        st, fault, pos = self._poll()
        is_fault = bool(st & registers.ST_FAULT)
        return AxisStatus(position=pos, in_position=bool(st & registers.ST_IN_POSITION), homed=bool(st & registers.ST_HOMED),
                          enabled=bool(st & registers.ST_ENABLED), fault=is_fault,
                          fault_text=f"{fault}: {registers.fault_text(fault)}" if is_fault else "")

    def _shutdown(self) -> None:
        self._wake.set()
        if self._client is not None:
            for cmd in (registers.Command.STOP, registers.Command.DISABLE):
                try:
                    self._command(cmd)
                except DriverError as exc:
                    logger.warning("%s: %s at shutdown not sent: %s", self.device, cmd.name, exc)
                    break
        self._close()
