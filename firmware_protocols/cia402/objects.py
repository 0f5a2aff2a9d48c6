"""The stage drive's CiA 402 object dictionary, declared once (indices, bits, codes).

The EDS beside this file (``stage_drive.eds``) carries the data types and defaults;
``PROTOCOL.md`` documents both. Driver and emulator import everything wire-level from here.
Positions on the wire are drive increments (int32); the increments per mm (or per degree) are a
config value at the edge, never a constant here.
"""
from __future__ import annotations

import enum
from pathlib import Path
from typing import Final

EDS_PATH: Final = Path(__file__).with_name("stage_drive.eds")

# -- identity and protocol version (0x1018) --------------------------------------------------
VENDOR_ID: Final = 0x000A1C52
PRODUCT_CODE: Final = 0x00000402
# 0x1018:03 revision number = protocol major << 16 | protocol minor. A driver accepts its own
# major and any minor >= the one it needs (minor bumps only add objects).
PROTOCOL_MAJOR: Final = 1
PROTOCOL_MINOR: Final = 2


def encode_revision(major: int, minor: int) -> int:
    return (major << 16) | minor


def decode_revision(revision: int) -> tuple[int, int]:
    return revision >> 16, revision & 0xFFFF


# -- communication objects ------------------------------------------------------------------
DEVICE_TYPE: Final = 0x1000
ERROR_REGISTER: Final = 0x1001
HEARTBEAT_PRODUCER: Final = 0x1017      # ms, u16
IDENTITY: Final = 0x1018
IDENTITY_VENDOR: Final = 1
IDENTITY_PRODUCT: Final = 2
IDENTITY_REVISION: Final = 3
IDENTITY_SERIAL: Final = 4
RPDO1_COMM: Final = 0x1400
RPDO1_MAP: Final = 0x1600
TPDO1_COMM: Final = 0x1800
TPDO1_MAP: Final = 0x1A00
TPDO_EVENT_TIMER_SUB: Final = 5

# -- CiA 402 device profile objects -----------------------------------------------------------
ERROR_CODE: Final = 0x603F
CONTROLWORD: Final = 0x6040
STATUSWORD: Final = 0x6041
MODES_OF_OPERATION: Final = 0x6060
MODES_OF_OPERATION_DISPLAY: Final = 0x6061
POSITION_ACTUAL: Final = 0x6064
FOLLOWING_ERROR_WINDOW: Final = 0x6065   # increments, u32
TARGET_POSITION: Final = 0x607A
HOME_OFFSET: Final = 0x607C
SOFTWARE_POSITION_LIMIT: Final = 0x607D  # sub 1 min, sub 2 max (increments, i32)
SW_LIMIT_MIN: Final = 1
SW_LIMIT_MAX: Final = 2
PROFILE_VELOCITY: Final = 0x6081         # increments/s, u32
PROFILE_ACCELERATION: Final = 0x6083     # increments/s^2, u32
PROFILE_DECELERATION: Final = 0x6084     # increments/s^2, u32
HOMING_METHOD: Final = 0x6098
HOMING_SPEEDS: Final = 0x6099            # sub 1 search for switch, sub 2 search for zero
HOMING_SPEED_SWITCH: Final = 1
HOMING_SPEED_ZERO: Final = 2
HOMING_ACCELERATION: Final = 0x609A

# PDO mapping entries: index << 16 | subindex << 8 | bit length
RPDO1_MAPPING: Final = ((CONTROLWORD << 16) | 0x10, (TARGET_POSITION << 16) | 0x20)
TPDO1_MAPPING: Final = ((STATUSWORD << 16) | 0x10, (POSITION_ACTUAL << 16) | 0x20)
PDO_TRANSMISSION_EVENT: Final = 255      # event-driven (manufacturer specific), CiA 301
PDO_COB_INVALID: Final = 0x80000000


class OpMode(enum.IntEnum):
    PROFILE_POSITION = 1
    HOMING = 6


class HomingMethod(enum.IntEnum):
    NEGATIVE_LIMIT_SWITCH = 17   # move negative until the limit switch, that edge is home
    CURRENT_POSITION = 37        # CiA 402-2 v4 number; 35 is the older number for the same
    CURRENT_POSITION_LEGACY = 35


SUPPORTED_HOMING_METHODS: Final = frozenset(int(m) for m in HomingMethod)

# -- controlword bits (0x6040) ----------------------------------------------------------------
CW_SWITCH_ON: Final = 1 << 0
CW_ENABLE_VOLTAGE: Final = 1 << 1
CW_QUICK_STOP: Final = 1 << 2          # active low: 0 requests a quick stop
CW_ENABLE_OPERATION: Final = 1 << 3
CW_NEW_SET_POINT: Final = 1 << 4       # pp: rising edge takes 0x607A; homing: start homing
CW_CHANGE_IMMEDIATELY: Final = 1 << 5
CW_RELATIVE: Final = 1 << 6
CW_FAULT_RESET: Final = 1 << 7         # rising edge
CW_HALT: Final = 1 << 8

CW_SHUTDOWN: Final = CW_ENABLE_VOLTAGE | CW_QUICK_STOP                       # 0x06
CW_SWITCH_ON_CMD: Final = CW_SHUTDOWN | CW_SWITCH_ON                         # 0x07
CW_ENABLE_OPERATION_CMD: Final = CW_SWITCH_ON_CMD | CW_ENABLE_OPERATION      # 0x0F
CW_DISABLE_VOLTAGE: Final = 0x00
CW_QUICK_STOP_CMD: Final = CW_ENABLE_VOLTAGE                                 # 0x02

# -- statusword bits (0x6041) -----------------------------------------------------------------
SW_READY_TO_SWITCH_ON: Final = 1 << 0
SW_SWITCHED_ON: Final = 1 << 1
SW_OPERATION_ENABLED: Final = 1 << 2
SW_FAULT: Final = 1 << 3
SW_VOLTAGE_ENABLED: Final = 1 << 4
SW_QUICK_STOP: Final = 1 << 5          # active low
SW_SWITCH_ON_DISABLED: Final = 1 << 6
SW_WARNING: Final = 1 << 7
SW_REMOTE: Final = 1 << 9
SW_TARGET_REACHED: Final = 1 << 10
SW_INTERNAL_LIMIT: Final = 1 << 11
SW_SET_POINT_ACK: Final = 1 << 12      # pp mode; homing mode: homing attained
SW_HOMING_ATTAINED: Final = 1 << 12
SW_FOLLOWING_ERROR: Final = 1 << 13    # pp mode; homing mode: homing error
SW_HOMING_ERROR: Final = 1 << 13
SW_HOMED: Final = 1 << 15              # manufacturer bit: a valid home reference exists


class DriveState(enum.Enum):
    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


# (mask, value, state): CiA 402-2 table of statusword state coding
_STATE_CODING: Final = (
    (0x4F, 0x00, DriveState.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, DriveState.SWITCH_ON_DISABLED),
    (0x6F, 0x21, DriveState.READY_TO_SWITCH_ON),
    (0x6F, 0x23, DriveState.SWITCHED_ON),
    (0x6F, 0x27, DriveState.OPERATION_ENABLED),
    (0x6F, 0x07, DriveState.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, DriveState.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, DriveState.FAULT),
)

STATE_BITS: Final = {
    DriveState.NOT_READY_TO_SWITCH_ON: 0x00,
    DriveState.SWITCH_ON_DISABLED: 0x40,
    DriveState.READY_TO_SWITCH_ON: 0x21,
    DriveState.SWITCHED_ON: 0x23,
    DriveState.OPERATION_ENABLED: 0x27,
    DriveState.QUICK_STOP_ACTIVE: 0x07,
    DriveState.FAULT_REACTION_ACTIVE: 0x0F,
    DriveState.FAULT: 0x08,
}


def decode_state(statusword: int) -> DriveState | None:
    """The 402 state coded in a statusword, or None for a coding the standard does not define."""
    for mask, value, state in _STATE_CODING:
        if statusword & mask == value:
            return state
    return None


# -- error codes (0x603F and EMCY), CiA 402-2 / CiA 301 ----------------------------------------
ERR_NONE: Final = 0x0000
ERR_OVERCURRENT: Final = 0x2310
ERR_DC_OVERVOLTAGE: Final = 0x3210
ERR_DRIVE_TEMPERATURE: Final = 0x4310
ERR_FOLLOWING_ERROR: Final = 0x8611
ERR_HOMING: Final = 0x8612           # manufacturer use of the 0x86xx position-control group
ERR_SOFTWARE_LIMIT: Final = 0xFF01   # device specific: target outside 0x607D

ERROR_TEXTS: Final = {
    ERR_NONE: "no error",
    ERR_OVERCURRENT: "continuous over-current",
    ERR_DC_OVERVOLTAGE: "DC link over-voltage",
    ERR_DRIVE_TEMPERATURE: "drive excess temperature",
    ERR_FOLLOWING_ERROR: "following error (axis stalled or blocked)",
    ERR_HOMING: "homing failed (reference switch not found)",
    ERR_SOFTWARE_LIMIT: "target outside the software position limits",
}


def error_text(code: int) -> str:
    return ERROR_TEXTS.get(code, f"unknown device error 0x{code:04X}")


# error register bits (0x1001) sent in EMCY
ERROR_REGISTER_GENERIC: Final = 0x01
ERROR_REGISTER_CURRENT: Final = 0x02
ERROR_REGISTER_VOLTAGE: Final = 0x04
ERROR_REGISTER_TEMPERATURE: Final = 0x08
ERROR_REGISTER_MANUFACTURER: Final = 0x80
