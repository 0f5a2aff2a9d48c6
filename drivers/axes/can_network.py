"""One canopen Network (one python-can bus, one notifier thread) per CAN channel, shared by the
CiA 402 axes on that channel.

Why: every bus object receives every frame on its channel. With one Network per axis, three
drives on one channel meant three receive threads each decoding all the traffic of all three
(TPDOs, heartbeats, SDO answers); one shared Network decodes each frame once and dispatches it
by COB-ID to the node it belongs to. Measured with benchmarks/rig_bench.py (commit message).

``CanNetworkPool`` is made by whoever builds a rig (factory, emulated rig), not module state: two
rigs never share a bus by accident. A ``SharedCanNetwork`` opens its bus on the first
``acquire()`` and closes it on the last ``release()``; axes add and remove their own nodes.
"""
from __future__ import annotations

import threading
from typing import Any

import canopen

from acr.drivers.config_reader import config_message
from acr.drivers.errors import DriverConfigError


class _DispatchNetwork(canopen.Network):
    """canopen's Network whose dispatch tolerates subscriptions changing on another thread
    (one axis reconnecting while the notifier delivers frames to the others)."""

    def notify(self, can_id: int, data: bytearray, timestamp: float) -> None:
        for callback in tuple(self.subscribers.get(can_id, ())):
            callback(can_id, data, timestamp)
        self.scanner.on_message_received(can_id)


class SharedCanNetwork:
    """The Network of one (interface, channel); reference-counted by the axes using it."""

    def __init__(self, interface: str, channel: str, bitrate: int, notifier_cycle_s: float) -> None:
        self.interface, self.channel, self.bitrate = interface, channel, bitrate
        self._notifier_cycle_s = notifier_cycle_s
        self._lock = threading.Lock()
        self._users = 0
        self._network: canopen.Network | None = None

    def acquire(self) -> canopen.Network:
        """The connected Network, opened on first use (can.CanError, OSError ... if it cannot)."""
        with self._lock:
            if self._network is None:
                net = _DispatchNetwork()
                net.NOTIFIER_CYCLE = self._notifier_cycle_s
                kwargs: dict[str, Any] = {"interface": self.interface, "channel": self.channel}
                if self.interface != "virtual":
                    kwargs["bitrate"] = self.bitrate
                net.connect(**kwargs)         # python-can's errors: the axis names itself in them
                self._network = net
            self._users += 1
            return self._network

    def release(self) -> None:
        """One user fewer; the last one closes the bus (errors propagate to the caller)."""
        with self._lock:
            if self._users == 0:
                return
            self._users -= 1
            if self._users or self._network is None:
                return
            net, self._network = self._network, None
        net.disconnect()

    @property
    def users(self) -> int:
        with self._lock:
            return self._users


class CanNetworkPool:
    """The shared networks of one rig, keyed by (interface, channel)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._networks: dict[tuple[str, str], SharedCanNetwork] = {}

    def get(self, interface: str, channel: str, bitrate: int, notifier_cycle_s: float,
            axis: str = "") -> SharedCanNetwork:
        """The network for this channel; a second bitrate for the same channel is a config error."""
        with self._lock:
            net = self._networks.get((interface, channel))
            if net is None:
                net = self._networks[(interface, channel)] = SharedCanNetwork(interface, channel, bitrate,
                                                                              notifier_cycle_s)
            elif net.bitrate != bitrate and interface != "virtual":
                raise DriverConfigError(config_message(f"{axis}.bitrate", f"another axis on {interface}:{channel} "
                                                       f"uses {net.bitrate}", value=bitrate))
            return net
