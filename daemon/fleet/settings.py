"""The [fleet] config section: which rig this is, where its broker and its store are, how it
authenticates, and the outbox's bounds.

A fleet section that would send anything in clear text (``mqtt://`` or an ``http://`` store) is
refused unless ``insecure = true`` is written out. Secrets are never in the config (it is world
readable): ``password_file`` and ``client_key`` name files, relative names resolved in
``$CREDENTIALS_DIRECTORY`` (systemd ``LoadCredential=``) when it is set, else beside the config.
S3 credentials come from boto3's standard chain (environment, shared-credentials file).
"""
from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Final
from urllib.parse import urlsplit

from acr.drivers.config_reader import ConfigReader

from ..config_schema import read_table

# A rig name is one MQTT topic level and one S3 key part: no '/', '+', '#' or spaces.
RIG_NAME_RE: Final = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
BROKER_SCHEMES: Final = {"mqtt": 1883, "mqtts": 8883}
STORE_SCHEMES: Final = ("http", "https")


@dataclass(frozen=True)
class BrokerURL:
    tls: bool
    host: str
    port: int


@dataclass(frozen=True)
class FleetSection:
    rig: str
    broker: str
    store_endpoint: str              # "" = events only, no artifact uploads
    bucket: str
    insecure: bool
    ca_file: Path | None             # CA bundle for the broker's and the store's TLS (None: the system's)
    client_cert: Path | None         # TLS client certificate (PEM) ...
    client_key: Path | None          # ... and its key, a secret file
    username: str
    password_file: Path | None       # secret file holding the broker password (first line)
    upload_recordings: bool
    outbox_max_items: int
    outbox_max_bytes: int
    heartbeat_s: float
    retry_max_s: float

    @property
    def broker_url(self) -> BrokerURL:
        return parse_broker(self.broker)


def parse_broker(url: str) -> BrokerURL:
    """``mqtt://host[:port]`` or ``mqtts://host[:port]``; ValueError naming the problem."""
    parts = urlsplit(url)
    if parts.scheme not in BROKER_SCHEMES:
        raise ValueError("not an mqtt:// or mqtts:// URL")
    if not parts.hostname:
        raise ValueError("no host")
    if parts.path not in ("", "/") or parts.query or parts.username:
        raise ValueError("only scheme, host and port (credentials go in username / password_file)")
    try:
        port = parts.port or BROKER_SCHEMES[parts.scheme]
    except ValueError:
        raise ValueError("the port is not a number 1-65535") from None
    return BrokerURL(tls=parts.scheme == "mqtts", host=parts.hostname, port=port)


def secret_path(name: str, base: Path, env: Mapping[str, str]) -> Path | None:
    """A secret file's path: absolute as written; relative in $CREDENTIALS_DIRECTORY if set."""
    if not name:
        return None
    p = Path(name).expanduser()
    if p.is_absolute():
        return p
    creds = env.get("CREDENTIALS_DIRECTORY", "")
    return (Path(creds) if creds else base) / p


def _file(value: str, base: Path) -> Path | None:
    if not value:
        return None
    p = Path(value).expanduser()
    return p if p.is_absolute() else base / p


def parse_fleet(reader: ConfigReader, base: Path, env: Mapping[str, str]) -> FleetSection:
    """[fleet] into FleetSection (types, bounds and defaults: daemon/config_schema.py); ConfigError
    (the reader's class) naming the key."""
    values = read_table(reader, "fleet")
    files = {"ca_file": _file(values.pop("ca_file"), base), "client_cert": _file(values.pop("client_cert"), base),
             "client_key": secret_path(values.pop("client_key"), base, env),
             "password_file": secret_path(values.pop("password_file"), base, env)}
    outbox_max_bytes = values.pop("outbox_max_mb") * 1024 * 1024
    section = FleetSection(**values, **files, outbox_max_bytes=outbox_max_bytes)
    reader.check_unknown()
    if not RIG_NAME_RE.match(section.rig):
        raise reader.error("rig", "rig names are 1-64 characters of letters, digits, '_', '-' (one topic level)",
                           section.rig)
    try:
        broker = parse_broker(section.broker)
    except ValueError as exc:
        raise reader.error("broker", str(exc), section.broker) from None
    if section.store_endpoint:
        store = urlsplit(section.store_endpoint)
        if store.scheme not in STORE_SCHEMES or not store.hostname:
            raise reader.error("store_endpoint", "not an http:// or https:// URL", section.store_endpoint)
        if not section.bucket:
            raise reader.error("bucket", "missing: store_endpoint is set, uploads need a bucket")
    if (section.client_cert is None) != (section.client_key is None):
        raise reader.error("client_key" if section.client_key is None else "client_cert",
                           "client_cert and client_key go together")
    clear = [f"broker {section.broker}"] if not broker.tls else []
    if section.store_endpoint.startswith("http://"):
        clear.append(f"store_endpoint {section.store_endpoint}")
    if clear and not (reader.has("insecure") and section.insecure):
        raise reader.error("insecure", f"{' and '.join(clear)} would send in clear text: use mqtts:// and "
                                       "https:// with ca_file, or write insecure = true (a closed test network only)")
    return section


def read_secret(path: Path) -> str:
    """The first line of a secret file (a password); OSError when unreadable."""
    with open(path, encoding="utf-8") as f:
        return f.readline().rstrip("\r\n")
