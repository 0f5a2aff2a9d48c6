"""Trigger board emulator on a pseudo-terminal pair, with fault injection.

The emulator owns the pty master; the driver opens ``port`` (the slave's name) with pyserial
exactly as it would open /dev/ttyACM0. One thread serves the master with ``select`` (no
spinning): it decodes requests, answers them, and calls ``on_trigger(count, board_time_s)``
at each rising edge (the emulated camera exposes a frame at the stage's pose of that instant).

Retries are idempotent, as on the firmware: a request repeating the previous request's SEQ,
CMD and payload is answered with the cached reply and not executed again (a retried TRIGGER
never fires a second pulse).
"""
from __future__ import annotations

import enum
import logging
import os
import random
import select
import threading
import time
import tty
from dataclasses import dataclass
from typing import Callable

from . import framing as fr
from .framing import Command, NakCode

log = logging.getLogger(__name__)

FIRMWARE_BUILD = 412          # reported in VERSION; informative only


class TriggerFault(enum.Enum):
    NONE = "none"
    SILENT = "silent"              # stops answering (and triggering): a hung or unplugged board
    LATE = "late"                  # executes, answers after ``delay_s``
    GARBAGE = "garbage"            # executes, answers line noise instead of the reply
    CORRUPT_ONCE = "corrupt_once"  # the next reply has a bad CRC, then back to NONE
    NAK = "nak"                    # refuses every TRIGGER with ``nak_code``


@dataclass
class _Pending:
    due: float
    data: bytes


class TriggerBoardEmulator:
    """``on_trigger(count, board_time_s)`` is called from the emulator thread; keep it short."""

    def __init__(self, on_trigger: Callable[[int, float], None] | None = None, *,
                 protocol_major: int = fr.PROTOCOL_MAJOR, protocol_minor: int = fr.PROTOCOL_MINOR,
                 seed: int = 0) -> None:
        self._on_trigger = on_trigger
        self._major, self._minor = protocol_major, protocol_minor
        self._rng = random.Random(seed)
        self._boot = time.monotonic()
        self._lock = threading.Lock()
        self._fault = TriggerFault.NONE
        self._delay_s = 0.0
        self._nak_code = int(NakCode.OUTPUT_FAULT)
        self._count = 0
        self._pulse_end = 0.0
        self._last: tuple[int, int, bytes, bytes] | None = None   # seq, cmd, payload, reply
        self._pending: list[_Pending] = []
        self.requests_received = 0
        self.bad_frames_received = 0
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)            # no echo, no line editing: a byte pipe like USB CDC
        self.port = os.ttyname(self._slave)
        self._wake_r, self._wake_w = os.pipe()
        self._stop = False
        self._parser = fr.FrameParser()
        self._thread = threading.Thread(target=self._run, name="trigger-emulator", daemon=True)
        self._thread.start()

    # -- controls -------------------------------------------------------------------------
    def set_fault(self, fault: TriggerFault, *, delay_s: float = 0.5, nak_code: int = NakCode.OUTPUT_FAULT) -> None:
        with self._lock:
            self._fault, self._delay_s, self._nak_code = fault, float(delay_s), int(nak_code)

    @property
    def trigger_count(self) -> int:
        with self._lock:
            return self._count

    def board_time_s(self) -> float:
        return time.monotonic() - self._boot

    def close(self) -> None:
        if self._stop:
            return
        self._stop = True
        os.write(self._wake_w, b"x")
        self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> "TriggerBoardEmulator":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- board ----------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop:
            now = time.monotonic()
            timeout = None
            if self._pending:
                timeout = max(0.0, min(p.due for p in self._pending) - now)
            ready, _, _ = select.select([self._master, self._wake_r], [], [], timeout)
            if self._stop:
                break
            if self._master in ready:
                try:
                    data = os.read(self._master, 4096)
                except OSError:          # slave side closed: nothing to serve until reopened
                    data = b""
                    time.sleep(0.05)     # bounded back-off; EIO repeats while no process holds the slave
                before = self._parser.bad_frames
                for pkt in self._parser.feed(data):
                    self._handle(pkt)
                if self._parser.bad_frames > before:
                    self.bad_frames_received += self._parser.bad_frames - before
                    self._queue(fr.encode(0, Command.NAK, fr.NAK_PAYLOAD.pack(NakCode.CRC_ERROR, 0)), 0.0)
            now = time.monotonic()
            due = [p for p in self._pending if p.due <= now]
            self._pending = [p for p in self._pending if p.due > now]
            for p in due:
                os.write(self._master, p.data)

    def _queue(self, data: bytes, delay: float) -> None:
        self._pending.append(_Pending(time.monotonic() + delay, data))

    def _handle(self, pkt: fr.Packet) -> None:
        self.requests_received += 1
        with self._lock:
            fault, delay, nak_code = self._fault, self._delay_s, self._nak_code
            callback = self._on_trigger
        if fault is TriggerFault.SILENT:
            return
        if self._last is not None and self._last[:3] == (pkt.seq, pkt.cmd, pkt.payload):
            reply = self._last[3]                          # idempotent retry
        else:
            reply = self._execute(pkt, fault, nak_code, callback)
            self._last = (pkt.seq, pkt.cmd, pkt.payload, reply)
        wire_delay = delay if fault is TriggerFault.LATE else 0.0
        if fault is TriggerFault.GARBAGE:
            noise = bytes(self._rng.randrange(256) for _ in range(len(reply)))
            self._queue(noise + reply[:-1] + bytes([reply[-1] ^ 0xFF]), 0.0)
            return
        if fault is TriggerFault.CORRUPT_ONCE:
            with self._lock:
                self._fault = TriggerFault.NONE
            self._queue(reply[:-1] + bytes([reply[-1] ^ 0xFF]), 0.0)
            return
        self._queue(reply, wire_delay)

    def _nak(self, seq: int, code: int, cmd: int) -> bytes:
        return fr.encode(seq, Command.NAK, fr.NAK_PAYLOAD.pack(code, cmd))

    def _execute(self, pkt: fr.Packet, fault: TriggerFault, nak_code: int,
                 callback: Callable[[int, float], None] | None) -> bytes:
        now = time.monotonic()
        board_us = int((now - self._boot) * 1e6)
        if pkt.cmd == Command.PING:
            if pkt.payload:
                return self._nak(pkt.seq, NakCode.BAD_LENGTH, pkt.cmd)
            return fr.encode(pkt.seq, Command.VERSION,
                             fr.VERSION_PAYLOAD.pack(self._major, self._minor, FIRMWARE_BUILD))
        if pkt.cmd == Command.STATUS:
            if pkt.payload:
                return self._nak(pkt.seq, NakCode.BAD_LENGTH, pkt.cmd)
            flags = fr.STATUS_OUTPUT_ACTIVE if now < self._pulse_end else 0
            if fault is TriggerFault.NAK and nak_code == NakCode.OUTPUT_FAULT:
                flags |= fr.STATUS_OUTPUT_FAULT
            with self._lock:
                count = self._count
            return fr.encode(pkt.seq, Command.STATUS_REPLY, fr.STATUS_PAYLOAD.pack(flags, count, board_us))
        if pkt.cmd == Command.TRIGGER:
            if len(pkt.payload) != fr.TRIGGER_REQ_PAYLOAD.size:
                return self._nak(pkt.seq, NakCode.BAD_LENGTH, pkt.cmd)
            (pulse_us,) = fr.TRIGGER_REQ_PAYLOAD.unpack(pkt.payload)
            if not fr.PULSE_MIN_US <= pulse_us <= fr.PULSE_MAX_US:
                return self._nak(pkt.seq, NakCode.PULSE_OUT_OF_RANGE, pkt.cmd)
            if fault is TriggerFault.NAK:
                return self._nak(pkt.seq, nak_code, pkt.cmd)
            if now < self._pulse_end:
                return self._nak(pkt.seq, NakCode.BUSY, pkt.cmd)
            self._pulse_end = now + pulse_us * 1e-6
            with self._lock:
                self._count += 1
                count = self._count
            if callback is not None:
                try:
                    callback(count, board_us * 1e-6)
                except Exception:           # a broken camera model must not kill the board
                    log.exception("trigger callback failed")
            return fr.encode(pkt.seq, Command.TRIGGERED, fr.TRIGGERED_PAYLOAD.pack(count, board_us))
        return self._nak(pkt.seq, NakCode.UNKNOWN_COMMAND, pkt.cmd)
