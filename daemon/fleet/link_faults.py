"""The fleet link's own faults, by name: they never touch the rig's state (an inspection runs
whatever the link does); ``acr status`` lists them, the journal logs each once when it opens
and when it clears, and the next status message carries them to the broker."""
from __future__ import annotations

import enum
import logging
import threading
import time

log = logging.getLogger(__name__)


class LinkFault(enum.Enum):
    BROKER_UNREACHABLE = "broker_unreachable"    # no TCP connection (down, wrong port, no route)
    BROKER_TLS = "broker_tls"                    # TLS handshake refused (CA, certificate, host name)
    BROKER_AUTH = "broker_auth"                  # CONNACK refused: bad user name/password, not authorised
    BROKER_CREDENTIALS = "broker_credentials"    # the password or key file cannot be read
    STORE_UNREACHABLE = "store_unreachable"
    STORE_TLS = "store_tls"
    STORE_AUTH = "store_auth"                    # wrong access key or secret, access denied
    STORE_CREDENTIALS = "store_credentials"      # boto3's chain found no credentials
    STORE_BUCKET = "store_bucket"                # the bucket does not exist
    STORE_UPLOAD = "store_upload"                # the store answered, the object did not verify


class LinkFaults:
    """Open link faults (thread-safe); ``open``/``clear`` log only on change."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._open: dict[LinkFault, dict] = {}

    def open(self, fault: LinkFault, message: str) -> None:
        with self._lock:
            known = self._open.get(fault)
            if known is not None and known["message"] == message:
                return
            self._open[fault] = {"fault": fault.value, "message": message, "since": time.time() if known is None
                                 else known["since"]}
        log.error("fleet link fault %s: %s", fault.value, message)

    def clear(self, *faults: LinkFault) -> None:
        for fault in faults:
            with self._lock:
                gone = self._open.pop(fault, None)
            if gone is not None:
                log.info("fleet link fault %s cleared", fault.value)

    def names(self) -> list[str]:
        with self._lock:
            return sorted(f.value for f in self._open)

    def to_json(self) -> list[dict]:
        with self._lock:
            return [dict(v) for _, v in sorted(self._open.items(), key=lambda kv: kv[0].value)]
