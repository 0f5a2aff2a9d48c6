"""Bounded reads of every file input, with a size limit per kind, and image sizes from the header.

Every reader of a file the user names or the daemon stored (K.json, configs, scene files,
bundles and their images, the state file, hot-folder frames, textures) reads it with
``read_bounded(path, kind)``: at most ``kind.max_bytes`` are read, whatever the file claims
(``/dev/zero`` has st_size 0 and never ends; a FIFO would block: only regular files are read).
Images are sized from their header before they are decoded (``decode_image``): one too large
for a camera is refused before a decoder allocates its pixels.

A refusal is an ``InputLimitError``, an OSError whose ``strerror`` is the one-line reason, so
the readers' existing ``except OSError`` paths name it; ``decode_image`` raises InputError.
"""
from __future__ import annotations

import enum
import errno
import os
import stat
import struct
from pathlib import Path
from typing import TYPE_CHECKING, Final

from acr.estimation.errors import InputError

if TYPE_CHECKING:
    import numpy as np

KiB: Final = 1 << 10
MiB: Final = 1 << 20

# The largest image any camera of a rig gives: a 150 MP medium-format back is 14204 x 10652;
# no side above 20000 px (the same bound as [rig.camera] width / height, drivers/factory.py).
MAX_IMAGE_PIXELS: Final = 160_000_000
MAX_IMAGE_SIDE: Final = 20_000


class FileKind(enum.Enum):
    """What a file is, and the most bytes a sane one has (value: (name, bytes))."""

    INTRINSICS = ("an intrinsics file (K.json)", 1 * MiB)          # a few hundred bytes
    CONFIG = ("a config file", 1 * MiB)                           # the shipped ones are ~5 KiB
    SCENE = ("a scene file", 4 * MiB)                             # the largest shipped is ~10 KiB
    BUNDLE_JSON = ("a bundle document", 64 * MiB)                 # a reference's features and planes, ~1-10 MiB
    STATE = ("a state file", 1 * MiB)                             # daemon/persist.py, < 1 KiB
    POINTER = ("a pointer file", 4 * KiB)                         # daemon/store.py 'current' pointer
    IMAGE = ("an image file", 512 * MiB)                           # a 150 MP 16-bit TIFF is ~450 MiB
    BUNDLE_MEMBER = ("a bundle member", 512 * MiB)                # an image or array of a bundle or result

    @property
    def label(self) -> str:
        return self.value[0]

    @property
    def max_bytes(self) -> int:
        return self.value[1]


class InputLimitError(OSError):
    """A file refused before or while reading: not a regular file, or larger than its kind allows.
    ``strerror`` is the one-line reason (without the path, which is ``filename``)."""


def _size(n: int) -> str:
    return f"{n / MiB:.1f} MiB" if n >= MiB else f"{n} bytes"


def read_bounded(path: str | os.PathLike, kind: FileKind) -> bytes:
    """The bytes of ``path``, at most ``kind.max_bytes``; InputLimitError (an OSError) beyond that
    or when ``path`` is not a regular file; other OSErrors as open/read raise them."""
    limit = kind.max_bytes
    # O_NONBLOCK: opening a FIFO must not wait for a writer (it is refused below)
    fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC | os.O_NONBLOCK)
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise InputLimitError(errno.EINVAL, f"not a regular file ({kind.label} is read from regular files only)", str(path))
        if st.st_size > limit:
            raise InputLimitError(errno.EFBIG, f"{_size(st.st_size)} is more than {kind.label} may hold "
                                               f"({_size(limit)})", str(path))
        chunks, got = [], 0
        while got <= limit:                       # the file may grow while it is read
            chunk = os.read(fd, min(limit + 1 - got, 4 * MiB))
            if not chunk:
                break
            chunks.append(chunk)
            got += len(chunk)
        if got > limit:
            raise InputLimitError(errno.EFBIG, f"more than {kind.label} may hold ({_size(limit)})", str(path))
        return b"".join(chunks)
    finally:
        os.close(fd)


def read_bounded_text(path: str | os.PathLike, kind: FileKind, encoding: str = "utf-8") -> str:
    """``read_bounded`` decoded; UnicodeDecodeError as decoding raises it."""
    return read_bounded(path, kind).decode(encoding)


# ---- image headers -------------------------------------------------------------------------
_PNG_SIG: Final = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (baseline, progressive, lossless, ...): not DHT (C4), JPG (C8), DAC (CC)
_JPEG_SOF: Final = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF})
_JPEG_NO_LENGTH: Final = frozenset({0x01, *range(0xD0, 0xD8)})     # TEM, RSTn: markers without a length


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:                        # fill byte
            i += 1
            continue
        if marker in _JPEG_NO_LENGTH:
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2:i + 4])
        if marker in _JPEG_SOF:
            if i + 9 > len(data):
                return None
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return w, h
        if marker in (0xD9, 0xDA) or length < 2:  # EOI / SOS before any frame header
            return None
        i += 2 + length
    return None


def _tiff_size(data: bytes) -> tuple[int, int] | None:
    bo = "<" if bytes(data[:2]) == b"II" else ">"
    try:
        (ifd,) = struct.unpack(bo + "I", data[4:8])
        (n,) = struct.unpack(bo + "H", data[ifd:ifd + 2])
        dims: dict[int, int] = {}
        for k in range(n):
            e = ifd + 2 + 12 * k
            tag, typ = struct.unpack(bo + "HH", data[e:e + 4])
            if tag in (256, 257):                 # ImageWidth, ImageLength: SHORT or LONG
                fmt = "H" if typ == 3 else "I"
                (dims[tag],) = struct.unpack(bo + fmt, data[e + 8:e + 8 + struct.calcsize(fmt)])
    except struct.error:
        return None
    return (dims[256], dims[257]) if 256 in dims and 257 in dims else None


def _pnm_size(data: bytes) -> tuple[int, int] | None:
    fields: list[bytes] = []
    for line in bytes(data[2:256]).split(b"\n"):
        fields += line.split(b"#", 1)[0].split()
        if len(fields) >= 2:
            break
    try:
        return int(fields[0]), int(fields[1])
    except (IndexError, ValueError):
        return None


def image_header_size(data: bytes | memoryview) -> tuple[int, int] | None:
    """(width, height) from the header of a PNG, JPEG, TIFF, BMP or PNM image; None when the
    format is not one of them or the header is cut short."""
    if data[:8] == _PNG_SIG and len(data) >= 24 and data[12:16] == b"IHDR":
        return struct.unpack(">II", data[16:24])
    if data[:2] == b"\xff\xd8":
        return _jpeg_size(data)
    if bytes(data[:4]) in (b"II*\x00", b"MM\x00*"):
        return _tiff_size(data)
    if data[:2] == b"BM" and len(data) >= 26:
        w, h = struct.unpack("<ii", data[18:26])
        return abs(w), abs(h)
    if len(data) > 2 and data[0] == ord("P") and chr(data[1]) in "123456":
        return _pnm_size(data)
    return None


def check_image_header(data: bytes | memoryview, source: str) -> tuple[int, int]:
    """(width, height) of an encoded image, refused (InputError naming ``source``) when the
    header does not give them or they exceed MAX_IMAGE_SIDE / MAX_IMAGE_PIXELS."""
    size = image_header_size(data)
    if size is None:
        raise InputError(f"{source}: not a decodable image file (not PNG, JPEG, TIFF, BMP or PNM, "
                         "or its header is cut short)")
    w, h = size
    if not (0 < w <= MAX_IMAGE_SIDE and 0 < h <= MAX_IMAGE_SIDE and w * h <= MAX_IMAGE_PIXELS):
        raise InputError(f"{source}: {w}x{h} px ({w * h / 1e6:.0f} MP) is larger than a camera image may be "
                         f"(at most {MAX_IMAGE_SIDE} px a side and {MAX_IMAGE_PIXELS / 1e6:g} MP)")
    return w, h


def decode_image(data: bytes | np.ndarray, source: str, flags: int | None = None) -> np.ndarray:
    """Decode an encoded image after its header passed ``check_image_header``; InputError naming
    ``source`` when it does not decode. ``flags``: cv2.imdecode's (default IMREAD_UNCHANGED)."""
    import cv2              # here, not at the top: the config reader uses read_bounded without them
    import numpy as np

    buf = np.frombuffer(data, np.uint8) if isinstance(data, (bytes, bytearray, memoryview)) else data
    check_image_header(memoryview(np.ascontiguousarray(buf, np.uint8).reshape(-1)), source)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED if flags is None else flags)
    if img is None:
        raise InputError(f"{source}: not a decodable image file (truncated or corrupt)")
    return img


def read_image(path: str | Path, flags: int | None = None) -> np.ndarray:
    """An image file read bounded, sized from its header, then decoded; InputError names the file."""
    try:
        data = read_bounded(path, FileKind.IMAGE)
    except OSError as exc:
        raise InputError(f"{path}: cannot read image ({exc.strerror or exc})") from None
    return decode_image(data, str(path), flags)
