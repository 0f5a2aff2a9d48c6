"""Trigger board wire format, declared once (PROTOCOL.md is the prose of this module).

Frame: ``SOF LEN SEQ CMD PAYLOAD[LEN] CRC_HI CRC_LO``. The CRC is CRC-16/CCITT-FALSE
(poly 0x1021, init 0xFFFF, no reflection, xorout 0; check("123456789") = 0x29B1) over
LEN..PAYLOAD, sent big-endian. Multi-byte payload fields are little-endian (the board's MCU).
Framing is by length, not byte stuffing: the parser resynchronises on garbage by dropping one
byte and searching the next SOF whenever a candidate frame fails its length or CRC check.
"""
from __future__ import annotations

import enum
import struct
from dataclasses import dataclass
from typing import Final

SOF: Final = 0xA5
MAX_PAYLOAD: Final = 32
HEADER: Final = struct.Struct("<BBBB")          # SOF, LEN, SEQ, CMD
CRC: Final = struct.Struct(">H")                # CRC-16/CCITT-FALSE, big-endian on the wire
OVERHEAD: Final = HEADER.size + CRC.size

PROTOCOL_MAJOR: Final = 1                       # a different major is refused at connect
PROTOCOL_MINOR: Final = 2
REPLY_BIT: Final = 0x80                         # reply command = request command | REPLY_BIT


class Command(enum.IntEnum):
    PING = 0x01        # -> VERSION
    TRIGGER = 0x02     # TRIGGER_REQ -> TRIGGERED
    STATUS = 0x03      # -> STATUS_REPLY
    VERSION = PING | REPLY_BIT
    TRIGGERED = TRIGGER | REPLY_BIT
    STATUS_REPLY = STATUS | REPLY_BIT
    NAK = 0xFF


# Payload layouts.
VERSION_PAYLOAD: Final = struct.Struct("<BBH")     # protocol major, protocol minor, firmware build
TRIGGER_REQ_PAYLOAD: Final = struct.Struct("<I")   # pulse width, microseconds
TRIGGERED_PAYLOAD: Final = struct.Struct("<IQ")    # trigger count (1 = first), board time of the rising edge, us
STATUS_PAYLOAD: Final = struct.Struct("<BIQ")      # flags, trigger count, board uptime, us
NAK_PAYLOAD: Final = struct.Struct("<BB")          # NAK code, the rejected command

STATUS_OUTPUT_ACTIVE: Final = 0x01                 # a pulse is being output now
STATUS_OUTPUT_FAULT: Final = 0x02                  # the output stage reported a fault

PULSE_MIN_US: Final = 1
PULSE_MAX_US: Final = 1_000_000


class NakCode(enum.IntEnum):
    CRC_ERROR = 0x01
    UNKNOWN_COMMAND = 0x02
    BAD_LENGTH = 0x03
    PULSE_OUT_OF_RANGE = 0x04
    BUSY = 0x05
    OUTPUT_FAULT = 0x06


NAK_TEXT: Final[dict[int, str]] = {
    NakCode.CRC_ERROR: "board received a frame with a bad CRC",
    NakCode.UNKNOWN_COMMAND: "unknown command",
    NakCode.BAD_LENGTH: "payload length wrong for the command",
    NakCode.PULSE_OUT_OF_RANGE: f"pulse width outside {PULSE_MIN_US}..{PULSE_MAX_US} us",
    NakCode.BUSY: "previous pulse still active",
    NakCode.OUTPUT_FAULT: "trigger output stage fault (line shorted or open)",
}


def nak_text(code: int) -> str:
    return NAK_TEXT.get(code, "undocumented NAK code")


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE: Final = _crc_table()


def crc16_ccitt_false(data: bytes | bytearray | memoryview) -> int:
    crc = 0xFFFF
    for b in bytes(data):
        crc = ((crc << 8) & 0xFFFF) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]
    return crc


@dataclass(frozen=True)
class Packet:
    seq: int
    cmd: int
    payload: bytes


def encode(seq: int, cmd: int, payload: bytes = b"") -> bytes:
    """One frame on the wire. ValueError for out-of-range fields (a programming error)."""
    if not 0 <= seq <= 0xFF or not 0 <= cmd <= 0xFF:
        raise ValueError(f"seq and cmd must be bytes, got seq={seq} cmd={cmd}")
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds MAX_PAYLOAD={MAX_PAYLOAD}")
    body = HEADER.pack(SOF, len(payload), seq, cmd) + payload
    return body + CRC.pack(crc16_ccitt_false(body[1:]))


class FrameParser:
    """Incremental decoder: ``feed`` bytes, get the complete valid packets.

    Counts what it throws away: ``crc_errors`` (a complete candidate frame with a bad CRC),
    ``length_errors`` (LEN > MAX_PAYLOAD) and ``discarded_bytes`` (bytes skipped while
    searching a SOF). ``resync`` abandons a partial candidate (called by the reader after an
    inter-byte gap, so a spurious SOF cannot swallow the frames behind it forever).
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.crc_errors = 0
        self.length_errors = 0
        self.discarded_bytes = 0

    @property
    def bad_frames(self) -> int:
        return self.crc_errors + self.length_errors

    @property
    def pending(self) -> int:
        """Bytes held as the start of an incomplete candidate frame."""
        return len(self._buf)

    def resync(self) -> list[Packet]:
        if self._buf:
            self.discarded_bytes += 1
            del self._buf[:1]
        return self.feed(b"")

    def feed(self, data: bytes) -> list[Packet]:
        self._buf += data
        out: list[Packet] = []
        buf = self._buf
        while buf:
            i = buf.find(SOF)
            if i < 0:
                self.discarded_bytes += len(buf)
                buf.clear()
                break
            if i:
                self.discarded_bytes += i
                del buf[:i]
            if len(buf) < HEADER.size:
                break
            _, length, seq, cmd = HEADER.unpack_from(buf)
            if length > MAX_PAYLOAD:
                self.length_errors += 1
                self.discarded_bytes += 1
                del buf[:1]
                continue
            total = OVERHEAD + length
            if len(buf) < total:
                break
            (crc_rx,) = CRC.unpack_from(buf, total - CRC.size)
            if crc16_ccitt_false(buf[1:total - CRC.size]) != crc_rx:
                self.crc_errors += 1
                self.discarded_bytes += 1
                del buf[:1]
                continue
            out.append(Packet(seq, cmd, bytes(buf[HEADER.size:total - CRC.size])))
            del buf[:total]
        return out
