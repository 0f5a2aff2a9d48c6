"""The rotary-stage controller's Modbus register map, declared once (same over TCP and RTU).

All registers are holding registers (FC 3 read, FC 6 / FC 16 write), one block from address 0.
32-bit values are two registers, **high word first** (big-endian word order, "ABCD"); each
register is big-endian on the wire as Modbus requires. Positions are in **0.001 degree**
(millidegrees), speeds in 0.001 degree/s, accelerations in 0.001 degree/s^2. REGISTERS.md
documents the map; the emulator and drivers/axes/modbus.py import it from here.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Final


@dataclass(frozen=True)
class Register:
    address: int
    words: int          # 1 (u16) or 2 (int32 / u32, high word first)
    signed: bool
    writable: bool
    name: str


PROTOCOL_VERSION: Final = Register(0, 1, False, False, "protocol version (major << 8 | minor)")
FIRMWARE_VERSION: Final = Register(1, 1, False, False, "firmware version (major << 8 | minor)")
STATUS: Final = Register(2, 1, False, False, "status bits")
FAULT_CODE: Final = Register(3, 1, False, False, "fault code")
ACTUAL_POSITION: Final = Register(4, 2, True, False, "actual position, mdeg")
TARGET_POSITION: Final = Register(6, 2, True, True, "target position, mdeg")
SPEED: Final = Register(8, 2, False, True, "profile speed, mdeg/s")
ACCELERATION: Final = Register(10, 2, False, True, "profile acceleration, mdeg/s^2")
COMMAND: Final = Register(12, 1, False, True, "command")
LIMIT_MIN: Final = Register(13, 2, True, True, "software limit min, mdeg")
LIMIT_MAX: Final = Register(15, 2, True, True, "software limit max, mdeg")
FOLLOWING_WINDOW: Final = Register(17, 1, False, True, "following error window, mdeg")
MOVE_COUNT: Final = Register(18, 1, False, False, "accepted move commands, mod 65536")

REGISTERS: Final = (PROTOCOL_VERSION, FIRMWARE_VERSION, STATUS, FAULT_CODE, ACTUAL_POSITION, TARGET_POSITION,
                    SPEED, ACCELERATION, COMMAND, LIMIT_MIN, LIMIT_MAX, FOLLOWING_WINDOW, MOVE_COUNT)
BLOCK_SIZE: Final = 19          # registers 0..18
#: Status through actual position in one read (FC 3, address 2, 4 registers).
STATUS_BLOCK: Final = (STATUS.address, 4)

UNITS_PER_DEGREE: Final = 1000  # the wire unit is 0.001 degree

PROTOCOL_MAJOR: Final = 2
PROTOCOL_MINOR: Final = 1
FIRMWARE_MAJOR: Final = 1
FIRMWARE_MINOR: Final = 4


def encode_version(major: int, minor: int) -> int:
    return (major & 0xFF) << 8 | (minor & 0xFF)


def decode_version(word: int) -> tuple[int, int]:
    return word >> 8, word & 0xFF


# -- status bits (register 2) -----------------------------------------------------------------
ST_ENABLED: Final = 1 << 0
ST_MOVING: Final = 1 << 1
ST_IN_POSITION: Final = 1 << 2
ST_HOMED: Final = 1 << 3
ST_FAULT: Final = 1 << 4


class Command(enum.IntEnum):
    """Values written to COMMAND; the write's reply comes after the command took effect."""

    NONE = 0
    ENABLE = 1
    DISABLE = 2
    MOVE_ABSOLUTE = 3      # to TARGET_POSITION at SPEED / ACCELERATION
    HOME = 4               # index search (or current position, see REGISTERS.md)
    STOP = 5
    CLEAR_FAULT = 6


# -- fault codes (register 3): physical faults, latched until CLEAR_FAULT -----------------------
# Refused requests are not faults: they get a Modbus exception response (REGISTERS.md).
FAULT_NONE: Final = 0
FAULT_OVERTEMPERATURE: Final = 1
FAULT_FOLLOWING_ERROR: Final = 2
FAULT_HOMING: Final = 3
FAULT_MOTOR_SUPPLY: Final = 4

FAULT_TEXTS: Final = {
    FAULT_NONE: "no fault",
    FAULT_OVERTEMPERATURE: "motor over-temperature",
    FAULT_FOLLOWING_ERROR: "following error (stage stalled or blocked)",
    FAULT_HOMING: "homing failed (index mark not reached)",
    FAULT_MOTOR_SUPPLY: "motor supply under-voltage",
}


def fault_text(code: int) -> str:
    return FAULT_TEXTS.get(code, f"unknown fault {code}")


# -- 32-bit packing (high word first) ---------------------------------------------------------
def to_words(value: int, signed: bool) -> list[int]:
    lo, hi = (-(1 << 31), (1 << 31) - 1) if signed else (0, (1 << 32) - 1)
    if not lo <= value <= hi:
        raise ValueError(f"{value} does not fit a {'signed' if signed else 'unsigned'} 32-bit register pair")
    raw = value & 0xFFFFFFFF
    return [raw >> 16, raw & 0xFFFF]


def from_words(words: list[int], signed: bool) -> int:
    raw = (words[0] << 16) | words[1]
    if signed and raw & 0x80000000:
        raw -= 1 << 32
    return raw
