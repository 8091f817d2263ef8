"""A CiA 401 I/O node driving a world's gripper, on a python-can bus.

Object dictionary ``drivers/eds/cia401_io.eds``. Analog output 1
(0x6411:1, int16, RPDO1) is the opening command, analog input 1
(0x6401:1, int16, TPDO1 every tick) the opening sensor; one count is
``scale`` m (1e-5: 0.01 mm). Heartbeat per 0x1017. On host silence the
node keeps its output (it does not drop what the gripper holds: that is
the cell's choice, see docs/protocols/canopen-gantry.md). Faults for tests:
``silence()``.
"""

from __future__ import annotations

import struct
import threading
import time

import canopen

from drivers.canopen import HEARTBEAT, IO_EDS, RPDO1, TPDO1
from drivers.emulators.backends import GripperBackend
from drivers.emulators.lifecycle import TickingEmulator

I16 = struct.Struct("<h")


class Cia401Gripper(TickingEmulator):
    def __init__(self, world: GripperBackend, channel: str, interface: str = "virtual",
                 node_id: int = 5, scale: float = 1e-5, tick: float = 0.01, **bus_kwargs) -> None:
        self.world, self.channel, self.interface = world, channel, interface
        self.node_id, self.scale, self.tick, self.bus_kwargs = node_id, scale, tick, bus_kwargs
        self.silent = False
        self.network: canopen.Network | None = None
        self.node: canopen.LocalNode | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_hb = 0.0

    def start(self) -> None:
        self.network = canopen.Network()
        self.network.connect(interface=self.interface, channel=self.channel, **self.bus_kwargs)
        self.node = canopen.LocalNode(self.node_id, str(IO_EDS))
        self.network.add_node(self.node)
        self.node._write_callbacks.remove(self.node.nmt.on_write)
        self.node.add_write_callback(self._on_sdo_write)
        self.node.add_read_callback(self._on_sdo_read)
        self.network.subscribe(RPDO1 + self.node_id, self._on_rpdo)
        self.node.nmt.state = "PRE-OPERATIONAL"
        self.node.nmt.stop_heartbeat()
        self.network.send_message(HEARTBEAT + self.node_id, bytes([0]))
        self._start_ticking("cia401-emulator")

    def silence(self, silent: bool = True) -> None:
        self.silent = silent

    def _command(self, counts: int) -> None:
        with self.world.lock:
            self.world.set_gripper_opening(max(0, counts) * self.scale)

    def _on_rpdo(self, can_id: int, data: bytes, ts: float) -> None:
        if len(data) == 2 and not self.silent and self.node.nmt.state == "OPERATIONAL":
            self._command(I16.unpack(bytes(data))[0])

    def _on_sdo_write(self, index: int, subindex: int, od, data: bytes, **_) -> None:
        if index == 0x6411 and subindex == 1:
            self._command(int(od.decode_raw(data)))

    def _sensor(self) -> int:
        with self.world.lock:
            return max(-32768, min(32767, round(self.world.gripper_opening() / self.scale)))

    def _on_sdo_read(self, index: int, subindex: int, od, **_):
        if index == 0x6401 and subindex == 1:
            return self._sensor()
        return None

    def _run(self) -> None:
        while not self._stop.wait(self.tick):
            net = self.network
            if net is None or self.silent:
                continue
            now = time.monotonic()
            if self.node.nmt.state == "OPERATIONAL":
                net.send_message(TPDO1 + self.node_id, I16.pack(self._sensor()))
            raw = self.node.data_store.get(0x1017, {}).get(0)
            period = (int.from_bytes(raw, "little") if raw else 50) / 1e3
            if now - self._last_hb >= period:
                self._last_hb = now
                code = 5 if self.node.nmt.state == "OPERATIONAL" else 127
                net.send_message(HEARTBEAT + self.node_id, bytes([code]))
