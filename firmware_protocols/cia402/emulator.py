"""A CiA 402 stage drive emulated as a canopen LocalNode, moving a Mechanism over real time.

Usage (the rig composition and the tests)::

    emu = CiA402Emulator("rig-can", node_id=3, plant=plant,
                         config=CiA402EmulatorConfig(increments_per_unit=1e6))  # 1 inc = 1 um
    emu.start()          # joins python-can's ``virtual`` bus on channel "rig-can"
    ...                  # a CiA402Axis on interface="virtual", channel="rig-can", node_id=3
    emu.stop()

Units: the plant is SI (m or rad); the wire is increments (``increments_per_unit`` per m or rad).
Drive position = (plant position - zero) * increments_per_unit, where ``zero`` is set by homing
(the physical mechanism never jumps; homing moves the drive's reference, as on a real drive).

One worker thread owns the motion bookkeeping (target reached, following error, homing) and the
event-driven TPDO; SDO/RPDO/NMT callbacks arrive on the network's notifier thread. Both take
``self._cond``; the worker sleeps on it until the next motion event, never spins.

Fault injection (``inject_*``): drop off the bus (heartbeat and every answer stop; the drive's
communication-loss reaction stops the axis), enter a fault (EMCY + 0x603F), stall (the mechanism
stops while the demand position runs on, until the following error trips), late answers (SDO
responses delayed), garbage (malformed SDO responses and short TPDOs), PDO silence (TPDOs stop,
heartbeat and SDO go on) and an NMT change of its own (``inject_nmt``: pre-operational, reboot).
"""
from __future__ import annotations

import enum
import logging
import threading
import time
from dataclasses import dataclass

import canopen
from canopen.sdo import SdoAbortedError

from ..mechanism import Mechanism
from ..motion_profile import ProfileGenerator
from . import objects as cia

logger = logging.getLogger(__name__)

SDO_ABORT_VALUE_RANGE: int = 0x06090030      # CiA 301: value range of parameter exceeded
SDO_ABORT_STATE: int = 0x08000022            # CiA 301: not possible in the present device state
GARBAGE_SDO: bytes = bytes([0xE7, 0x13, 0x37, 0x00, 0xDE, 0xAD, 0xBE, 0xEF])  # ccs 7: undefined
#: The notifier's receive timeout bounds how long stop() waits for it; canopen's 1 s default
#: made every emulator stop take a second. 4 idle wake-ups a second cost nothing measurable.
NOTIFIER_CYCLE_S: float = 0.25
GARBAGE_PDO: bytes = bytes([0xFF, 0x01, 0x7E])                              # 3 of 6 bytes


class Injection(enum.Enum):
    NONE = "none"
    OFF_BUS = "off bus"
    LATE = "late answers"
    GARBAGE = "garbage answers"
    PDO_SILENT = "TPDOs stop"      # heartbeat and SDO go on (a mapping lost in a firmware bug)


@dataclass(frozen=True)
class CiA402EmulatorConfig:
    """``increments_per_unit``: increments per metre (linear) or per radian (rotary)."""

    increments_per_unit: float
    revision: int = cia.encode_revision(cia.PROTOCOL_MAJOR, cia.PROTOCOL_MINOR)
    switch_position: float | None = None   # SI plant position of the negative limit switch
    motion_update_s: float = 0.05          # TPDO period while moving (20 Hz: position display only;
                                           # arrival and faults are sent at once, on change)
    late_delay_s: float = 1.0              # how late a LATE answer comes
    interface: str = "virtual"

    def __post_init__(self) -> None:
        if not self.increments_per_unit > 0:
            raise ValueError("increments_per_unit must be positive")


class _EmulatorNetwork(canopen.Network):
    """The emulator's own network: the one place where wire-level injections act on frames."""

    def __init__(self, emulator: "CiA402Emulator") -> None:
        super().__init__()
        self._emulator = emulator

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        mode = self._emulator.injection
        node_id = self._emulator.node_id
        if mode is Injection.OFF_BUS:
            return
        if mode is Injection.LATE and can_id == 0x580 + node_id:
            t = threading.Timer(self._emulator.config.late_delay_s, self._send_late, (can_id, bytes(data)))
            t.daemon = True
            t.start()
            return
        if mode is Injection.PDO_SILENT and 0x180 <= can_id - node_id <= 0x480 and (can_id - node_id) % 0x100 == 0x80:
            return
        if mode is Injection.GARBAGE:
            if can_id == 0x580 + node_id:
                data = GARBAGE_SDO
            elif 0x180 <= can_id - node_id <= 0x480 and (can_id - node_id) % 0x100 == 0x80:
                data = GARBAGE_PDO
        super().send_message(can_id, data, remote)

    def _send_late(self, can_id: int, data: bytes) -> None:
        if self.bus is not None and self._emulator.injection is Injection.LATE:
            try:
                super().send_message(can_id, data)
            except Exception:  # the bus may have been shut down meanwhile  # noqa: BLE001
                logger.debug("late SDO answer dropped: bus closed")


class CiA402Emulator:
    """The stage drive of PROTOCOL.md on a python-can bus, driving ``plant``."""

    def __init__(self, channel: str, node_id: int, plant: Mechanism, config: CiA402EmulatorConfig) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"CANopen node id {node_id} outside 1..127")
        self.channel = channel
        self.node_id = node_id
        self.plant = plant
        self.config = config
        self.injection = Injection.NONE
        self._k = config.increments_per_unit
        # The demand generator: where the profile says the axis should be. Equal to the plant
        # unless the mechanism stalls; the difference is the following error.
        self._demand = ProfileGenerator(f"{plant.name} demand", plant.limits, plant.position())
        self._cond = threading.Condition()
        self._state = cia.DriveState.SWITCH_ON_DISABLED
        self._mode = 0
        self._cw = 0
        self._target_inc = 0
        self._error_code = cia.ERR_NONE
        self._zero = 0.0
        self._homed = False
        self._homing = False          # a homing run is in progress
        self._homing_attained = False
        self._homing_error = False
        self._ack = False
        self._following_error = False
        self._stalled = False
        self._last_sw: int | None = None
        self._tx_now = False
        self._next_periodic = 0.0
        self._running = False
        self._thread: threading.Thread | None = None
        self.network: _EmulatorNetwork | None = None
        self.node: canopen.LocalNode | None = None

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self) -> "CiA402Emulator":
        net = _EmulatorNetwork(self)
        net.NOTIFIER_CYCLE = NOTIFIER_CYCLE_S
        net.connect(interface=self.config.interface, channel=self.channel, receive_own_messages=False)
        node = canopen.LocalNode(self.node_id, str(cia.EDS_PATH))
        node.sdo[cia.IDENTITY][cia.IDENTITY_REVISION].raw = self.config.revision
        node.add_read_callback(self._on_sdo_read)
        node.add_write_callback(self._on_sdo_write)
        net.add_node(node)
        net.subscribe(0, self._on_nmt)            # after NmtSlave's own handler
        self.network, self.node = net, node
        self._running = True
        self._thread = threading.Thread(target=self._run, name=f"cia402-emu-{self.node_id}", daemon=True)
        self._thread.start()
        node.nmt.send_command(0x82)               # reset communication: boot-up message
        node.nmt.send_command(0x80)               # -> pre-operational, heartbeat producer starts
        return self

    def stop(self) -> None:
        with self._cond:
            if not self._running:
                return
            self._running = False
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        assert self.node is not None and self.network is not None
        self.node.nmt.stop_heartbeat()
        self.network.disconnect()

    def __enter__(self) -> "CiA402Emulator":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- fault injection ------------------------------------------------------------------------
    def inject_off_bus(self) -> None:
        """The drive goes silent (cable pulled); its communication-loss reaction stops the axis."""
        with self._cond:
            self.injection = Injection.OFF_BUS
            self._stop_motion_locked()
        assert self.node is not None
        self.node.nmt.stop_heartbeat()

    def inject_fault(self, code: int = cia.ERR_DRIVE_TEMPERATURE) -> None:
        with self._cond:
            self._enter_fault_locked(code)

    def inject_stall(self) -> None:
        """The mechanism blocks: the plant stops, the demand runs on until the following error trips."""
        with self._cond:
            self._stalled = True
            self.plant.freeze()
            self._cond.notify_all()

    def inject_nmt(self, command: int) -> None:
        """The drive changes NMT state by itself: 0x80 pre-operational (its PDOs stop), 0x82 reset
        communication (boot-up message, then pre-operational, as after a brown-out)."""
        assert self.node is not None
        self.node.nmt.send_command(command)
        if command in (0x81, 0x82):
            self.node.nmt.send_command(0x80)
        self._nmt_changed()

    def inject_pdo_silence(self) -> None:
        with self._cond:
            self.injection = Injection.PDO_SILENT

    def inject_late(self) -> None:
        with self._cond:
            self.injection = Injection.LATE

    def inject_garbage(self) -> None:
        with self._cond:
            self.injection = Injection.GARBAGE
            self._tx_now = True
            self._cond.notify_all()

    def clear_injections(self) -> None:
        with self._cond:
            was_off = self.injection is Injection.OFF_BUS
            self.injection = Injection.NONE
            self._stalled = False
        if was_off and self.node is not None:
            self.node.nmt.start_heartbeat(self.node.sdo[cia.HEARTBEAT_PRODUCER].raw)

    # -- derived values -------------------------------------------------------------------------
    def position_increments(self) -> int:
        return round((self.plant.position() - self._zero) * self._k)

    def _to_si(self, increments: int) -> float:
        return increments / self._k + self._zero

    def _param(self, index: int, sub: int = 0) -> int:
        """A parameter as the master last wrote it over SDO, else the EDS default."""
        assert self.node is not None
        obj = self.node.object_dictionary[index]
        if not isinstance(obj, canopen.objectdictionary.ODVariable):
            obj = obj[sub]
        data = self.node.data_store.get(index, {}).get(sub)
        return int(obj.default) if data is None else int(obj.decode_raw(data))

    def _statusword_locked(self) -> int:
        sw = cia.STATE_BITS[self._state] | cia.SW_REMOTE
        if self._state is not cia.DriveState.QUICK_STOP_ACTIVE:
            sw |= cia.SW_QUICK_STOP                    # active low: set = no quick stop
        if self._state in (cia.DriveState.READY_TO_SWITCH_ON, cia.DriveState.SWITCHED_ON,
                           cia.DriveState.OPERATION_ENABLED, cia.DriveState.QUICK_STOP_ACTIVE):
            sw |= cia.SW_VOLTAGE_ENABLED
        settled = self._demand.in_position() and self.plant.in_position()
        if self._mode == cia.OpMode.HOMING:
            if self._homing_attained:
                sw |= cia.SW_HOMING_ATTAINED
            if self._homing_error:
                sw |= cia.SW_HOMING_ERROR
            if not self._homing:
                sw |= cia.SW_TARGET_REACHED
        else:
            if self._ack:
                sw |= cia.SW_SET_POINT_ACK
            if self._following_error:
                sw |= cia.SW_FOLLOWING_ERROR
            if settled and not self._stalled_moving() and self._state is cia.DriveState.OPERATION_ENABLED:
                sw |= cia.SW_TARGET_REACHED
        if self._homed:
            sw |= cia.SW_HOMED
        return sw

    def _stalled_moving(self) -> bool:
        return self._stalled and not self._demand.in_position()

    # -- SDO callbacks (notifier thread) ----------------------------------------------------------
    def _on_sdo_read(self, index: int, subindex: int, od: object) -> int | None:
        with self._cond:
            if index == cia.STATUSWORD:
                return self._statusword_locked()
            if index == cia.POSITION_ACTUAL:
                return self.position_increments()
            if index == cia.MODES_OF_OPERATION_DISPLAY:
                return self._mode
            if index == cia.MODES_OF_OPERATION:
                return self._mode
            if index == cia.ERROR_CODE:
                return self._error_code
            if index == cia.CONTROLWORD:
                return self._cw
            if index == cia.TARGET_POSITION:
                return self._target_inc
            if index == cia.ERROR_REGISTER:
                return cia.ERROR_REGISTER_GENERIC if self._error_code else 0
        return None

    def _on_sdo_write(self, index: int, subindex: int, od: object, data: bytes) -> None:
        if self.injection is Injection.OFF_BUS:
            return
        value = od.decode_raw(data)  # type: ignore[attr-defined]
        with self._cond:
            if index == cia.MODES_OF_OPERATION:
                if value not in (int(m) for m in cia.OpMode):
                    raise SdoAbortedError(SDO_ABORT_VALUE_RANGE)
                # CiA 402: the mode may change in Operation enabled only at standstill, i.e. with
                # 'target reached' (statusword bit 10) set; the same bit the master waits for.
                if (value != self._mode and self._state is cia.DriveState.OPERATION_ENABLED
                        and not self._statusword_locked() & cia.SW_TARGET_REACHED):
                    raise SdoAbortedError(SDO_ABORT_STATE)
                self._mode = int(value)
            elif index == cia.HOMING_METHOD and value not in cia.SUPPORTED_HOMING_METHODS:
                raise SdoAbortedError(SDO_ABORT_VALUE_RANGE)
            elif index == cia.TARGET_POSITION:
                self._target_inc = int(value)
            elif index == cia.CONTROLWORD:
                self._controlword_locked(int(value))
            self._tx_now = True
            self._cond.notify_all()

    # -- NMT and RPDO ----------------------------------------------------------------------------
    def _on_nmt(self, can_id: int, data: bytes, timestamp: float) -> None:
        self._nmt_changed()

    def _nmt_changed(self) -> None:
        assert self.node is not None
        if self.node.nmt.state != "OPERATIONAL":
            # abort connection option (0x6007) of this drive: quick stop when PDOs end
            with self._cond:
                if self._state is cia.DriveState.OPERATION_ENABLED and self._active_locked():
                    self._stop_motion_locked()
                    self._cond.notify_all()
            return
        if self.node.nmt.state == "OPERATIONAL":
            # PDO configuration is read from our own object dictionary (the master may have
            # remapped it over SDO while pre-operational).
            self.node.tpdo.read(from_od=False)
            self.node.rpdo.read(from_od=False)
            for pdo_map in self.node.rpdo.map.values():
                if pdo_map.enabled and self._on_rpdo not in pdo_map.callbacks:
                    pdo_map.add_callback(self._on_rpdo)
            with self._cond:
                self._tx_now = True
                self._cond.notify_all()

    def _on_rpdo(self, pdo_map: canopen.pdo.PdoMap) -> None:
        assert self.node is not None
        if (self.injection is Injection.OFF_BUS or self.node.nmt.state != "OPERATIONAL"
                or len(pdo_map.data) * 8 != pdo_map.length):
            return
        values = {var.od.index: int(var.raw) for var in pdo_map}
        with self._cond:
            if cia.TARGET_POSITION in values:
                self._target_inc = values[cia.TARGET_POSITION]
            if cia.CONTROLWORD in values:
                self._controlword_locked(values[cia.CONTROLWORD])
            self._tx_now = True
            self._cond.notify_all()

    # -- the CiA 402 state machine -----------------------------------------------------------------
    def _controlword_locked(self, cw: int) -> None:
        prev, self._cw = self._cw, cw
        S = cia.DriveState
        rising = cw & ~prev
        if self._state is S.FAULT:
            if rising & cia.CW_FAULT_RESET:
                self._error_code = cia.ERR_NONE
                self._following_error = False
                self._homing_error = False
                self._state = S.SWITCH_ON_DISABLED
                assert self.node is not None
                self.node.emcy.reset()
            return
        if cw & 0x82 == 0x00:                                     # disable voltage
            self._disable_locked(S.SWITCH_ON_DISABLED)
        elif cw & 0x86 == 0x02:                                   # quick stop
            self._disable_locked(S.SWITCH_ON_DISABLED)
        elif cw & 0x87 == 0x06:                                   # shutdown
            if self._state in (S.SWITCH_ON_DISABLED, S.SWITCHED_ON, S.OPERATION_ENABLED):
                self._disable_locked(S.READY_TO_SWITCH_ON)
        elif cw & 0x8F == 0x07:                                   # switch on / disable operation
            if self._state in (S.READY_TO_SWITCH_ON, S.OPERATION_ENABLED):
                self._disable_locked(S.SWITCHED_ON)
        elif cw & 0x8F == 0x0F:                                   # enable operation
            if self._state in (S.SWITCHED_ON, S.QUICK_STOP_ACTIVE):
                self._state = S.OPERATION_ENABLED
            if self._state is S.OPERATION_ENABLED:
                self._operation_bits_locked(cw, rising)
        if not cw & cia.CW_NEW_SET_POINT:
            self._ack = False

    def _disable_locked(self, new_state: "cia.DriveState") -> None:
        if self._state is cia.DriveState.OPERATION_ENABLED:
            self._stop_motion_locked()
        self._state = new_state

    def _operation_bits_locked(self, cw: int, rising: int) -> None:
        if cw & cia.CW_HALT:
            # a repeated halt at standstill changes nothing (it does not restart the settling)
            if self._homing or self._demand.is_moving() or self.plant.is_moving():
                self._stop_motion_locked()
            return
        if not rising & cia.CW_NEW_SET_POINT:
            return
        if self._mode == cia.OpMode.PROFILE_POSITION:
            self._start_profile_move_locked(cw)
        elif self._mode == cia.OpMode.HOMING:
            self._start_homing_locked()

    def _start_profile_move_locked(self, cw: int) -> None:
        target = self._target_inc + (self.position_increments() if cw & cia.CW_RELATIVE else 0)
        lo = self._param(cia.SOFTWARE_POSITION_LIMIT, cia.SW_LIMIT_MIN)
        hi = self._param(cia.SOFTWARE_POSITION_LIMIT, cia.SW_LIMIT_MAX)
        self._ack = True
        if not lo <= target <= hi:
            self._enter_fault_locked(cia.ERR_SOFTWARE_LIMIT)
            return
        speed = self._param(cia.PROFILE_VELOCITY) / self._k
        accel = min(self._param(cia.PROFILE_ACCELERATION), self._param(cia.PROFILE_DECELERATION)) / self._k
        if speed <= 0 or accel <= 0:
            self._enter_fault_locked(cia.ERR_FOLLOWING_ERROR)
            return
        target_si = self._to_si(target)
        self._demand.command_move(target_si, speed, accel)
        if not self._stalled:
            self.plant.command_move(target_si, speed, accel)
        self._next_periodic = time.monotonic()

    def _start_homing_locked(self) -> None:
        method = self._param(cia.HOMING_METHOD)
        self._homing_attained = False
        self._homing_error = False
        self._homed = False
        if method in (cia.HomingMethod.CURRENT_POSITION, cia.HomingMethod.CURRENT_POSITION_LEGACY):
            self._finish_homing_locked(self.plant.position())
            return
        # NEGATIVE_LIMIT_SWITCH: search at the switch speed; failure if there is no switch
        if self.config.switch_position is None or self._stalled:
            self._homing_error = True
            self._enter_fault_locked(cia.ERR_HOMING)
            return
        speed = self._param(cia.HOMING_SPEEDS, cia.HOMING_SPEED_SWITCH) / self._k
        accel = self._param(cia.HOMING_ACCELERATION) / self._k
        self._homing = True
        self._demand.command_move(self.config.switch_position, speed, accel)
        self.plant.command_move(self.config.switch_position, speed, accel)
        self._next_periodic = time.monotonic()

    def _finish_homing_locked(self, reference_si: float) -> None:
        """The reference point reads the home offset (0x607C) from now on."""
        self._zero = reference_si - self._param(cia.HOME_OFFSET) / self._k
        self._homing = False
        self._homing_attained = True
        self._homed = True

    def _stop_motion_locked(self) -> None:
        """Halt, quick stop, disable, fault and communication-loss reactions: the axis ramps to
        standstill (motion_profile.stopping_segment) and the demand follows the same ramp."""
        self.plant.stop()
        if self._stalled:
            self._demand.set_position(self.plant.position())
        else:
            self._demand.stop()
        self._homing = False

    def _enter_fault_locked(self, code: int) -> None:
        self._stop_motion_locked()
        if code == cia.ERR_FOLLOWING_ERROR:
            self._following_error = True
        self._error_code = code
        self._state = cia.DriveState.FAULT
        register = cia.ERROR_REGISTER_GENERIC
        if code & 0xF000 == 0x2000:
            register |= cia.ERROR_REGISTER_CURRENT
        elif code & 0xF000 == 0x3000:
            register |= cia.ERROR_REGISTER_VOLTAGE
        elif code & 0xF000 == 0x4000:
            register |= cia.ERROR_REGISTER_TEMPERATURE
        elif code & 0xF000 == 0xF000 or code & 0xFF00 == 0x8600:
            register |= cia.ERROR_REGISTER_MANUFACTURER
        assert self.node is not None
        self.node.emcy.send(code, register)
        self._tx_now = True
        self._cond.notify_all()

    # -- worker: motion bookkeeping and event-driven TPDO ------------------------------------------
    def _active_locked(self) -> bool:
        return self._homing or not self._demand.in_position() or not self.plant.in_position()

    def _update_locked(self) -> None:
        if self._state is not cia.DriveState.OPERATION_ENABLED:
            return
        if self._homing and self._demand.in_position():
            if self._stalled:
                self._homing_error = True
                self._enter_fault_locked(cia.ERR_HOMING)
            else:
                assert self.config.switch_position is not None
                self._finish_homing_locked(self.config.switch_position)
            return
        window = self._param(cia.FOLLOWING_ERROR_WINDOW)
        if abs(self._demand.position() - self.plant.position()) * self._k > window:
            self._enter_fault_locked(cia.ERR_FOLLOWING_ERROR)

    def _tpdo_frames_locked(self) -> list[tuple[int, bytes]]:
        assert self.node is not None
        if self.node.nmt.state != "OPERATIONAL":
            return []
        frames = []
        sw = self._statusword_locked()
        live = {cia.STATUSWORD: sw, cia.POSITION_ACTUAL: self.position_increments(),
                cia.MODES_OF_OPERATION_DISPLAY: self._mode, cia.ERROR_CODE: self._error_code}
        for pdo_map in self.node.tpdo.map.values():
            if not pdo_map.enabled or not len(pdo_map):
                continue
            for var in pdo_map:
                var.raw = live.get(var.od.index, 0)
            frames.append((pdo_map.cob_id, bytes(pdo_map.data)))
        self._last_sw = sw
        return frames

    def _sw_unsent_locked(self) -> bool:
        """The statusword differs from the last one put in a TPDO, and TPDOs can go out."""
        assert self.node is not None
        return (self.injection is not Injection.OFF_BUS and self.node.nmt.state == "OPERATIONAL"
                and self._statusword_locked() != self._last_sw)

    def _run(self) -> None:
        next_event = time.monotonic()
        while True:
            with self._cond:
                if not self._running:
                    return
                now = time.monotonic()
                timeout = max(0.0, next_event - now)
                if self._active_locked():
                    timeout = min(timeout, max(0.0, self._next_periodic - now),
                                  max(self._demand.remaining_seconds(), self.plant.remaining_seconds()) + 1e-3)
                # A statusword change since the last TPDO (e.g. 'target reached' becoming true
                # just after a periodic send, once the motion ended) is sent now, not at the
                # event timer: checked before sleeping, not only after waking.
                if not self._tx_now and not self._sw_unsent_locked():
                    self._cond.wait(timeout)
                if not self._running:
                    return
                self._update_locked()
                now = time.monotonic()
                changed = self._sw_unsent_locked()
                periodic = self._active_locked() and now >= self._next_periodic
                timer_due = now >= next_event
                send = self._tx_now or changed or periodic or timer_due
                self._tx_now = False
                frames = self._tpdo_frames_locked() if send and self.injection is not Injection.OFF_BUS else []
                if periodic or send:
                    self._next_periodic = now + self.config.motion_update_s
                if send:
                    event_ms = self._param(cia.TPDO1_COMM, cia.TPDO_EVENT_TIMER_SUB)
                    next_event = now + (event_ms / 1000.0 if event_ms else 3600.0)
                assert self.network is not None
                for cob_id, data in frames:
                    try:
                        self.network.send_message(cob_id, data)
                    except Exception:  # noqa: BLE001 - bus closing under us at stop()
                        logger.debug("TPDO 0x%X not sent: bus closed", cob_id)

