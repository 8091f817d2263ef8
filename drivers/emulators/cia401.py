"""A CiA 401 I/O node driving a world's gripper, on a python-can bus.

Written from CiA 401 (device profile for generic I/O modules) on CiA 301
(``drivers.canopen.device.Node301``: NMT, SDO, PDO parameters, heartbeat,
boot-up; its docstring names the sections). Object dictionary
``drivers/eds/cia401_io.eds``:

- 0x1000 device type 0x000C0191: profile 401, bits 18/19 = analogue inputs
  and outputs (the node has no digital I/O).
- 0x6411:1 "write analogue output 16-bit" (int16, RPDO1 by default) = the
  opening command; 0x6401:1 "read analogue input 16-bit" (int16, TPDO1 by
  default) = the opening sensor; one count is ``scale`` m (1e-5: 0.01 mm).
- 0x6423 "analogue input global interrupt enable" (default FALSE, as CiA 401
  gives it): only when TRUE is a change of an analogue input an event for an
  event-driven TPDO; 0x6426:1 "analogue input interrupt delta": the change
  (counts) since the last transmitted value that makes an event (0: any
  change). The event timer (0x1800:5) sends it regardless.
- On host silence the node holds its output (CiA 401's analogue output
  error mode 0x6443 is not implemented: holding is what this cell wants,
  see docs/protocols/canopen-gantry.md).

Settings (a node's commissioning): ``event_timer`` ms, ``interrupt_enable``
(0x6423), ``delta`` (0x6426:1), ``heartbeat`` ms. Every output write (RPDO
or SDO to 0x6411:1) is in ``received`` (``output_writes()``), with monotonic
times. Faults for tests: ``silence()``, ``reboot()``.
"""

from __future__ import annotations

import struct
import threading
import time

import canopen

from drivers.canopen import IO_EDS, connect_network
from drivers.canopen.device import Node301, Received
from drivers.emulators.backends import GripperBackend
from drivers.emulators.lifecycle import TickingEmulator

I16 = struct.Struct("<h")
OUTPUT = (0x6411, 1)


class Cia401Node(Node301):
    """The I/O node: analogue out 1 -> world gripper command, analogue in 1 <- sensor."""

    def __init__(self, world: GripperBackend, node_id: int, scale: float, lock,
                 event_timer: int, interrupt_enable: bool, delta: int, heartbeat: int) -> None:
        super().__init__(node_id, str(IO_EDS), "io", lock=lock, logged=frozenset({OUTPUT}))
        self.world, self.scale = world, scale
        self.set_default(0x1800, 5, event_timer)
        self.set_default(0x6423, 0, int(bool(interrupt_enable)))
        self.set_default(0x6426, 1, delta)
        self.set_default(0x1017, 0, heartbeat)

    def sensor(self) -> int:
        with self.world.lock:
            return max(-32768, min(32767, round(self.world.gripper_opening() / self.scale)))

    def app_read(self, index: int, sub: int) -> int | None:
        if (index, sub) == (0x6401, 1):
            return self.sensor()
        return None

    def app_write(self, index: int, sub: int, value: int) -> None:
        if (index, sub) == OUTPUT:
            with self.world.lock:
                self.world.set_gripper_opening(max(0, value) * self.scale)

    def app_event(self, n: int, data: bytes, last: bytes | None) -> bool:
        if not self.value(0x6423):
            return False
        if last is None or len(data) != len(last):
            return True
        off = 0
        for index, sub, bits in self.mapping(0x1A00, n):
            k = bits // 8
            if (index, sub) == (0x6401, 1):
                new, old = I16.unpack(data[off:off + 2])[0], I16.unpack(last[off:off + 2])[0]
                if abs(new - old) >= max(1, self.value(0x6426, 1)):
                    return True
            elif data[off:off + k] != last[off:off + k]:
                return True
            off += k
        return False


class Cia401Gripper(TickingEmulator):
    def __init__(self, world: GripperBackend, channel: str, interface: str = "virtual",
                 node_id: int = 5, scale: float = 1e-5, tick: float = 0.005,
                 event_timer: int = 10, interrupt_enable: bool = False, delta: int = 0,
                 heartbeat: int = 50, **bus_kwargs) -> None:
        self.world, self.channel, self.interface = world, channel, interface
        self.node_id, self.scale, self.tick, self.bus_kwargs = node_id, scale, tick, bus_kwargs
        self._settings = (event_timer, interrupt_enable, delta, heartbeat)
        self.network: canopen.Network | None = None
        self.io: Cia401Node | None = None
        self._mutex = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def silent(self) -> bool:
        return self.io is not None and self.io.silent

    def start(self) -> None:
        self.network = connect_network(interface=self.interface, channel=self.channel,
                                       **self.bus_kwargs)
        self.io = Cia401Node(self.world, self.node_id, self.scale, self._mutex, *self._settings)
        self.io.attach(self.network)
        self.io.boot()
        self._start_ticking("cia401-emulator")

    def silence(self, silent: bool = True) -> None:
        with self._mutex:
            self.io.silent = silent

    def reboot(self) -> None:
        self.io.reset_node()

    def output_writes(self) -> list[Received]:
        """Every write of the analogue output (RPDO or SDO) the node received."""
        with self._mutex:
            return [r for r in self.io.received if (r.index, r.sub) == OUTPUT]

    def _run(self) -> None:
        while not self._stop.wait(self.tick):
            self.io.tick(time.monotonic())
