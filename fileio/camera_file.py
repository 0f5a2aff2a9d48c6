"""The K.json reader: the file read bounded (limits.FileKind.INTRINSICS), its text parsed by the
estimation core (camera_model.parse_camera_file)."""
from __future__ import annotations

from pathlib import Path

from acr.estimation.camera_model import CameraFile, parse_camera_file
from acr.estimation.errors import InputError

from .limits import FileKind, read_bounded_text


def load_camera_file(path: str | Path) -> CameraFile:
    """Read K.json; every problem raises InputError with a one-line message naming it."""
    p = Path(path)
    try:
        text = read_bounded_text(p, FileKind.INTRINSICS)
    except OSError as exc:
        raise InputError(f"{p}: cannot read intrinsics file ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise InputError(f"{p}: not a text file (K.json is UTF-8 JSON)") from None
    return parse_camera_file(text, str(p))
