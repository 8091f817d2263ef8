"""A CAN bus across processes on one machine: a python-can bus over a UDP relay.

python-can's ``udp_multicast`` interface works here, but its datagrams
follow the default route (onto the machine's network interface); this bus
keeps every frame on the loopback interface. One ``RelayHub`` (its own
process or thread) binds 127.0.0.1:<port>; each ``UdpRelayBus`` binds its
own loopback port, joins the hub, and sends its frames there; the hub
sends every frame to every other member, in the order it received them, as
a CAN bus delivers them to every node (no arbitration, no error frames,
no bit timing: a frame's delay is the relay's, ~0.1 ms here).

Interface name for the drivers' ``bus`` options: ``interface = "udp_relay"``,
``channel = "127.0.0.1:<port>"`` (``drivers.canopen.connect_network``
builds the bus; python-can's registry of interface names is not touched).
Frame datagram: ``<IBB8s``: arbitration id, length, flags (bit 0 extended
id, bit 1 remote), data; a one-byte b"J" joins, b"L" leaves.
"""

from __future__ import annotations

import contextlib
import select
import socket
import struct
import threading
import time

import can

FRAME = struct.Struct("<IBB8s")
JOIN, LEAVE = b"J", b"L"


def parse_channel(channel: str) -> tuple[str, int]:
    host, _, port = str(channel).rpartition(":")
    if host not in ("127.0.0.1", "localhost") or not port.isdigit():
        raise ValueError(f"udp_relay channel must be '127.0.0.1:<port>', got {channel!r}")
    return "127.0.0.1", int(port)


class UdpRelayBus(can.BusABC):
    """One member of a relay bus; ``channel`` = "127.0.0.1:<hub port>"."""

    def __init__(self, channel: str, receive_own_messages: bool = False, **kwargs) -> None:
        self._hub = parse_channel(channel)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self._sock.bind(("127.0.0.1", 0))
        self._sock.sendto(JOIN, self._hub)
        self.channel_info = f"udp relay {channel}"
        self._own = receive_own_messages
        super().__init__(channel=channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        flags = (1 if msg.is_extended_id else 0) | (2 if msg.is_remote_frame else 0)
        data = bytes(msg.data)
        try:
            self._sock.sendto(FRAME.pack(msg.arbitration_id, len(data), flags, data), self._hub)
        except OSError as e:
            raise can.CanOperationError(f"udp relay send failed: {e}") from e

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            ready, _, _ = select.select([self._sock], [], [], timeout)
        except (OSError, ValueError):     # closed under us
            return None, False
        if not ready:
            return None, False
        try:
            data = self._sock.recv(64)
        except (ConnectionRefusedError, OSError):
            return None, False
        if len(data) != FRAME.size:
            return None, False
        arb, n, flags, payload = FRAME.unpack(data)
        return can.Message(timestamp=time.time(), arbitration_id=arb, is_extended_id=bool(
            flags & 1), is_remote_frame=bool(flags & 2), dlc=n, data=payload[:n],
            channel=self.channel_info), False

    def shutdown(self) -> None:
        with contextlib.suppress(OSError):
            self._sock.sendto(LEAVE, self._hub)
        self._sock.close()
        super().shutdown()


class RelayHub:
    """The relay: ``start()`` binds 127.0.0.1:``port`` (0 = any free port) and
    forwards in a thread; ``serve_forever()`` forwards in the calling thread."""

    def __init__(self, port: int = 0) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self._sock.bind(("127.0.0.1", port))
        self.port = self._sock.getsockname()[1]
        self.peers: list[tuple[str, int]] = []
        self.frames = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def channel(self) -> str:
        return f"127.0.0.1:{self.port}"

    def start(self) -> RelayHub:
        self._thread = threading.Thread(target=self.serve_forever, name="can-relay",
                                        daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        sock = self._sock
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([sock], [], [], 0.2)
                if not ready:
                    continue
                data, addr = sock.recvfrom(64)
            except ConnectionRefusedError:   # a member went away without leaving
                continue
            except OSError:
                return
            if data == JOIN:
                if addr not in self.peers:
                    self.peers.append(addr)
                continue
            if data == LEAVE:
                with contextlib.suppress(ValueError):
                    self.peers.remove(addr)
                continue
            self.frames += 1
            for peer in self.peers:
                if peer != addr:
                    with contextlib.suppress(OSError):
                        sock.sendto(data, peer)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2)
        self._sock.close()


def run_hub(conn) -> None:
    """Process entry: bind a hub on a free port, send the port on ``conn``
    (a multiprocessing Connection), serve until the process ends."""
    hub = RelayHub(0)
    conn.send(hub.port)
    conn.close()
    hub.serve_forever()


def _main() -> None:
    """A hub process: prints {"port": N}, serves until its stdin closes (the
    process that started it ended, however it ended)."""
    import json
    import os
    import sys

    hub = RelayHub(0)
    print(json.dumps({"port": hub.port}), flush=True)
    threading.Thread(target=hub.serve_forever, daemon=True).start()
    sys.stdin.read()
    os._exit(0)


if __name__ == "__main__":       # python -m drivers.canopen.udpbus
    _main()
