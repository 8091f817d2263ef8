"""The device side of CiA 301 for one emulated node (used by drivers/emulators).

Follows CiA 301 v4.2.0 (CANopen application layer and communication profile):

- NMT slave (§7.3.2 "NMT state machine"; the services a state allows):
  boot-up into PRE-OPERATIONAL with the boot-up message (0x700 + id, data 0);
  START / STOP / ENTER PRE-OPERATIONAL; RESET NODE (every object back to its
  default, the application reset) and RESET COMMUNICATION (0x1000-0x1FFF
  back to their defaults), each followed by a boot-up message. SDO and PDO
  are not served in STOPPED: an SDO request there gets no answer; PDOs
  only in OPERATIONAL. NMT error control (heartbeat) runs in every state.
- Heartbeat producer (0x1017 "producer heartbeat time", ms; 0 = off) and
  consumer (0x1016:1, node id in bits 16-23, time in ms in bits 0-15;
  monitoring starts with the first heartbeat received from that node;
  a missed one calls ``on_heartbeat_lost``).
- TPDO n (0x1800+n "TPDO communication parameter", 0x1A00+n "TPDO mapping
  parameter"): COB-ID sub 1 with bit 31 = PDO not valid; transmission type
  sub 2: 0 = synchronous acyclic (sent at the SYNC after the data changed),
  1..240 = synchronous cyclic (every n-th SYNC), 254/255 = event-driven (sent
  when the mapped data change, at most once per inhibit time sub 3 in
  100 µs, and at the latest after the event timer sub 5 in ms; 0 = off);
  252/253 (RTR-only) and 241..251 are refused (SDO abort 0x06090030).
- RPDO n (0x1400+n, 0x1600+n): COB-ID valid bit 31; transmission type
  0..240 = the received data take effect at the next SYNC, 254/255 = at
  once. A PDO shorter than its mapping is not processed (EMCY 0x8210).
- PDO mapping (the procedure of the mapping parameter objects): a mapping
  entry (sub 1..8) is writable only while sub 0 is 0, and sub 0 only while
  the PDO is not valid (COB-ID bit 31 set); otherwise abort 0x08000022
  (this emulator's choice among the general abort codes). Sub 0 > 0 is
  checked: an object without PDOMapping is 0x06040041, more than 64 bits
  0x06040042. The CAN-ID bits of a valid PDO cannot change (0x06090030).
- EMCY (0x080 + id) as canopen's producer sends it; not in STOPPED.

The application (a CiA 402 drive, a CiA 401 I/O node) subclasses this and
gives live values (``app_read``), takes writes (``app_write``, may raise
``SdoAbortedError``), resets (``app_reset``) and ticks (``app_tick``).
Every RPDO received and every SDO write to ``logged`` objects is appended to
``received`` as ``Received(t, via, index, sub, value)`` with ``t`` from
``time.monotonic()`` (``via`` = "rpdo" or "sdo"; an RPDO gives one record per
mapped object; at least the latest 100,000 are kept), for tests of what
reached the device.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from dataclasses import dataclass, field

import canopen
from canopen.sdo import SdoAbortedError

log = logging.getLogger("drivers.canopen.device")

NMT_CODES = {"INITIALISING": 0, "STOPPED": 4, "OPERATIONAL": 5, "PRE-OPERATIONAL": 127}
SYNC_COB = 0x080
ABORT_STATE = 0x08000022
ABORT_RANGE = 0x06090030
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
EMCY_PDO_LENGTH = 0x8210
RECEIVED_MAX = 100_000


@dataclass(frozen=True)
class Received:
    """One command that reached the device: monotonic time, path, object, value."""

    t: float
    via: str
    index: int
    sub: int
    value: int


@dataclass
class _Tpdo:
    n: int
    last: bytes | None = None
    last_sent: float = -1e9
    changed: bool = False
    syncs: int = 0


@dataclass
class _Rpdo:
    n: int
    pending: bytes | None = None


@dataclass
class Node301:
    """One CiA 301 node: ``attach(network)`` then ``boot()``; ``tick(now)`` often."""

    node_id: int
    eds: str
    name: str
    lock: threading.RLock = field(default_factory=threading.RLock)
    logged: frozenset[tuple[int, int]] = frozenset()

    def __post_init__(self) -> None:
        self.node = canopen.LocalNode(self.node_id, self.eds)
        self.od = self.node.object_dictionary
        self.network: canopen.Network | None = None
        self.nmt = "INITIALISING"
        self.silent = False
        self.received: list[Received] = []
        self.sdo_aborts: dict[int, int] = {}
        self._via: str | None = None
        self._tpdos = [_Tpdo(n) for n in range(4) if 0x1800 + n in self.od]
        self._rpdos = [_Rpdo(n) for n in range(4) if 0x1400 + n in self.od]
        self._rpdo_subs: dict[int, object] = {}
        self._last_hb = -1e9
        self._host_hb: float | None = None
        self._host_lost = False
        self.node._write_callbacks.clear()      # canopen's own 0x1017 timer is not used
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)

    # -- hooks for the application -----------------------------------------------
    def app_read(self, index: int, sub: int) -> int | None:
        """A live value for ``index:sub`` (None: the stored one)."""
        return None

    def app_write(self, index: int, sub: int, value: int) -> None:
        """A write reached the application (raise SdoAbortedError to refuse)."""

    def app_reset(self) -> None:
        """NMT reset node: the application restarts."""

    def app_tick(self, now: float) -> None:
        """Called from ``tick`` before PDOs are sampled."""

    def on_heartbeat_lost(self, node_id: int, silent: float) -> None:
        """The consumer heartbeat of ``node_id`` was missed."""

    def app_event(self, n: int, data: bytes, last: bytes | None) -> bool:
        """Whether new data of event-driven TPDO ``n`` is an event (the device
        profile's rule; CiA 301's default: any change)."""
        return data != last

    # -- object access --------------------------------------------------------------
    def value(self, index: int, sub: int = 0) -> int:
        """The stored value of an object (written, else its default)."""
        obj = self.od[index]
        if not isinstance(obj, canopen.objectdictionary.ODVariable):
            obj = obj[sub]
        raw = self.node.data_store.get(index, {}).get(sub)
        return int(obj.decode_raw(raw) if raw is not None else obj.default)

    def store(self, index: int, sub: int, value: int) -> None:
        """Set an object's stored value from the device side."""
        obj = self.od[index]
        if not isinstance(obj, canopen.objectdictionary.ODVariable):
            obj = obj[sub]
        self.node.data_store.setdefault(index, {})[sub] = obj.encode_raw(value)

    def set_default(self, index: int, sub: int, value: int) -> None:
        """A factory setting: the value an NMT reset restores."""
        obj = self.od[index]
        if not isinstance(obj, canopen.objectdictionary.ODVariable):
            obj = obj[sub]
        obj.default = value
        self.node.data_store.get(index, {}).pop(sub, None)

    def _on_read(self, index: int, subindex: int, od, **_):
        with self.lock:
            self._maybe_abort(index)
            return self.app_read(index, subindex)

    def _maybe_abort(self, index: int) -> None:
        n = self.sdo_aborts.get(index, 0)
        if n > 0 and self._via is None:
            self.sdo_aborts[index] = n - 1
            raise SdoAbortedError(0x08000020)

    def _on_write(self, index: int, subindex: int, od, data: bytes, **_) -> None:
        with self.lock:
            self._maybe_abort(index)
            value = od.decode_raw(data)
            if not isinstance(value, int):
                return
            if 0x1400 <= index <= 0x1BFF:
                self._check_pdo_write(index, subindex, int(value))
            if (0x1400 <= index <= 0x15FF and subindex == 1) or index == 0x1016:
                self.node.data_store.setdefault(index, {})[subindex] = bytes(data)
                self._resubscribe()
            via = self._via or "sdo"
            if via == "rpdo" or (index, subindex) in self.logged:
                self.received.append(Received(time.monotonic(), via, index, subindex,
                                              int(value)))
                if len(self.received) > 2 * RECEIVED_MAX:     # a long run keeps the latest
                    del self.received[:RECEIVED_MAX]
            self.app_write(index, subindex, int(value))

    # -- PDO parameter rules (CiA 301, the PDO parameter objects) -------------------
    def _check_pdo_write(self, index: int, sub: int, value: int) -> None:
        base = index & 0xFF00
        n = index & 0xFF
        comm = {0x1400: 0x1400, 0x1600: 0x1400, 0x1800: 0x1800, 0x1A00: 0x1800}[base] + n
        valid = not self.value(comm, 1) & 0x80000000
        if base in (0x1400, 0x1800):
            if sub == 1 and valid and not value & 0x80000000 and \
                    (value & 0x7FF) != (self.value(comm, 1) & 0x7FF):
                raise SdoAbortedError(ABORT_RANGE)
            if sub == 2 and (241 <= value <= 253):
                raise SdoAbortedError(ABORT_RANGE)
            if sub == 3 and valid and base == 0x1800:
                raise SdoAbortedError(ABORT_STATE)
            return
        if sub == 0:
            if valid:
                raise SdoAbortedError(ABORT_STATE)
            bits = 0
            for k in range(1, value + 1):
                entry = self.value(index, k)
                obj = self._mapped(entry)
                if obj is None:
                    raise SdoAbortedError(ABORT_NOT_MAPPABLE)
                bits += entry & 0xFF
            if bits > 64:
                raise SdoAbortedError(ABORT_PDO_LENGTH)
        elif self.value(index, 0) != 0:
            raise SdoAbortedError(ABORT_STATE)
        elif self._mapped(value) is None:
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)

    def _mapped(self, entry: int):
        index, sub, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        try:
            obj = self.od[index]
            if not isinstance(obj, canopen.objectdictionary.ODVariable):
                obj = obj[sub]
        except KeyError:
            return None
        if not obj.pdo_mappable or len(obj) != bits:
            return None
        return obj

    def mapping(self, base: int, n: int) -> list[tuple[int, int, int]]:
        """(index, sub, bits) mapped in PDO mapping object ``base + n``."""
        out = []
        for k in range(1, self.value(base + n, 0) + 1):
            e = self.value(base + n, k)
            out.append((e >> 16, (e >> 8) & 0xFF, e & 0xFF))
        return out

    # -- life cycle -----------------------------------------------------------------
    def attach(self, network: canopen.Network) -> None:
        self.network = network
        network.add_node(self.node)
        network.unsubscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)
        network.unsubscribe(0, self.node.nmt.on_command)
        network.subscribe(self.node.sdo.rx_cobid, self._on_sdo)
        network.subscribe(0, self._on_nmt)
        network.subscribe(SYNC_COB, self._on_sync)
        self._resubscribe()

    def detach(self) -> None:
        net, self.network = self.network, None
        if net is None:
            return
        for cob, cb in self._rpdo_subs.items():
            net.unsubscribe(cob, cb)
        net.unsubscribe(self.node.sdo.rx_cobid, self._on_sdo)
        net.unsubscribe(0, self._on_nmt)
        net.unsubscribe(SYNC_COB, self._on_sync)
        if self._host_cob is not None:
            net.unsubscribe(self._host_cob, self._on_host_hb)

    _host_cob: int | None = None

    def _resubscribe(self) -> None:
        net = self.network
        if net is None:
            return
        for cob, cb in self._rpdo_subs.items():
            net.unsubscribe(cob, cb)
        self._rpdo_subs = {}
        for r in self._rpdos:
            cob = self.value(0x1400 + r.n, 1) & 0x7FF
            cb = self._rpdo_handler(r)
            net.subscribe(cob, cb)
            self._rpdo_subs[cob] = cb
        if self._host_cob is not None:
            net.unsubscribe(self._host_cob, self._on_host_hb)
            self._host_cob = None
        if 0x1016 in self.od:
            host = (self.value(0x1016, 1) >> 16) & 0x7F
            if host:
                self._host_cob = 0x700 + host
                net.subscribe(self._host_cob, self._on_host_hb)

    def boot(self) -> None:
        """Power-up (or a reset): boot-up message, then PRE-OPERATIONAL."""
        with self.lock:
            self.nmt = "PRE-OPERATIONAL"
            self._host_hb, self._host_lost = None, False
            for t in self._tpdos:
                t.last, t.changed, t.syncs = None, False, 0
            for r in self._rpdos:
                r.pending = None
            self._resubscribe()
            self._send(0x700 + self.node_id, b"\x00")
            self._last_hb = time.monotonic()

    def reset_node(self) -> None:
        """NMT reset node: every object to its default, the application restarts."""
        with self.lock:
            self.node.data_store.clear()
            self.app_reset()
        self.boot()

    def reset_communication(self) -> None:
        with self.lock:
            for index in [i for i in self.node.data_store if 0x1000 <= i <= 0x1FFF]:
                del self.node.data_store[index]
        self.boot()

    def _send(self, cob: int, data: bytes) -> None:
        if self.network is not None and not self.silent:
            try:
                self.network.send_message(cob, data)
            except Exception as e:   # a bus that went away: the node goes on
                log.debug("%s: send 0x%03X failed: %s", self.name, cob, e)

    def emcy(self, code: int, register: int = 0x01) -> None:
        if self.nmt != "STOPPED" and not self.silent:
            self.store(0x1001, 0, register)
            self._send(0x080 + self.node_id, struct.pack("<HB5x", code, register))

    # -- receive (notifier thread) ------------------------------------------------------
    def _on_nmt(self, can_id: int, data: bytes, ts: float) -> None:
        if len(data) < 2 or data[1] not in (0, self.node_id):
            return
        cmd = data[0]
        if cmd == 0x81:
            self.reset_node()
        elif cmd == 0x82:
            self.reset_communication()
        with self.lock:
            new = {0x01: "OPERATIONAL", 0x02: "STOPPED", 0x80: "PRE-OPERATIONAL"}.get(cmd)
            if new is not None:
                self.nmt = new

    def _on_sdo(self, can_id: int, data: bytes, ts: float) -> None:
        if self.silent or self.nmt in ("STOPPED", "INITIALISING"):
            return          # CiA 301 §7.3.2: no SDO service in STOPPED
        self.node.sdo.on_request(can_id, data, ts)

    def _on_host_hb(self, can_id: int, data: bytes, ts: float) -> None:
        with self.lock:
            self._host_hb = time.monotonic()
            self._host_lost = False

    def _on_sync(self, can_id: int, data: bytes, ts: float) -> None:
        if can_id != SYNC_COB:
            return
        with self.lock:
            if self.nmt != "OPERATIONAL" or self.silent:
                return
            for r in self._rpdos:
                if r.pending is not None:
                    data_, r.pending = r.pending, None
                    self._apply_rpdo(r, data_)
            now = time.monotonic()
            self.app_tick(now)
            for t in self._tpdos:
                tt = self.value(0x1800 + t.n, 2)
                if self.value(0x1800 + t.n, 1) & 0x80000000 or tt > 240:
                    continue
                data_ = self._tpdo_data(t)
                if tt == 0:
                    if data_ != t.last:
                        self._send_tpdo(t, data_, now)
                else:
                    t.syncs += 1
                    if t.syncs >= tt:
                        t.syncs = 0
                        self._send_tpdo(t, data_, now)

    def _rpdo_handler(self, r: _Rpdo):
        def on_rpdo(can_id: int, data: bytes, ts: float) -> None:
            with self.lock:
                if self.nmt != "OPERATIONAL" or self.silent:
                    return
                if self.value(0x1400 + r.n, 1) & 0x80000000:
                    return
                bits = sum(b for _, _, b in self.mapping(0x1600, r.n))
                if len(data) * 8 < bits:
                    log.warning("%s: RPDO%d of %d bytes, mapping needs %d bits", self.name,
                                r.n + 1, len(data), bits)
                    self.emcy(EMCY_PDO_LENGTH)
                    return
                if self.value(0x1400 + r.n, 2) <= 240:
                    r.pending = bytes(data)          # takes effect at the next SYNC
                else:
                    self._apply_rpdo(r, bytes(data))
        return on_rpdo

    def _apply_rpdo(self, r: _Rpdo, data: bytes) -> None:
        entries, off = [], 0
        for index, sub, bits in self.mapping(0x1600, r.n):
            entries.append((index, sub, data[off:off + bits // 8]))
            off += bits // 8
        for index, sub, raw in entries:     # the whole PDO is there before it acts
            self.node.data_store.setdefault(index, {})[sub] = raw
        self._via = "rpdo"
        try:
            for index, sub, raw in entries:
                try:
                    self.node.set_data(index, sub, raw)
                except SdoAbortedError as e:
                    log.warning("%s: RPDO value for 0x%04X:%d refused (0x%08X)", self.name,
                                index, sub, e.code)
        finally:
            self._via = None
        self.sample_tpdos(time.monotonic())

    # -- transmit (tick thread and after commands) ---------------------------------------
    def _tpdo_data(self, t: _Tpdo) -> bytes:
        out = b""
        self._via = "tpdo"
        try:
            for index, sub, _bits in self.mapping(0x1A00, t.n):
                out += self.node.get_data(index, sub)
        finally:
            self._via = None
        return out

    def _send_tpdo(self, t: _Tpdo, data: bytes, now: float) -> None:
        t.last, t.last_sent, t.changed = data, now, False
        self._send(self.value(0x1800 + t.n, 1) & 0x7FF, data)

    def sample_tpdos(self, now: float) -> None:
        """Send the event-driven TPDOs whose data changed or whose timer ran out."""
        if self.nmt != "OPERATIONAL" or self.silent:
            return
        for t in self._tpdos:
            cob = self.value(0x1800 + t.n, 1)
            if cob & 0x80000000 or self.value(0x1800 + t.n, 2) < 254:
                continue
            data = self._tpdo_data(t)
            if t.last is not None and data != t.last and self.app_event(t.n, data, t.last):
                t.changed = True
            inhibit = self.value(0x1800 + t.n, 3) * 1e-4
            timer = self.value(0x1800 + t.n, 5) * 1e-3
            if now - t.last_sent < inhibit:
                continue
            if t.changed or t.last is None or (timer and now - t.last_sent >= timer):
                self._send_tpdo(t, data, now)

    def tick(self, now: float) -> None:
        with self.lock:
            self.app_tick(now)
            if self.silent:
                return
            self.sample_tpdos(now)
            period = self.value(0x1017) / 1e3 if 0x1017 in self.od else 0.0
            if period and now - self._last_hb >= period:
                self._last_hb = now
                self._send(0x700 + self.node_id, bytes([NMT_CODES[self.nmt]]))
            if 0x1016 in self.od and self._host_hb is not None and not self._host_lost:
                ms = self.value(0x1016, 1) & 0xFFFF
                if ms and now - self._host_hb > ms / 1e3:
                    self._host_lost = True
                    self.on_heartbeat_lost((self.value(0x1016, 1) >> 16) & 0x7F,
                                           now - self._host_hb)
