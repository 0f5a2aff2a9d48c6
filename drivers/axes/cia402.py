"""CiA 402 stage drive over CANopen (python-can + canopen): profile position and homing.

Wire definition: firmware_protocols/cia402/PROTOCOL.md. Positions are SI (m or rad) at the Axis
interface and drive increments on the wire; ``increments_per_mm`` / ``increments_per_deg`` is the
config value at the edge.

Why a RemoteNode and our own 402 logic rather than canopen's BaseNode402: its state setter polls
with sleeps, its op_mode setter only logs a refused mode switch, and homing() returns False
instead of raising (docs/METHOD.md). Here every wait blocks on ``self._cond``, which the network's
notifier thread signals on each TPDO, EMCY or heartbeat; errors found on that thread are stored and
re-raised on the caller's thread (with canopen's ``Network.check()`` for the notifier itself).

Threads: ``stop()`` may come from another thread while one waits on the axis (AxesRig stops all
axes at once). canopen's SDO client is not thread-safe, so ``self._io_lock`` (the axis lock) is
held for every SDO transfer and RPDO send and for every change of the command state (controlword,
target, halt, move bookkeeping), never while blocking on ``self._cond`` (lock order: io, then
cond). A halt therefore cannot be overwritten by a concurrent move hand-shake, and the halt bit
stays set until the next move: on a real drive, clearing it in profile position mode resumes
the interrupted positioning.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import can
import canopen
from canopen.emcy import EmcyError
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from acr.drivers.axis import Axis, AxisKind, AxisStatus, TravelLimits
from acr.drivers.errors import (CommunicationError, DeviceFault, DriverConfigError, DriverError,
                            FirmwareVersionError, MotionTimeout)
from acr.firmware_protocols.cia402 import objects as cia

from acr.drivers.config_reader import config_message

from .can_network import CanNetworkPool, SharedCanNetwork

logger = logging.getLogger(__name__)

#: A heartbeat is lost after this many producer periods without one (CiA 301 practice: 1.5-3).
HEARTBEAT_MISSES = 3
#: A 402 state transition or a set-point acknowledge takes a few drive cycles; 0.5 s is generous.
STATE_TIMEOUT_S = 0.5
# A halted drive reports standstill ('target reached' under halt) after its deceleration ramp
# (speed / accel) and its own settle time, unknown here: this much beyond the ramp (the shipped
# scenes settle in 0.2 s).
STANDSTILL_MARGIN_S = 1.0
#: Time for the first TPDO after NMT start (event-driven TPDOs are sent on entering OPERATIONAL).
FIRST_PDO_TIMEOUT_S = 1.0
#: A mode change waits for standstill: a halted drive decelerates (halt deceleration 0x6085)
#: and settles; the emulated stage settles within 0.3 s.
MODE_SWITCH_WAIT_S = 2.0
#: A halted move counts as arrived when the drive stopped this close to the target (increments).
ARRIVAL_TOLERANCE_INC = 1
#: canopen's notifier blocks this long in recv(); it bounds shutdown(), 1 s by default.
NOTIFIER_CYCLE_S = 0.25
TPDO1_BYTES = 6
#: While waiting for motion, one SDO read per this period: a late SDO server is then seen within
#: SDO_PROBE_S + sdo_timeout_s (0.55 s by default; a fault is reported within 1 s, docs/SAFETY.md).
SDO_PROBE_S = 0.25
#: TPDO1's event timer is this many heartbeat periods; PDO_MISSES of them missing is a timeout.
#: One period, three misses: a PDO-silent drive is seen after 3 periods (0.6 s on the emulated
#: rig's 200 ms heartbeat, 0.3 s at the 100 ms default), which leaves the rest of the 1 s fault
#: bound for the stop; one lost TPDO (a 2-period gap) is ridden out with a period of jitter to
#: spare. Two periods and two misses were too slow to see (docs/SAFETY.md, "TPDO silence").
TPDO_EVENT_TIMER_HEARTBEATS = 1
PDO_MISSES = 3
#: A TPDO timeout with the heartbeats silent for more than this many periods too is the node
#: gone (named 'heartbeat lost'); with a live heartbeat it is the PDO alone.
NODE_SILENT_HEARTBEATS = 2
#: A heartbeat watcher that woke more than a producer period late re-checks after this long
#: before it judges a silence (see _watch_heartbeat): adds at most this to a real loss's latency.
WATCHER_LATE_RECHECK_S = 0.02
NMT_BOOTUP = 0                       # CiA 301 heartbeat state byte values
NMT_OPERATIONAL = 5                      # statusword u16 + position actual i32
MIN_PROTOCOL_MINOR = 2               # the 0x1018:03 minor this driver needs (PROTOCOL.md)


@dataclass(frozen=True)
class CiA402Settings:
    interface: str
    channel: str
    bitrate: int
    node_id: int
    kind: AxisKind
    increments_per_unit: float        # per m or per rad (SI)
    limits: TravelLimits              # SI
    speed: float                      # SI/s
    accel: float                      # SI/s^2
    homing_method: int
    homing_speed: float               # SI/s
    following_window: float           # SI
    heartbeat_ms: int
    sdo_timeout_s: float


class CiA402Axis(Axis):
    """One CiA 402 drive (profile position mode) as an Axis. Call ``enable()`` first."""

    @classmethod
    def on_network(cls, name: str, settings: CiA402Settings,
                   networks: CanNetworkPool | None = None) -> "CiA402Axis":
        """``networks``: the rig's pool, so that axes on one channel share one bus and notifier."""
        bus = None if networks is None else networks.get(settings.interface, settings.channel, settings.bitrate,
                                                          NOTIFIER_CYCLE_S, axis=name)
        return cls(name, settings, bus)

    def __init__(self, name: str, settings: CiA402Settings, bus: SharedCanNetwork | None = None) -> None:
        super().__init__(name, settings.kind, settings.limits)
        self.settings = settings
        # Without a pool the axis has a network of its own.
        self._bus = bus or SharedCanNetwork(settings.interface, settings.channel, settings.bitrate, NOTIFIER_CYCLE_S)
        self.device = f"CANopen {settings.interface}:{settings.channel} node {settings.node_id}"
        self._k = settings.increments_per_unit
        self._cond = threading.Condition()
        # The axis lock (module docstring): SDO, RPDO and the command state below it.
        self._io_lock = threading.RLock()
        self._halted = False
        self._network: canopen.Network | None = None
        self._node: canopen.RemoteNode | None = None
        self._sw: int | None = None
        self._actual_inc = 0
        self._tpdo_seq = 0
        self._fresh_waiters = 0               # waits whose predicate counts TPDOs (see _wait)
        self._error: DriverError | None = None
        self._last_heartbeat = 0.0
        self._last_tpdo = 0.0
        self._not_operational = 0
        self._watch_stop = threading.Event()
        self._watchdog: threading.Thread | None = None
        self._cw = 0
        self._target_inc = 0
        self._move_seq: int | None = None     # TPDO count at the set-point acknowledge
        self._move_target: float | None = None

    # -- errors named for this device and axis -------------------------------------------------
    def _comm(self, message: str) -> CommunicationError:
        return CommunicationError(message, device=self.device, axis=self.name)

    def _fault(self, message: str, code: int = 0, text: str = "") -> DeviceFault:
        return DeviceFault(message, code=code, text=text, device=self.device, axis=self.name)

    def _sdo(self, what: str, fn: Callable[[], Any]) -> Any:
        """Run one SDO transfer; canopen's errors become ours, the abort code kept."""
        try:
            with self._io_lock:             # canopen's SDO client is not thread-safe
                return fn()
        except SdoAbortedError as exc:
            raise self._fault(f"SDO {what} refused", code=exc.code, text=str(exc)) from exc
        except SdoCommunicationError as exc:
            with self._cond:
                stored = self._error
            if stored is not None:          # e.g. the heartbeat was lost meanwhile: the cause
                raise stored from exc
            raise self._comm(f"SDO {what}: {exc} (timeout {self.settings.sdo_timeout_s:g} s)") from exc
        except can.CanError as exc:
            raise self._comm(f"CAN bus error during SDO {what}: {exc}") from exc

    def _read(self, index: int, sub: int | None = None) -> int:
        assert self._node is not None
        var = self._node.sdo[index] if sub is None else self._node.sdo[index][sub]
        return int(self._sdo(f"read 0x{index:04X}:{sub or 0:02X}", lambda: var.raw))

    def _write(self, index: int, value: int, sub: int | None = None) -> None:
        assert self._node is not None
        var = self._node.sdo[index] if sub is None else self._node.sdo[index][sub]

        def do() -> None:
            var.raw = value
        self._sdo(f"write 0x{index:04X}:{sub or 0:02X} = {value}", do)

    # -- connection ------------------------------------------------------------------------------
    def connect(self) -> None:
        """Bus, identity and protocol version check, heartbeat, PDO mapping, NMT OPERATIONAL."""
        if self._network is not None:
            return
        s = self.settings
        try:
            net = self._bus.acquire()
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise self._comm(f"cannot open CAN interface: {exc}") from exc
        if s.node_id in net:
            self._bus.release()
            raise DriverConfigError(config_message(f"{self.name}.node_id", f"used by another axis on "
                                                   f"{s.interface}:{s.channel}", value=s.node_id))
        node = canopen.RemoteNode(s.node_id, str(cia.EDS_PATH))
        node.sdo.RESPONSE_TIMEOUT = s.sdo_timeout_s
        net.add_node(node)
        node.emcy.add_callback(self._on_emcy)
        node.nmt.add_heartbeat_callback(self._on_heartbeat)
        self._network, self._node = net, node
        try:
            self._configure(node)
        except BaseException:
            self._disconnect()
            raise

    def _configure(self, node: canopen.RemoteNode) -> None:
        s = self.settings
        node.nmt.state = "PRE-OPERATIONAL"
        vendor = self._read(cia.IDENTITY, cia.IDENTITY_VENDOR)
        product = self._read(cia.IDENTITY, cia.IDENTITY_PRODUCT)
        major, minor = cia.decode_revision(self._read(cia.IDENTITY, cia.IDENTITY_REVISION))
        if (vendor, product) != (cia.VENDOR_ID, cia.PRODUCT_CODE):
            raise FirmwareVersionError(f"not an acr stage drive (vendor 0x{vendor:08X}, product 0x{product:08X})",
                                       device=self.device, axis=self.name)
        if major != cia.PROTOCOL_MAJOR or minor < MIN_PROTOCOL_MINOR:
            raise FirmwareVersionError(f"drive protocol {major}.{minor}, driver needs "
                                       f"{cia.PROTOCOL_MAJOR}.{MIN_PROTOCOL_MINOR} or a later {cia.PROTOCOL_MAJOR}.x",
                                       device=self.device, axis=self.name)
        k = self._k
        self._write(cia.HEARTBEAT_PRODUCER, s.heartbeat_ms)
        self._write(cia.SOFTWARE_POSITION_LIMIT, round(s.limits.low * k), cia.SW_LIMIT_MIN)
        self._write(cia.SOFTWARE_POSITION_LIMIT, round(s.limits.high * k), cia.SW_LIMIT_MAX)
        self._write(cia.PROFILE_VELOCITY, max(1, round(s.speed * k)))
        self._write(cia.PROFILE_ACCELERATION, max(1, round(s.accel * k)))
        self._write(cia.PROFILE_DECELERATION, max(1, round(s.accel * k)))
        self._write(cia.FOLLOWING_ERROR_WINDOW, max(1, round(s.following_window * k)))
        self._write(cia.HOMING_METHOD, s.homing_method)
        self._write(cia.HOMING_SPEEDS, max(1, round(s.homing_speed * k)), cia.HOMING_SPEED_SWITCH)
        self._write(cia.HOMING_ACCELERATION, max(1, round(s.accel * k)))
        # TPDO1: statusword + actual position, on change and on the event timer (one heartbeat period).
        self._sdo("read PDO configuration", node.tpdo.read)
        self._sdo("read PDO configuration", node.rpdo.read)
        tpdo = node.tpdo[1]
        tpdo.clear()
        tpdo.add_variable(cia.STATUSWORD)
        tpdo.add_variable(cia.POSITION_ACTUAL)
        tpdo.trans_type = cia.PDO_TRANSMISSION_EVENT
        tpdo.event_timer = TPDO_EVENT_TIMER_HEARTBEATS * s.heartbeat_ms
        tpdo.enabled = True
        self._sdo("write TPDO1 mapping", tpdo.save)
        tpdo.add_callback(self._on_tpdo)
        rpdo = node.rpdo[1]
        rpdo.clear()
        rpdo.add_variable(cia.CONTROLWORD)
        rpdo.add_variable(cia.TARGET_POSITION)
        rpdo.trans_type = cia.PDO_TRANSMISSION_EVENT
        rpdo.enabled = True
        self._sdo("write RPDO1 mapping", rpdo.save)
        with self._io_lock:
            self._cw = self._read(cia.CONTROLWORD)
            self._target_inc = self._read(cia.POSITION_ACTUAL)
        with self._cond:
            self._last_heartbeat = self._last_tpdo = time.monotonic()
            seq = self._tpdo_seq
        node.nmt.state = "OPERATIONAL"
        self._watch_stop.clear()
        self._watchdog = threading.Thread(target=self._watch_heartbeat, name=f"hb-watch-{self.name}", daemon=True)
        self._watchdog.start()
        self._wait(lambda: self._tpdo_seq > seq, FIRST_PDO_TIMEOUT_S, "first TPDO1 after NMT start",
                   on_timeout=self._comm, fresh=True)

    def _disconnect(self) -> None:
        self._watch_stop.set()
        if self._watchdog is not None:
            self._watchdog.join(timeout=2.0)
            self._watchdog = None
        net, node = self._network, self._node
        if net is not None and node is not None:
            # Leave the shared network: our node's subscriptions (canopen's remove_network does
            # not drop the TPDO's), then our reference; the last user closes the bus.
            tpdo = node.tpdo[1]
            try:
                net.unsubscribe(tpdo.cob_id, tpdo.on_message)
            except (KeyError, ValueError, TypeError):
                pass                            # never subscribed (connect failed before the mapping)
            if net.nodes.get(node.id) is node:
                del net[node.id]
            try:
                self._bus.release()
            except Exception as exc:  # noqa: BLE001 - shutting down: report, never mask the cause
                logger.warning("%s: disconnect failed: %s", self.device, exc)
        self._network = self._node = None
        with self._cond:
            self._error = None
            self._sw = None
            self._not_operational = 0

    # -- notifier-thread callbacks: store, notify, never raise ------------------------------------
    def _on_tpdo(self, pdo_map: Any) -> None:
        with self._cond:
            data = bytes(pdo_map.data)
            if len(data) != TPDO1_BYTES:
                self._store_locked(self._comm(f"malformed TPDO1: {len(data)} bytes {data.hex()}, expected {TPDO1_BYTES}"))
                return
            sw = int.from_bytes(data[0:2], "little")
            changed = sw != self._sw
            self._sw = sw
            self._actual_inc = int.from_bytes(data[2:6], "little", signed=True)
            self._tpdo_seq += 1
            self._last_tpdo = time.monotonic()
            if changed or self._fresh_waiters:
                self._cond.notify_all()

    def _on_emcy(self, entry: EmcyError) -> None:
        if entry.code & 0xFF00 == 0:        # error reset / no error
            return
        with self._cond:
            self._store_locked(self._fault("drive reported an emergency (EMCY)", code=entry.code,
                                           text=cia.error_text(entry.code)))

    def _on_heartbeat(self, state: int) -> None:
        with self._cond:
            self._last_heartbeat = time.monotonic()
            if self._watchdog is None:          # still connecting: any NMT state is expected
                return
            if state == NMT_BOOTUP:
                self._store_locked(self._comm("drive rebooted (boot-up message): its configuration is lost"))
            elif state != NMT_OPERATIONAL:
                self._not_operational += 1
                # one heartbeat may have been sent just before our NMT start reached the drive
                if self._not_operational >= 2:
                    self._store_locked(self._comm(f"drive left NMT OPERATIONAL (heartbeat state {state})"))
            else:
                self._not_operational = 0

    def _store_locked(self, error: DriverError) -> None:
        if self._error is None:             # the first cause wins; later ones are consequences
            self._error = error
        self._cond.notify_all()

    def _watch_heartbeat(self) -> None:
        """Heartbeat consumer and TPDO1 freshness (its event timer makes it periodic).

        Sleeps on its own event until the next possible deadline rather than on ``self._cond``,
        which every TPDO and heartbeat notifies: one wake-up per deadline, not per frame.
        """
        hb_limit = HEARTBEAT_MISSES * self.settings.heartbeat_ms / 1000.0
        pdo_limit = PDO_MISSES * TPDO_EVENT_TIMER_HEARTBEATS * self.settings.heartbeat_ms / 1000.0
        period = self.settings.heartbeat_ms / 1000.0
        delay = 0.0
        due = time.monotonic()
        rechecking = False
        while not self._watch_stop.wait(delay):
            with self._cond:
                now = time.monotonic()
                hb_silent, pdo_silent = now - self._last_heartbeat, now - self._last_tpdo
                late = now - due > period and not rechecking
                rechecking = False
                if late and (hb_silent > hb_limit or pdo_silent > pdo_limit):
                    # This thread woke a producer period late: the host was starved, and the
                    # receive thread likely too, with the node's frames still queued. Judge the
                    # silence once it has had WATCHER_LATE_RECHECK_S to deliver them (once).
                    delay, rechecking = WATCHER_LATE_RECHECK_S, True
                elif hb_silent > hb_limit:
                    self._store_locked(self._comm(f"heartbeat lost: none for {hb_silent * 1000:.0f} ms "
                                                  f"(producer period {self.settings.heartbeat_ms} ms)"))
                    delay = hb_limit
                elif pdo_silent > pdo_limit and hb_silent > NODE_SILENT_HEARTBEATS * period:
                    # the heartbeats stopped too (the PDO limit can equal the heartbeat one): the
                    # node is gone (off bus, powered down), not only its TPDO
                    self._store_locked(self._comm(f"heartbeat lost: none for {hb_silent * 1000:.0f} ms, nor a "
                                                  f"TPDO1 for {pdo_silent * 1000:.0f} ms "
                                                  f"(producer period {self.settings.heartbeat_ms} ms)"))
                    delay = hb_limit
                elif pdo_silent > pdo_limit:
                    self._store_locked(self._comm(f"TPDO1 timeout: none for {pdo_silent * 1000:.0f} ms "
                                                  f"(event timer {pdo_limit / PDO_MISSES * 1000:.0f} ms)"))
                    delay = hb_limit
                else:
                    delay = min(hb_limit - hb_silent, pdo_limit - pdo_silent) + 1e-3
                due = now + delay

    # -- waiting -----------------------------------------------------------------------------------
    def _raise_pending(self) -> None:
        assert self._network is not None
        try:
            self._network.check()
        except Exception as exc:  # noqa: BLE001 - the notifier thread died: the bus is gone
            raise self._comm(f"CAN receive thread stopped: {exc}") from exc
        with self._cond:
            error = self._error
            fault_bit = self._sw is not None and self._sw & cia.SW_FAULT
        if error is not None:
            raise error
        if fault_bit:
            code = self._read(cia.ERROR_CODE)
            raise self._fault("drive in fault state", code=code, text=cia.error_text(code))

    def _wait(self, predicate: Callable[[], bool], timeout: float, what: str,
              on_timeout: Callable[[str], DriverError] | None = None, probe: bool = False,
              fresh: bool = False) -> None:
        """Block on TPDO/EMCY/heartbeat notifications until ``predicate`` (called locked) holds.

        ``probe``: also read the statusword over SDO every SDO_PROBE_S, so a drive whose SDO
        server answers late (while its PDOs still flow) is noticed during a long wait too.
        ``fresh``: the predicate counts TPDOs (``self._tpdo_seq``), so every TPDO must wake it;
        otherwise only a changed statusword (or an error) does (the periodic position-only
        TPDOs of a move would wake every waiter 20 times a second for nothing).
        """
        deadline = time.monotonic() + timeout
        next_probe = time.monotonic() + SDO_PROBE_S if probe else math.inf
        if fresh:
            with self._cond:
                self._fresh_waiters += 1
        try:
            self._wait_loop(predicate, deadline, timeout, what, on_timeout, next_probe)
        finally:
            if fresh:
                with self._cond:
                    self._fresh_waiters -= 1

    def _wait_loop(self, predicate: Callable[[], bool], deadline: float, timeout: float, what: str,
                   on_timeout: Callable[[str], DriverError] | None, next_probe: float) -> None:
        while True:
            self._raise_pending()
            if time.monotonic() >= next_probe:
                self._read(cia.STATUSWORD)
                next_probe = time.monotonic() + SDO_PROBE_S
            with self._cond:
                if self._error is None and not (self._sw is not None and self._sw & cia.SW_FAULT):
                    if predicate():
                        return
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        make = on_timeout or self._comm
                        raise make(f"timed out after {timeout:g} s waiting for {what}")
                    self._cond.wait(min(remaining, max(0.0, next_probe - time.monotonic())))

    def _state_locked(self) -> cia.DriveState | None:
        return None if self._sw is None else cia.decode_state(self._sw)

    def _send_rpdo(self) -> None:
        """Send ``self._cw`` and ``self._target_inc`` in RPDO1 (callers hold ``self._io_lock``)."""
        assert self._node is not None
        rpdo = self._node.rpdo[1]
        try:
            with self._io_lock:
                rpdo[cia.CONTROLWORD].raw = self._cw
                rpdo[cia.TARGET_POSITION].raw = self._target_inc
                rpdo.transmit()
        except can.CanError as exc:
            raise self._comm(f"cannot send RPDO1: {exc}") from exc

    def _send_cw(self, cw: int) -> None:
        with self._io_lock:
            self._cw = cw
            self._send_rpdo()

    def _command(self, cw: int, state: cia.DriveState) -> None:
        self._send_cw(cw)
        self._wait(lambda: self._state_locked() is state, STATE_TIMEOUT_S, f"state '{state.value}'")

    def _write_cw_read_sw(self, cw: int) -> tuple[int, int]:
        """Write controlword ``cw`` over SDO, read the statusword back: (statusword, TPDO count).

        Ordering, not luck: the drive answers the SDO read after it processed the write, and
        the notifier delivers frames in order, so the read shows the new state and every TPDO
        counted after the read is newer than the command (a TPDO counted before may be stale).
        """
        with self._io_lock:
            self._cw = cw
            self._write(cia.CONTROLWORD, cw)
            sw = self._read(cia.STATUSWORD)
            with self._cond:
                return sw, self._tpdo_seq

    def _wait_sw_bits(self, sw: int, seq: int, bits: int, timeout: float, what: str,
                      on_timeout: Callable[[str], DriverError] | None = None, probe: bool = False) -> None:
        """Wait until a statusword newer than (``sw``, TPDO ``seq``) has all ``bits``."""
        if sw & bits == bits and not sw & cia.SW_FAULT:
            return
        self._wait(lambda: self._tpdo_seq > seq and self._sw is not None and self._sw & bits == bits,
                   timeout, what, on_timeout=on_timeout, probe=probe, fresh=True)

    def _wait_standstill(self, timeout: float, what: str) -> None:
        """Block until the drive is not in Operation enabled or reports 'target reached'.

        CiA 402 accepts a mode change in Operation enabled only at standstill (the emulator
        refuses it otherwise with SDO abort 0x08000022): after a halt or at the end of a move
        the drive may still be decelerating or settling.
        """
        with self._io_lock:
            sw = self._read(cia.STATUSWORD)
            with self._cond:
                seq = self._tpdo_seq
        enabled = cia.DriveState.OPERATION_ENABLED
        if cia.decode_state(sw) is not enabled or sw & cia.SW_TARGET_REACHED:
            return
        self._wait(lambda: self._tpdo_seq > seq and self._sw is not None
                   and (cia.decode_state(self._sw) is not enabled or bool(self._sw & cia.SW_TARGET_REACHED)),
                   timeout, what, on_timeout=self._timeout, probe=True, fresh=True)

    def _set_mode(self, mode: cia.OpMode) -> None:
        with self._io_lock:
            shown = self._read(cia.MODES_OF_OPERATION_DISPLAY)
        if shown == mode:
            return
        self._wait_standstill(MODE_SWITCH_WAIT_S, f"standstill (target reached) before switching to mode "
                                                  f"{mode.name.lower()}")
        with self._io_lock:
            self._write(cia.MODES_OF_OPERATION, int(mode))
            shown = self._read(cia.MODES_OF_OPERATION_DISPLAY)   # canopen's p402 setter would only log
        if shown != mode:
            raise self._fault(f"drive refused mode {mode.name.lower()} ({int(mode)}): 0x6061 shows {shown}")

    # -- Axis ----------------------------------------------------------------------------------------
    def enable(self) -> None:
        """Connect if needed, reset a fault, profile position mode, Operation enabled.

        After a communication error (lost heartbeat, reboot, NMT state lost) the connection is
        rebuilt: the drive may have lost its configuration, so it is configured again. A drive
        still moving or settling (after a halt) is waited for before the mode is changed.
        """
        with self._cond:
            lost = isinstance(self._error, CommunicationError)
        if lost:
            logger.info("%s: reconnecting after: %s", self.device, self._error)
            self._disconnect()
        self.connect()
        with self._cond:
            self._error = None
        S = cia.DriveState
        with self._cond:
            state = self._state_locked()
        if state in (S.FAULT, S.FAULT_REACTION_ACTIVE):
            with self._io_lock:
                self._send_cw(cia.CW_DISABLE_VOLTAGE)
                self._send_cw(cia.CW_FAULT_RESET)          # rising edge of bit 7
            deadline = time.monotonic() + STATE_TIMEOUT_S
            with self._cond:
                while self._state_locked() is not S.SWITCH_ON_DISABLED and self._error is None:
                    if not self._cond.wait(max(0.0, deadline - time.monotonic())):
                        break
                self._error = None
        self._set_mode(cia.OpMode.PROFILE_POSITION)
        with self._cond:
            state = self._state_locked()
        if state is not S.OPERATION_ENABLED:
            self._command(cia.CW_SHUTDOWN, S.READY_TO_SWITCH_ON)
            self._command(cia.CW_SWITCH_ON_CMD, S.SWITCHED_ON)
            self._command(cia.CW_ENABLE_OPERATION_CMD, S.OPERATION_ENABLED)
        with self._io_lock:
            self._move_seq = None

    def _require_enabled(self) -> None:
        self._raise_pending()
        with self._cond:
            state = self._state_locked()
        if state is not cia.DriveState.OPERATION_ENABLED:
            raise self._fault(f"drive is '{state.value if state else 'unknown'}', not 'operation enabled': call enable()")

    def home(self, timeout: float) -> None:
        """Run the configured homing method; the drive's zero is then its home reference."""
        self._require_enabled()
        self._set_mode(cia.OpMode.HOMING)
        with self._io_lock:
            self._halted = False
            self._move_seq = None
            self._cw = cia.CW_ENABLE_OPERATION_CMD
            self._write(cia.CONTROLWORD, self._cw)
        # bit 4: start homing
        sw, seq = self._write_cw_read_sw(cia.CW_ENABLE_OPERATION_CMD | cia.CW_NEW_SET_POINT)
        try:
            self._wait_sw_bits(sw, seq, cia.SW_HOMING_ATTAINED | cia.SW_TARGET_REACHED, timeout,
                               "homing attained", on_timeout=self._timeout, probe=True)
        except DriverError:
            self._halt_quietly()       # mode stays 6 here; enable() selects profile position again
            raise
        with self._io_lock:
            if self._halted:           # stop() from another thread ended the homing run
                raise self._timeout("homing halted (stop()) before it was attained")
            self._cw = cia.CW_ENABLE_OPERATION_CMD
            self._write(cia.CONTROLWORD, self._cw)
        self._set_mode(cia.OpMode.PROFILE_POSITION)

    def _timeout(self, message: str) -> MotionTimeout:
        return MotionTimeout(message, device=self.device, axis=self.name)

    def _start_move(self, position: float) -> None:
        self._require_enabled()
        self._wait(lambda: self._sw is not None and not self._sw & cia.SW_SET_POINT_ACK,
                   STATE_TIMEOUT_S, "set-point acknowledge to clear")
        base = cia.CW_ENABLE_OPERATION_CMD | cia.CW_CHANGE_IMMEDIATELY      # halt bit cleared
        with self._io_lock:
            self._target_inc = round(position * self._k)
            self._halted = False
            self._move_seq = None
            self._move_target = position
            self._send_cw(base | cia.CW_NEW_SET_POINT)
        try:
            self._wait(lambda: self._sw is not None and bool(self._sw & cia.SW_SET_POINT_ACK),
                       STATE_TIMEOUT_S, "set-point acknowledge (statusword bit 12)")
        finally:
            with self._io_lock:
                with self._cond:
                    self._move_seq = self._tpdo_seq
                if not self._halted:    # a concurrent stop()'s halt must not be overwritten
                    self._send_cw(base)

    def wait_in_position(self, timeout: float) -> None:
        with self._io_lock:
            seq, target = self._move_seq, self._move_target
        if seq is None:
            self._raise_pending()
            return
        try:
            self._wait(lambda: self._tpdo_seq >= seq and self._sw is not None
                       and bool(self._sw & cia.SW_TARGET_REACHED) and not self._sw & cia.SW_SET_POINT_ACK,
                       timeout, f"target {target:.6g} (target reached, statusword bit 10)",
                       on_timeout=self._timeout, probe=True)
        except DriverError:
            self._halt_quietly()
            raise
        with self._io_lock:
            halted = self._halted
        with self._cond:
            at_inc = self._actual_inc
        # bit 10 under halt means standstill, not arrival (unless the halt came after arrival)
        if halted and abs(at_inc - round(target * self._k)) > ARRIVAL_TOLERANCE_INC:
            raise self._timeout(f"move to {target:.6g} halted at {at_inc / self._k:.6g} before reaching it")

    def _halt_quietly(self) -> None:
        """Best-effort halt after an error (one RPDO, no SDO): the error being raised matters more."""
        if self._node is None:
            return
        try:
            with self._io_lock:
                self._halted = True
                self._send_cw(cia.CW_ENABLE_OPERATION_CMD | cia.CW_HALT)
        except CommunicationError as exc:
            logger.warning("%s: halt after error not sent: %s", self.device, exc)

    def stop(self) -> None:
        """Halt (controlword bit 8: the drive ramps down at its profile deceleration) and wait
        until it reports standstill.

        Safe from another thread while one waits on this axis (that wait then raises
        MotionTimeout). The halt bit stays set until the next move or homing run. A drive that
        is not in 'operation enabled' (fault, disabled) is not moving: nothing to do.
        """
        if self._node is None:
            raise self._comm("not connected: call enable()")
        with self._cond:
            state = self._state_locked()
        if state is not cia.DriveState.OPERATION_ENABLED:
            return
        with self._io_lock:
            self._halted = True
            sw, seq = self._write_cw_read_sw(cia.CW_ENABLE_OPERATION_CMD | cia.CW_HALT)
        self._wait_sw_bits(sw, seq, cia.SW_TARGET_REACHED, self.stopping_seconds() + STANDSTILL_MARGIN_S,
                           "standstill after halt")

    def stopping_seconds(self) -> float:
        return self.settings.speed / self.settings.accel

    def position(self) -> float:
        if self._node is None:
            raise self._comm("not connected: call enable()")
        self._raise_pending()
        return self._read(cia.POSITION_ACTUAL) / self._k

    def status(self) -> AxisStatus:
        if self._node is None:
            raise self._comm("not connected: call enable()")
        with self._io_lock:
            sw = self._read(cia.STATUSWORD)
            pos = self._read(cia.POSITION_ACTUAL) / self._k
            code = self._read(cia.ERROR_CODE) if sw & cia.SW_FAULT else 0
        state = cia.decode_state(sw)
        fault = bool(sw & cia.SW_FAULT)
        text = f"0x{code:04X}: {cia.error_text(code)}" if fault else ""
        enabled = state is cia.DriveState.OPERATION_ENABLED
        return AxisStatus(position=pos, in_position=enabled and bool(sw & cia.SW_TARGET_REACHED),
                          homed=bool(sw & cia.SW_HOMED), enabled=enabled, fault=fault, fault_text=text)

    def _shutdown(self) -> None:
        if self._node is not None:
            try:
                with self._io_lock:
                    self._halted = True
                    self._send_cw(cia.CW_ENABLE_OPERATION_CMD | cia.CW_HALT)
                    self._send_cw(cia.CW_SHUTDOWN)        # to Ready to switch on: power stage off
                    self._node.nmt.state = "PRE-OPERATIONAL"
            except (DriverError, can.CanError) as exc:
                logger.warning("%s: shutdown commands not sent: %s", self.device, exc)
        self._disconnect()
