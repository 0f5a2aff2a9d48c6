"""The Modbus rotary-stage controller, emulated over TCP (loopback) or RTU (a pty pair).

Usage::

    emu = ModbusStageEmulator(plant, host="127.0.0.1", port=0, device_id=1).start()
    emu.port                       # the bound (ephemeral) TCP port
    rtu = ModbusStageRtuEmulator(plant, device_id=1).start()
    rtu.client_port                # the serial device the driver opens (e.g. /dev/pts/7)
    emu.stop(); rtu.stop()

Both run a pymodbus 3.16 server (SimDevice with an ``action`` hook) on an asyncio loop in a
background thread; ``StageLogic`` is the controller behind the register map of registers.py and
REGISTERS.md. The plant is SI (radians); the wire is millidegrees. Modbus has no unsolicited
frames, so motion bookkeeping (arrival, homing done, following error) is evaluated at each request,
from the plant's clock: no worker thread, nothing spins.

RTU: two pseudo-terminals joined by a relay thread (``select`` on both masters, like socat's
``pty,pty``): the server opens one slave, the driver the other.

Fault injection: ``inject_silent`` (controller stops answering and the stage stops),
``inject_fault(code)``, ``inject_stall`` (stage blocks; the following error trips at the next
request beyond the window), ``inject_late(delay_s)`` (answers delayed), ``inject_garbage``
(answers corrupted: RTU with a broken CRC, TCP with an undefined function code).
"""
from __future__ import annotations

import asyncio
import enum
import logging
import math
import os
import select
import threading
import tty
from dataclasses import dataclass

from pymodbus.constants import ExcCodes
from pymodbus.framer import FramerType
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from ..mechanism import Mechanism
from ..motion_profile import ProfileGenerator
from . import registers

logger = logging.getLogger(__name__)

MDEG_PER_RAD: float = 180.0 / math.pi * registers.UNITS_PER_DEGREE
START_TIMEOUT_S: float = 5.0


class Injection(enum.Enum):
    NONE = "none"
    SILENT = "stops answering"
    LATE = "late answers"
    GARBAGE = "garbage answers"


@dataclass(frozen=True)
class ModbusStageConfig:
    protocol_version: int = registers.encode_version(registers.PROTOCOL_MAJOR, registers.PROTOCOL_MINOR)
    firmware_version: int = registers.encode_version(registers.FIRMWARE_MAJOR, registers.FIRMWARE_MINOR)
    index_position: float | None = None   # SI (rad) plant position of the index mark; None: home here
    late_delay_s: float = 1.0


class StageLogic:
    """The controller: register reads and writes against a Mechanism. Thread-safe."""

    def __init__(self, plant: Mechanism, config: ModbusStageConfig) -> None:
        self.plant = plant
        self.config = config
        self.injection = Injection.NONE
        self._lock = threading.Lock()
        self._demand = ProfileGenerator(f"{plant.name} demand", plant.limits, plant.position())
        self._zero = 0.0
        self._enabled = False
        self._homed = False
        self._homing = False
        self._stalled = False
        self._fault = registers.FAULT_NONE
        self._moves = 0
        self._last_command = int(registers.Command.NONE)
        self._params = {registers.TARGET_POSITION.address: 0, registers.SPEED.address: 10_000, registers.ACCELERATION.address: 40_000,
                        registers.LIMIT_MIN.address: -(1 << 31), registers.LIMIT_MAX.address: (1 << 31) - 1,
                        registers.FOLLOWING_WINDOW.address: 500}

    # -- derived values ---------------------------------------------------------------------------
    def _mdeg(self, si: float) -> int:
        return round((si - self._zero) * MDEG_PER_RAD)

    def _si(self, mdeg: int) -> float:
        return mdeg / MDEG_PER_RAD + self._zero

    def _settled(self) -> bool:
        return self._demand.in_position() and self.plant.in_position() and not self._homing

    def _update_locked(self) -> None:
        """Arrival of a homing run and the following-error check, at request time."""
        if self._fault:
            return
        if self._homing and self._demand.in_position():
            if self._stalled:
                self._enter_fault_locked(registers.FAULT_HOMING)
                return
            assert self.config.index_position is not None
            self._zero = self.config.index_position
            self._homing = False
            self._homed = True
        err_mdeg = abs(self._demand.position() - self.plant.position()) * MDEG_PER_RAD
        if err_mdeg > self._params[registers.FOLLOWING_WINDOW.address]:
            self._enter_fault_locked(registers.FAULT_FOLLOWING_ERROR)

    def _enter_fault_locked(self, code: int) -> None:
        self._fault = code
        self._enabled = False
        self._homing = False
        self._stop_motion_locked()

    def _stop_motion_locked(self) -> None:
        """STOP, DISABLE, faults and a hung controller: the stage ramps to standstill
        (motion_profile.stopping_segment) and the demand follows the same ramp."""
        self.plant.stop()
        if self._stalled:
            self._demand.set_position(self.plant.position())
        else:
            self._demand.stop()

    def _status_locked(self) -> int:
        st = 0
        if self._enabled:
            st |= registers.ST_ENABLED
        if not self._settled():
            st |= registers.ST_MOVING
        elif self._enabled:
            st |= registers.ST_IN_POSITION
        if self._homed:
            st |= registers.ST_HOMED
        if self._fault:
            st |= registers.ST_FAULT
        return st

    def snapshot(self) -> list[int]:
        """The whole register block as the controller would answer it now."""
        with self._lock:
            self._update_locked()
            regs = [0] * registers.BLOCK_SIZE
            regs[registers.PROTOCOL_VERSION.address] = self.config.protocol_version
            regs[registers.FIRMWARE_VERSION.address] = self.config.firmware_version
            regs[registers.STATUS.address] = self._status_locked()
            regs[registers.FAULT_CODE.address] = self._fault
            a = registers.ACTUAL_POSITION.address
            regs[a:a + 2] = registers.to_words(self._mdeg(self.plant.position()), True)
            for reg in (registers.TARGET_POSITION, registers.SPEED, registers.ACCELERATION, registers.LIMIT_MIN, registers.LIMIT_MAX):
                regs[reg.address:reg.address + 2] = registers.to_words(self._params[reg.address], reg.signed)
            regs[registers.FOLLOWING_WINDOW.address] = self._params[registers.FOLLOWING_WINDOW.address]
            regs[registers.MOVE_COUNT.address] = self._moves & 0xFFFF
            # the last accepted command reads back, so an FC 6 reply (pymodbus re-reads) echoes it
            regs[registers.COMMAND.address] = self._last_command
            return regs

    # -- writes -------------------------------------------------------------------------------------
    def write(self, address: int, values: list[int]) -> ExcCodes | None:
        """Apply a FC 6/16 write; parameters first, then a command in the same write."""
        end = address + len(values)
        with self._lock:
            self._update_locked()
            updates: dict[int, int] = {}
            command: int | None = None
            for reg in registers.REGISTERS:
                lo, hi = reg.address, reg.address + reg.words
                if hi <= address or lo >= end:
                    continue
                if lo < address or hi > end or not reg.writable:
                    return ExcCodes.ILLEGAL_ADDRESS        # half a 32-bit pair, or read-only
                words = values[lo - address:hi - address]
                value = words[0] if reg.words == 1 else registers.from_words(words, reg.signed)
                if reg is registers.COMMAND:
                    command = value
                else:
                    updates[lo] = value
            if updates.get(registers.SPEED.address, 1) <= 0 or updates.get(registers.ACCELERATION.address, 1) <= 0:
                return ExcCodes.ILLEGAL_VALUE
            self._params.update(updates)
            if command is None:
                return None
            result = self._command_locked(command)
            if result is None:
                self._last_command = command
            return result

    def _command_locked(self, command: int) -> ExcCodes | None:
        try:
            cmd = registers.Command(command)
        except ValueError:
            return ExcCodes.ILLEGAL_VALUE
        if cmd is registers.Command.NONE:
            return None
        if cmd is registers.Command.CLEAR_FAULT:
            self._fault = registers.FAULT_NONE
            return None
        if cmd is registers.Command.STOP:
            self._stop_motion_locked()
            self._homing = False
            return None
        if cmd is registers.Command.DISABLE:
            self._stop_motion_locked()
            self._enabled = False
            return None
        if self._fault:
            return ExcCodes.DEVICE_FAILURE             # clear the fault first
        if cmd is registers.Command.ENABLE:
            self._enabled = True
            return None
        if not self._enabled or (cmd is registers.Command.HOME and not self._settled()):
            return ExcCodes.DEVICE_FAILURE             # not possible in the present state
        speed = self._params[registers.SPEED.address] / MDEG_PER_RAD
        accel = self._params[registers.ACCELERATION.address] / MDEG_PER_RAD
        if cmd is registers.Command.MOVE_ABSOLUTE:
            target = self._params[registers.TARGET_POSITION.address]
            if not self._params[registers.LIMIT_MIN.address] <= target <= self._params[registers.LIMIT_MAX.address]:
                return ExcCodes.ILLEGAL_VALUE          # refused before anything moves
            self._demand.command_move(self._si(target), speed, accel)
            if not self._stalled:
                self.plant.command_move(self._si(target), speed, accel)
            self._moves += 1
            return None
        # HOME
        self._homed = False
        if self.config.index_position is None:
            self._zero = self.plant.position()
            self._homed = True
            return None
        self._homing = True
        self._demand.command_move(self.config.index_position, speed, accel)
        if not self._stalled:
            self.plant.command_move(self.config.index_position, speed, accel)
        return None

    # -- injections ---------------------------------------------------------------------------------
    def inject_fault(self, code: int) -> None:
        with self._lock:
            self._enter_fault_locked(code)

    def inject_stall(self) -> None:
        with self._lock:
            self._stalled = True
            self.plant.freeze()

    def inject_silent(self) -> None:
        with self._lock:
            self.injection = Injection.SILENT
            self._stop_motion_locked()          # a hung controller de-energises the stage
            self._enabled = False

    def set_injection(self, injection: Injection) -> None:
        with self._lock:
            self.injection = injection

    def clear_injections(self) -> None:
        with self._lock:
            self.injection = Injection.NONE
            self._stalled = False


class _ServerThread:
    """An asyncio loop in a daemon thread that owns one pymodbus server."""

    def __init__(self, name: str) -> None:
        self._name = name
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._error: BaseException | None = None
        self.server = None

    def start(self, make_server) -> None:
        def run() -> None:
            loop = asyncio.new_event_loop()
            self._loop = loop
            asyncio.set_event_loop(loop)
            try:
                loop.run_until_complete(self._serve(make_server))
            except BaseException as exc:  # noqa: BLE001 - handed to start()'s caller
                self._error = exc
                self._ready.set()
            finally:
                loop.close()
        self._thread = threading.Thread(target=run, name=self._name, daemon=True)
        self._thread.start()
        if not self._ready.wait(START_TIMEOUT_S):
            raise RuntimeError(f"{self._name}: server did not start within {START_TIMEOUT_S} s")
        if self._error is not None:
            raise RuntimeError(f"{self._name}: server failed to start: {self._error}") from self._error

    async def _serve(self, make_server) -> None:
        self._stop = asyncio.Event()
        self.server = make_server()
        await self.server.serve_forever(background=True)
        self._ready.set()
        await self._stop.wait()
        await self.server.shutdown()

    def stop(self) -> None:
        if self._loop is None or self._thread is None or self._stop is None:
            return
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout=5.0)


class ModbusStageEmulator:
    """The stage controller on Modbus TCP. ``port=0`` binds an ephemeral port (see ``.port``)."""

    def __init__(self, plant: Mechanism, host: str = "127.0.0.1", port: int = 0, device_id: int = 1,
                 config: ModbusStageConfig | None = None) -> None:
        if not 1 <= device_id <= 247:
            raise ValueError(f"Modbus device id {device_id} outside 1..247")
        self.logic = StageLogic(plant, config or ModbusStageConfig())
        self.host = host
        self.port = port
        self.device_id = device_id
        self._thread = _ServerThread(f"modbus-stage-{device_id}")

    # -- pymodbus hooks (event-loop thread) ---------------------------------------------------------
    async def _action(self, function_code: int, start_address: int, address: int, count: int,
                      current_registers: list[int], set_values: list[int] | list[bool] | None) -> ExcCodes | None:
        result = None
        if set_values is not None:
            result = self.logic.write(address, [int(v) for v in set_values])
        # pymodbus stores written words after this hook; every read starts from a fresh snapshot
        current_registers[start_address:start_address + registers.BLOCK_SIZE] = self.logic.snapshot()
        if self.logic.injection is Injection.LATE:
            # the request took effect at once (a STOP still stops); only the answer is late
            await asyncio.sleep(self.logic.config.late_delay_s)
        return result

    def _trace_packet(self, sending: bool, data: bytes) -> bytes:
        if not sending:
            return data
        mode = self.logic.injection
        if mode is Injection.SILENT:
            return b""
        if mode is Injection.GARBAGE:
            return self._garbage(data)
        return data

    @staticmethod
    def _garbage(data: bytes) -> bytes:
        # MBAP header kept (so the frame is read whole), function code 0x63 is undefined
        return data[:7] + bytes([0x63]) + bytes(len(data) - 8)

    def _device(self) -> SimDevice:
        return SimDevice(id=self.device_id,
                         simdata=[SimData(0, count=registers.BLOCK_SIZE, values=0, datatype=DataType.REGISTERS)],
                         action=self._action)

    def _make_server(self):
        return ModbusTcpServer(self._device(), address=(self.host, self.port), trace_packet=self._trace_packet)

    def start(self) -> "ModbusStageEmulator":
        self._thread.start(self._make_server)
        sockets = self._thread.server.transport.sockets
        self.port = sockets[0].getsockname()[1]
        return self

    def stop(self) -> None:
        self._thread.stop()

    def __enter__(self) -> "ModbusStageEmulator":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- fault injection ------------------------------------------------------------------------------
    def inject_silent(self) -> None:
        self.logic.inject_silent()

    def inject_fault(self, code: int = registers.FAULT_OVERTEMPERATURE) -> None:
        self.logic.inject_fault(code)

    def inject_stall(self) -> None:
        self.logic.inject_stall()

    def inject_late(self) -> None:
        self.logic.set_injection(Injection.LATE)

    def inject_garbage(self) -> None:
        self.logic.set_injection(Injection.GARBAGE)

    def clear_injections(self) -> None:
        self.logic.clear_injections()


class _PtyLink:
    """Two pseudo-terminals whose masters are joined: a null-modem cable in software."""

    def __init__(self) -> None:
        self._a_master, self._a_slave = os.openpty()
        self._b_master, self._b_slave = os.openpty()
        for fd in (self._a_slave, self._b_slave):
            tty.setraw(fd)          # no echo or line editing before pyserial opens it
        self.server_port = os.ttyname(self._a_slave)
        self.client_port = os.ttyname(self._b_slave)
        self._wake_r, self._wake_w = os.pipe()
        self._thread = threading.Thread(target=self._relay, name="modbus-pty-link", daemon=True)
        self._thread.start()

    def _relay(self) -> None:
        peer = {self._a_master: self._b_master, self._b_master: self._a_master}
        while True:
            ready, _, _ = select.select([self._a_master, self._b_master, self._wake_r], [], [])
            if self._wake_r in ready:
                return
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                except OSError:             # the other side closed its slave for a moment
                    continue
                if data:
                    os.write(peer[fd], data)

    def close(self) -> None:
        os.write(self._wake_w, b"x")
        self._thread.join(timeout=2.0)
        for fd in (self._a_master, self._a_slave, self._b_master, self._b_slave, self._wake_r, self._wake_w):
            os.close(fd)


class ModbusStageRtuEmulator(ModbusStageEmulator):
    """The same controller on Modbus RTU over a pty pair; the driver opens ``client_port``."""

    def __init__(self, plant: Mechanism, device_id: int = 1, config: ModbusStageConfig | None = None,
                 baudrate: int = 115200) -> None:
        super().__init__(plant, device_id=device_id, config=config)
        self.baudrate = baudrate
        self._link: _PtyLink | None = None
        self.client_port = ""

    @staticmethod
    def _garbage(data: bytes) -> bytes:
        return data[:-1] + bytes([data[-1] ^ 0xFF])     # CRC no longer matches

    def _make_server(self):
        assert self._link is not None
        return ModbusSerialServer(self._device(), framer=FramerType.RTU, port=self._link.server_port,
                                  baudrate=self.baudrate, trace_packet=self._trace_packet)

    def start(self) -> "ModbusStageRtuEmulator":
        self._link = _PtyLink()
        self.client_port = self._link.client_port
        self._thread.start(self._make_server)
        return self

    def stop(self) -> None:
        self._thread.stop()
        if self._link is not None:
            self._link.close()
            self._link = None
