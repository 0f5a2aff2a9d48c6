"""The MQTT side: one thread that connects to the broker, keeps the retained status fresh and
sends the outbox's event lane in order, one message in flight (QoS 1; the next goes once the
broker acknowledged the last), deleting each item only after its PUBACK.

The thread runs paho's network loop itself (``Client.loop``) rather than paho's background
loop: every connection attempt is ours, so a refused TLS handshake, a refused CONNACK or an
unreachable broker becomes a named link fault (link_faults.py) instead of a silent retry. A
new paho client is made per connection (clean session): what the broker never acknowledged
is sent again from the outbox, not from paho's memory. Nothing here blocks the daemon: the
owner thread only queues into the outbox and sets a flag.
"""
from __future__ import annotations

import logging
import ssl
import threading
import time
from collections.abc import Callable
from typing import Final

import paho.mqtt.client as mqtt

from .link_faults import LinkFault, LinkFaults
from .outbox import Item, Lane, Outbox
from .settings import FleetSection, read_secret
from .topics import decode, encode, offline_payload, status_topic

log = logging.getLogger(__name__)

KEEPALIVE_S: Final = 60
CONNECT_TIMEOUT_S: Final = 10.0
CONNACK_TIMEOUT_S: Final = 10.0
ACK_TIMEOUT_S: Final = 30.0        # no PUBACK by then: the connection is treated as dead
IDLE_POLL_S: Final = 0.5           # the loop's wait when nothing is in flight (new items wait at most this)
ACK_POLL_S: Final = 0.05
RETRY_MIN_S: Final = 0.5
CLOSE_TIMEOUT_S: Final = 2.0       # at shutdown: the "offline" status, then disconnect
# CONNACK refusals that are about who we are (MQTT 3.1.1 codes 4, 5; MQTT 5 134, 135)
AUTH_REFUSALS: Final = frozenset({4, 5, 134, 135})


def with_seq(item: Item) -> bytes:
    """The payload as sent: the stored JSON plus the item's seq (duplicates are recognisable)."""
    doc = decode(item.payload) or {}
    doc["seq"] = item.seq
    return encode(doc)


class Publisher:
    def __init__(self, settings: FleetSection, outbox: Outbox, faults: LinkFaults,
                 status: Callable[[], dict]) -> None:
        self.settings = settings
        self.outbox = outbox
        self.faults = faults
        self.status = status
        self.connected = threading.Event()
        self.sent = 0                              # events acknowledged (this process)
        self._status_dirty = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fleet-mqtt", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def status_changed(self) -> None:
        self._status_dirty.set()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(CLOSE_TIMEOUT_S + 2 * IDLE_POLL_S + CONNECT_TIMEOUT_S)

    # ------------------------------------------------------------------ the thread
    def _run(self) -> None:
        wait = RETRY_MIN_S
        while not self._stop.is_set():
            client = None
            try:
                client = self._connect()
                if client is not None:
                    wait = RETRY_MIN_S
                    self._serve(client)
            except Exception:          # a bug must not end the link for the daemon's lifetime
                log.exception("fleet publisher: unexpected error; reconnecting")
            finally:
                self.connected.clear()
                if client is not None:
                    self._goodbye(client)
            if not self._stop.is_set():
                self._stop.wait(wait)
                wait = min(2 * wait, self.settings.retry_max_s)

    def _new_client(self) -> mqtt.Client | None:
        s = self.settings
        client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=f"acr-{s.rig}", clean_session=True,
                             protocol=mqtt.MQTTv311)
        client.connect_timeout = CONNECT_TIMEOUT_S
        try:
            if s.broker_url.tls:
                client.tls_set(ca_certs=None if s.ca_file is None else str(s.ca_file),
                               certfile=None if s.client_cert is None else str(s.client_cert),
                               keyfile=None if s.client_key is None else str(s.client_key))
            if s.username:
                client.username_pw_set(s.username, None if s.password_file is None else read_secret(s.password_file))
        except (OSError, ssl.SSLError, ValueError) as exc:
            self.faults.open(LinkFault.BROKER_CREDENTIALS, f"the broker's TLS or password file cannot be used: {exc}")
            return None
        self.faults.clear(LinkFault.BROKER_CREDENTIALS)
        client.will_set(status_topic(s.rig), encode(offline_payload(s.rig)), qos=1, retain=True)
        return client

    def _connect(self) -> mqtt.Client | None:
        url = self.settings.broker_url
        client = self._new_client()
        if client is None:
            return None
        connack: list = []
        client.on_connect = lambda c, userdata, flags, reason, props: connack.append(reason)
        where = f"{self.settings.broker}"
        try:
            client.connect(url.host, url.port, keepalive=KEEPALIVE_S)
        except (ssl.SSLError, ssl.CertificateError) as exc:
            self.faults.open(LinkFault.BROKER_TLS, f"{where}: TLS refused: {exc}")
            return None
        except OSError as exc:
            self.faults.open(LinkFault.BROKER_UNREACHABLE, f"{where}: {exc.strerror or exc}")
            return None
        self.faults.clear(LinkFault.BROKER_TLS)
        deadline = time.monotonic() + CONNACK_TIMEOUT_S
        while not connack and time.monotonic() < deadline and not self._stop.is_set():
            if client.loop(timeout=0.1) != mqtt.MQTT_ERR_SUCCESS:
                break
        reason = connack[0] if connack else None
        if reason is None or reason.is_failure:
            client.disconnect()
            if reason is not None and reason.value in AUTH_REFUSALS:
                self.faults.open(LinkFault.BROKER_AUTH, f"{where} refused the connection: {reason}")
            elif reason is None and url.tls:
                # TLS 1.3: a broker that refuses the client's certificate (or its absence) closes
                # the connection after the handshake, before any CONNACK
                self.faults.open(LinkFault.BROKER_TLS, f"{where} closed the TLS connection before its CONNACK "
                                                       "(a client certificate it requires missing or refused?)")
            else:
                self.faults.open(LinkFault.BROKER_UNREACHABLE, f"{where}: "
                                 + ("no CONNACK" if reason is None else f"refused: {reason}"))
            return None
        self.faults.clear(LinkFault.BROKER_UNREACHABLE, LinkFault.BROKER_AUTH)
        log.info("fleet: connected to %s as rig %s", where, self.settings.rig)
        self.connected.set()
        self._status_dirty.set()             # announce ourselves at once
        return client

    def _serve(self, client: mqtt.Client) -> None:
        """Send until the connection drops or the daemon stops."""
        inflight: tuple[int, mqtt.MQTTMessageInfo, float] | None = None
        last_status = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self._status_dirty.is_set() or now - last_status >= self.settings.heartbeat_s:
                self._status_dirty.clear()
                client.publish(status_topic(self.settings.rig), encode(self.status()), qos=1, retain=True)
                last_status = now
            if inflight is None:
                item = self.outbox.oldest(Lane.EVENT)
                if item is not None:
                    info = client.publish(item.topic, with_seq(item), qos=1, retain=item.retain)
                    if info.rc != mqtt.MQTT_ERR_SUCCESS:
                        self.outbox.failed(item.seq, mqtt.error_string(info.rc))
                        return
                    inflight = (item.seq, info, now)
            rc = client.loop(timeout=ACK_POLL_S if inflight else IDLE_POLL_S)
            if inflight is not None and inflight[1].is_published():
                self.outbox.done(inflight[0])
                self.sent += 1
                inflight = None
                continue
            if rc != mqtt.MQTT_ERR_SUCCESS or not client.is_connected():
                log.warning("fleet: connection to %s lost (%s); the outbox keeps what is not acknowledged",
                            self.settings.broker, mqtt.error_string(rc))
                return
            if inflight is not None and now - inflight[2] > ACK_TIMEOUT_S:
                self.outbox.failed(inflight[0], "no PUBACK")
                log.warning("fleet: no PUBACK from %s within %g s; reconnecting", self.settings.broker, ACK_TIMEOUT_S)
                return

    def _goodbye(self, client: mqtt.Client) -> None:
        """At shutdown the rig says it is offline (a clean disconnect sends no last will)."""
        try:
            if self._stop.is_set() and client.is_connected():
                info = client.publish(status_topic(self.settings.rig), encode(offline_payload(self.settings.rig)),
                                      qos=1, retain=True)
                deadline = time.monotonic() + CLOSE_TIMEOUT_S
                while not info.is_published() and time.monotonic() < deadline:
                    if client.loop(timeout=0.05) != mqtt.MQTT_ERR_SUCCESS:
                        break
            client.disconnect()
        except Exception:              # a socket already gone
            log.debug("fleet: disconnect failed", exc_info=True)
