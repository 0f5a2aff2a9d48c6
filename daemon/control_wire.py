"""The control socket's wire format: the requests and their fields (``REQUESTS``), the strict
parser that refuses anything else, and reply encoding. Plain functions: no socket here."""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import Any, Final

from .control_limits import MAX_DEPTH, MAX_NUMBER_CHARS, MAX_REQUEST_BYTES, NOTE_MAX_CHARS, SITE_MAX_CHARS
from .errors import RequestError

@dataclass(frozen=True)
class FieldSpec:
    type: type
    required: bool = True
    lo: int = 0                   # integer fields: inclusive range
    hi: int = 2**53 - 1           # (beyond JSON's exact integers nothing is meaningful)


# command -> its fields. "id" is allowed on every request and echoed in the reply.
REQUESTS: Final[dict[str, dict[str, FieldSpec]]] = {
    "status": {},
    "inspect": {"site": FieldSpec(str), "queue": FieldSpec(bool, False)},     # queue: wait behind a running job
    "reference_capture": {"site": FieldSpec(str), "note": FieldSpec(str, False), "force": FieldSpec(bool, False)},
    "abort": {"job_id": FieldSpec(int, False, 1)},          # job_id: only that job (running or queued)
    "sites": {},
    "history": {"site": FieldSpec(str), "limit": FieldSpec(int, False, 1, 100_000), "trend": FieldSpec(bool, False)},
    "clear_fault": {},
    "job": {"job_id": FieldSpec(int, True, 1)},
    "sim_lighting": {"epoch": FieldSpec(str)},
    "sim_disturb": {"seed": FieldSpec(int, True, 0, 2**32 - 1)},
    # commissioning (daemon/rig_control.py): values keyed <axis>_<unit>, e.g. {"x_mm": 5.0}
    "rig_status": {},
    "rig_positions": {},
    "rig_home": {"timeout_s": FieldSpec(float, False)},
    "rig_move": {"targets": FieldSpec(dict), "timeout_s": FieldSpec(float, False)},
    "rig_jog": {"steps": FieldSpec(dict), "timeout_s": FieldSpec(float, False)},
    "rig_capture": {"timeout_s": FieldSpec(float, False)},
    "rig_calibrate_hand_eye": {"rotation_deg": FieldSpec(float, False), "translation_mm": FieldSpec(list, False),
                               "timeout_s": FieldSpec(float, False)},
    "trigger_ping": {},
}
TIMEOUT_S_MAX: Final = 3600.0               # longest manual motion or capture a request may ask for


@dataclass(frozen=True)
class Request:
    cmd: str
    fields: dict[str, Any]
    id: Any = None


_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"')


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise RequestError(f"request has the key '{k[:64]}' twice")
        out[k] = v
    return out


def _number(text: str) -> int | float:
    if len(text) > MAX_NUMBER_CHARS:
        raise RequestError(f"number of {len(text)} characters exceeds the {MAX_NUMBER_CHARS} character limit")
    if not any(c in text for c in ".eE"):
        return int(text)
    value = float(text)
    if not math.isfinite(value):
        raise RequestError(f"number {text} is out of range")
    return value


def _constant(name: str) -> None:
    raise RequestError(f"'{name}' is not JSON")


def _depth(line: bytes) -> int:
    """Nesting depth of arrays/objects outside strings (checked before json.loads recurses)."""
    depth = best = 0
    for b in _STRING.sub(b'""', line):
        if b in (0x5B, 0x7B):            # [ {
            depth += 1
            best = max(best, depth)
        elif b in (0x5D, 0x7D):          # ] }
            depth -= 1
    return best


def strict_loads(line: bytes) -> Any:
    """json.loads that refuses duplicate keys, NaN/Infinity, over-long numbers and deep nesting
    (RequestError naming which)."""
    if _depth(line) > MAX_DEPTH:
        raise RequestError(f"request nested deeper than {MAX_DEPTH} levels")
    try:
        return json.loads(line, object_pairs_hook=_no_duplicates, parse_int=_number, parse_float=_number,
                          parse_constant=_constant)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RequestError(f"request is not valid JSON: {exc}") from None
    except RecursionError:
        raise RequestError(f"request nested deeper than {MAX_DEPTH} levels") from None


def parse_request(line: bytes) -> Request:
    """Validate one request line against REQUESTS; RequestError names what is wrong."""
    if len(line) > MAX_REQUEST_BYTES:
        raise RequestError(f"request of {len(line)} bytes exceeds the {MAX_REQUEST_BYTES} byte limit")
    data = strict_loads(line)
    if not isinstance(data, dict):
        raise RequestError(f"request must be a JSON object, got {type(data).__name__}")
    cmd = data.pop("cmd", None)
    req_id = data.pop("id", None)
    if not isinstance(cmd, str):
        raise RequestError("request needs a string field 'cmd'")
    if req_id is not None and (isinstance(req_id, (dict, list)) or (isinstance(req_id, str) and len(req_id) > 64)):
        raise RequestError("field 'id' must be a number or a short string")
    if cmd not in REQUESTS:
        raise RequestError(f"unknown command '{cmd[:64]}' (known: {', '.join(REQUESTS)})")
    spec = REQUESTS[cmd]
    for name in data:
        if name not in spec:
            raise RequestError(f"{cmd}: unknown field '{str(name)[:64]}'")
    for name, fs in spec.items():
        if name not in data:
            if fs.required:
                raise RequestError(f"{cmd}: missing field '{name}'")
            continue
        value = data[name]
        if fs.type is float and isinstance(value, int) and not isinstance(value, bool):
            data[name] = value = float(value)        # JSON writes 60.0 as 60 in some clients
        if (isinstance(value, bool) and fs.type is not bool) or not isinstance(value, fs.type):
            raise RequestError(f"{cmd}: field '{name}' must be {fs.type.__name__}, got {type(value).__name__}")
        if fs.type is int and not fs.lo <= value <= fs.hi:
            raise RequestError(f"{cmd}: field '{name}' = {value} outside [{fs.lo}, {fs.hi}]")
    if "timeout_s" in data and not 0.0 < data["timeout_s"] <= TIMEOUT_S_MAX:
        raise RequestError(f"{cmd}: field 'timeout_s' must be in (0, {TIMEOUT_S_MAX:g}] seconds")
    if "site" in data and not 0 < len(data["site"]) <= SITE_MAX_CHARS:
        raise RequestError(f"{cmd}: field 'site' must be 1-{SITE_MAX_CHARS} characters")
    if len(data.get("note", "")) > NOTE_MAX_CHARS:
        raise RequestError(f"{cmd}: field 'note' longer than {NOTE_MAX_CHARS} characters")
    return Request(cmd, data, req_id)


def error_reply(exc: BaseException, kind: str) -> dict:
    message = getattr(exc, "message", None) or str(exc)
    return {"ok": False, "error": kind, "message": message, "hint": getattr(exc, "hint", "") or ""}



def encode_reply(reply: dict) -> bytes:
    try:
        return json.dumps(reply, allow_nan=False, default=str).encode() + b"\n"
    except ValueError:      # NaN somewhere: say so rather than emit invalid JSON
        return json.dumps({"ok": False, "error": "internal", "message": "reply not JSON-serialisable"}).encode() + b"\n"
