"""What `acr fleet status` reads: every rig's retained messages, gathered from the broker.

A fresh subscription receives the retained status, fault and per-site result of every rig. To
know when they have all arrived, the same SUBSCRIBE also names a probe topic of our own, and a
probe is published once the broker acknowledged the subscription: a broker handles one client's
packets in order (Mosquitto does), so the retained messages are queued before the probe. A
deadline bounds the wait for brokers that do not.
"""
from __future__ import annotations

import secrets
import ssl
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import paho.mqtt.client as mqtt

from ..errors import UnreachableError
from .settings import parse_broker, read_secret
from .topics import STATUS_FILTERS, decode, parse_topic

PROBE_ROOT: Final = "acr-fleet-probe"


@dataclass(frozen=True)
class BrokerAccess:
    url: str
    ca_file: Path | None = None
    client_cert: Path | None = None
    client_key: Path | None = None
    username: str = ""
    password_file: Path | None = None


@dataclass
class RigView:
    rig: str
    status: dict | None = None
    fault: dict | None = None
    results: dict[str, dict] = field(default_factory=dict)     # site -> last result

    def last_result(self) -> dict | None:
        return max(self.results.values(), key=lambda r: r.get("time") or 0.0, default=None)

    def last_seen(self) -> float | None:
        times = [d.get("time") for d in (self.status, self.fault, *self.results.values()) if d]
        times = [t for t in times if isinstance(t, (int, float))]
        return max(times, default=None)

    def open_faults(self) -> list[str]:
        out = []
        if self.fault and self.fault.get("open"):
            out.append(f"{self.fault.get('kind') or 'fault'}: {self.fault.get('error', '')}")
        out += [f"link: {name}" for name in (self.status or {}).get("fleet_faults", [])]
        return out

    def to_json(self) -> dict[str, Any]:
        status = self.status or {}
        last = self.last_result()
        return {"rig": self.rig, "state": status.get("state"), "online": status.get("online"),
                "last_seen": self.last_seen(), "last_result": last,
                "last_job": None if last is None else last.get("job"), "open_faults": self.open_faults(),
                "software_version": status.get("software_version"), "outbox": status.get("outbox")}


def _client(access: BrokerAccess) -> tuple[mqtt.Client, Any]:
    url = parse_broker(access.url)
    client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=f"acr-fleet-status-{secrets.token_hex(4)}",
                         clean_session=True, protocol=mqtt.MQTTv311)
    if url.tls:
        client.tls_set(ca_certs=None if access.ca_file is None else str(access.ca_file),
                       certfile=None if access.client_cert is None else str(access.client_cert),
                       keyfile=None if access.client_key is None else str(access.client_key))
    if access.username:
        client.username_pw_set(access.username,
                               None if access.password_file is None else read_secret(access.password_file))
    return client, url


def gather(access: BrokerAccess, timeout: float) -> tuple[dict[str, RigView], bool]:
    """Every rig seen on the broker, and whether the probe came back (False: cut by the deadline)."""
    try:
        client, url = _client(access)
    except (OSError, ssl.SSLError, ValueError) as exc:
        raise UnreachableError(f"broker {access.url}: {exc}", hint="check --broker and the TLS/password files") from None
    rigs: dict[str, RigView] = {}
    probe = f"{PROBE_ROOT}/{secrets.token_hex(8)}"
    state = {"connack": None, "asked": False, "subscribed": False, "probed": False}

    def on_message(c, userdata, msg) -> None:
        if msg.topic == probe:
            state["probed"] = True
            return
        where = parse_topic(msg.topic)
        doc = decode(msg.payload)
        if where is None or doc is None:
            return
        rig, site, kind = where
        view = rigs.setdefault(rig, RigView(rig))
        if kind == "status":
            view.status = doc
        elif kind == "fault":
            view.fault = doc
        elif kind == "result" and site is not None:
            view.results[site] = doc

    client.on_connect = lambda c, u, flags, reason, props: state.update(connack=reason)
    client.on_subscribe = lambda c, u, mid, reasons, props: state.update(subscribed=True)
    client.on_message = on_message
    client.connect_timeout = min(timeout, 10.0)
    try:
        client.connect(url.host, url.port, keepalive=30)
    except (OSError, ssl.SSLError) as exc:
        raise UnreachableError(f"broker {access.url}: {getattr(exc, 'strerror', None) or exc}",
                               hint="is the broker running and the URL right? `acr fleet status --broker URL`") from None
    deadline = time.monotonic() + timeout
    sent_probe = False
    try:
        while time.monotonic() < deadline and not state["probed"]:
            if client.loop(timeout=0.05) != mqtt.MQTT_ERR_SUCCESS:
                break
            reason = state["connack"]
            if reason is not None and reason.is_failure:
                raise UnreachableError(f"broker {access.url} refused the connection: {reason}",
                                       hint="check the user name, password file or client certificate")
            if reason is not None and not state["asked"]:
                client.subscribe([(f, 1) for f in STATUS_FILTERS] + [(probe, 1)])
                state["asked"] = True
            if state["subscribed"] and not sent_probe:
                client.publish(probe, b"", qos=1)
                sent_probe = True
        if state["connack"] is None:
            raise UnreachableError(f"broker {access.url}: no answer within {timeout:g} s", hint="is it a broker?")
    finally:
        client.disconnect()
    return rigs, state["probed"]
