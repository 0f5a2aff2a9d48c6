"""Camera trigger board driver over pyserial (protocol: firmware_protocols/trigger/PROTOCOL.md).

One request is in flight at a time. Replies are matched by sequence number: a reply with
another SEQ (a late answer to an earlier, timed-out request) is counted and dropped. A reply
that does not decode (bad CRC, bad length, line noise) or a board NAK CRC_ERROR is retried once
with the same SEQ; the firmware answers a repeated SEQ from its cache, so a retried TRIGGER
never fires twice. No reply before the deadline is a CommunicationError; a NAK is a
DeviceFault carrying the board's code and text.
"""
from __future__ import annotations

import logging
import select
import threading
import time
from dataclasses import dataclass

import serial

from acr.firmware_protocols.trigger import framing as fr
from acr.firmware_protocols.trigger.framing import Command, NakCode

from .errors import CommunicationError, DeviceFault, DriverConfigError, FirmwareVersionError

log = logging.getLogger(__name__)

DEFAULT_REPLY_TIMEOUT_S = 0.2     # the board answers in < 2 ms at 115200 baud; 100x margin
INTER_BYTE_GAP_S = 0.02           # a 38-byte frame takes 3.3 ms at 115200 baud: a longer gap inside
                                  # a candidate frame means its SOF was noise (resync)
DEFAULT_PULSE_US = 1000


@dataclass(frozen=True)
class BoardVersion:
    protocol_major: int
    protocol_minor: int
    firmware_build: int


@dataclass(frozen=True)
class TriggerResult:
    count: int               # board's trigger counter (1 = first pulse since power-up)
    board_time_s: float      # board clock at the rising edge
    host_time_s: float       # time.monotonic() when the reply arrived


@dataclass(frozen=True)
class BoardStatus:
    output_active: bool
    output_fault: bool
    trigger_count: int
    uptime_s: float


@dataclass
class LinkStats:
    """Counters of what went wrong on the link (read them in tests and diagnostics)."""

    crc_errors: int = 0
    length_errors: int = 0
    discarded_bytes: int = 0
    stale_replies: int = 0        # valid frames with an unexpected SEQ or command
    retries: int = 0
    timeouts: int = 0
    requests: int = 0


class _BadReply(Exception):
    """Internal: a transmission error worth one retry."""


class TriggerBoard:
    """Connects on construction: opens ``port``, pings, checks the protocol major version."""

    def __init__(self, port: str, *, baudrate: int = 115200,
                 reply_timeout_s: float = DEFAULT_REPLY_TIMEOUT_S, device: str = "") -> None:
        if not port:
            raise DriverConfigError("trigger port is empty", device=device or "trigger board")
        if not 0.001 <= reply_timeout_s <= 10.0:
            raise DriverConfigError(f"reply_timeout_s={reply_timeout_s} outside [0.001, 10]",
                                    device=device or f"trigger board {port}")
        self.device = device or f"trigger board {port}"
        self.port = port
        self._timeout = float(reply_timeout_s)
        self._lock = threading.Lock()
        self._parser = fr.FrameParser()
        self._seq = 0
        self.stats = LinkStats()
        self._closed = False
        try:
            self._serial = serial.Serial(port, baudrate=baudrate, timeout=0, write_timeout=self._timeout)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise CommunicationError(f"cannot open serial port: {exc}", device=self.device) from None
        try:
            self._serial.reset_input_buffer()
            self.version = self.ping()
            if self.version.protocol_major != fr.PROTOCOL_MAJOR:
                raise FirmwareVersionError(
                    f"board speaks protocol {self.version.protocol_major}.{self.version.protocol_minor}, "
                    f"driver needs {fr.PROTOCOL_MAJOR}.x", device=self.device)
        except BaseException:
            self._serial.close()
            raise

    # -- commands -------------------------------------------------------------------------
    def ping(self) -> BoardVersion:
        payload = self._transact(Command.PING, b"", Command.VERSION, fr.VERSION_PAYLOAD.size)
        return BoardVersion(*fr.VERSION_PAYLOAD.unpack(payload))

    def trigger(self, pulse_us: int = DEFAULT_PULSE_US) -> TriggerResult:
        """Fire one pulse of ``pulse_us`` microseconds; returns the board's edge timestamp."""
        if not isinstance(pulse_us, int) or not fr.PULSE_MIN_US <= pulse_us <= fr.PULSE_MAX_US:
            raise DriverConfigError(f"pulse_us={pulse_us!r} outside {fr.PULSE_MIN_US}..{fr.PULSE_MAX_US}",
                                    device=self.device)
        payload = self._transact(Command.TRIGGER, fr.TRIGGER_REQ_PAYLOAD.pack(pulse_us),
                                 Command.TRIGGERED, fr.TRIGGERED_PAYLOAD.size)
        count, board_us = fr.TRIGGERED_PAYLOAD.unpack(payload)
        return TriggerResult(count, board_us * 1e-6, time.monotonic())

    def status(self) -> BoardStatus:
        payload = self._transact(Command.STATUS, b"", Command.STATUS_REPLY, fr.STATUS_PAYLOAD.size)
        flags, count, uptime_us = fr.STATUS_PAYLOAD.unpack(payload)
        return BoardStatus(bool(flags & fr.STATUS_OUTPUT_ACTIVE), bool(flags & fr.STATUS_OUTPUT_FAULT),
                           count, uptime_us * 1e-6)

    # -- link -----------------------------------------------------------------------------
    def _transact(self, cmd: Command, payload: bytes, reply_cmd: Command, reply_size: int) -> bytes:
        with self._lock:
            if self._closed:
                raise CommunicationError("driver is shut down", device=self.device)
            self._seq = (self._seq + 1) & 0xFF
            seq = self._seq
            request = fr.encode(seq, cmd, payload)
            self.stats.requests += 1
            for attempt in range(2):
                try:
                    return self._exchange(request, seq, cmd, reply_cmd, reply_size)
                except _BadReply as exc:
                    if attempt == 0:
                        self.stats.retries += 1
                        log.warning("%s: %s; retrying %s seq %d", self.device, exc, cmd.name, seq)
                        continue
                    raise CommunicationError(f"{exc} (after one retry of {cmd.name} seq {seq})",
                                             device=self.device) from None
            raise AssertionError("unreachable")

    def _exchange(self, request: bytes, seq: int, cmd: Command, reply_cmd: Command, reply_size: int) -> bytes:
        try:
            self._serial.write(request)
        except (serial.SerialException, OSError) as exc:
            raise CommunicationError(f"write failed: {exc}", device=self.device) from None
        deadline = time.monotonic() + self._timeout
        bad_before = self._parser.bad_frames
        noise_before = self._parser.discarded_bytes
        fd = self._serial.fileno()
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self._absorb_parser_counts()
                if self._parser.bad_frames > bad_before or self._parser.discarded_bytes > noise_before:
                    raise _BadReply("undecodable reply")
                self.stats.timeouts += 1
                raise CommunicationError(f"no reply to {cmd.name} seq {seq} within {self._timeout:.3g} s",
                                         device=self.device)
            wait = min(remaining, INTER_BYTE_GAP_S) if self._parser.pending else remaining
            ready, _, _ = select.select([fd], [], [], wait)
            if ready:
                try:
                    data = self._serial.read(self._serial.in_waiting or 1)
                except (serial.SerialException, OSError) as exc:
                    raise CommunicationError(f"read failed: {exc}", device=self.device) from None
                packets = self._parser.feed(data)
            elif self._parser.pending:
                packets = self._parser.resync()
            else:
                continue
            for pkt in packets:
                if pkt.cmd == Command.NAK and len(pkt.payload) == fr.NAK_PAYLOAD.size:
                    code, _ = fr.NAK_PAYLOAD.unpack(pkt.payload)
                    if code == NakCode.CRC_ERROR:          # our request was corrupted on the way
                        self._absorb_parser_counts()
                        raise _BadReply("board NAK CRC_ERROR")
                    if pkt.seq == seq:
                        self._absorb_parser_counts()
                        raise DeviceFault(f"{cmd.name} refused", code=code, text=fr.nak_text(code),
                                          device=self.device)
                if pkt.seq != seq or pkt.cmd != reply_cmd:
                    self.stats.stale_replies += 1
                    continue
                self._absorb_parser_counts()
                if len(pkt.payload) != reply_size:
                    raise _BadReply(f"{reply_cmd.name} payload of {len(pkt.payload)} bytes, expected {reply_size}")
                return pkt.payload
            if self._parser.bad_frames > bad_before:
                # A complete candidate frame failed its CRC: the reply was hit; retry now
                # rather than wait out the deadline.
                self._absorb_parser_counts()
                raise _BadReply("reply failed its CRC")

    def _absorb_parser_counts(self) -> None:
        self.stats.crc_errors = self._parser.crc_errors
        self.stats.length_errors = self._parser.length_errors
        self.stats.discarded_bytes = self._parser.discarded_bytes

    # -- lifecycle ------------------------------------------------------------------------
    def shutdown(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._serial.close()
            except (serial.SerialException, OSError) as exc:
                log.warning("%s: close failed: %s", self.device, exc)

    def __enter__(self) -> "TriggerBoard":
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()
