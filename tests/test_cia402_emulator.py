"""The CiA 402 drive emulator against the specifications, driven by canopen's own
host side (RemoteNode, BaseNode402) on a virtual bus: CiA 301 communication
(PDO parameters, SYNC, mapping rules, NMT states and resets) and CiA 402
behaviour (homing methods, profile position, quick stop, halt, modes)."""

from __future__ import annotations

import itertools
import threading
import time

import can
import canopen
import pytest
from canopen.sdo import SdoAbortedError, SdoCommunicationError
from realtime import running

from drivers.canopen import AXIS_EDS, cia402
from drivers.emulators.cia402 import Cia402Gantry, DriveSettings
from drivers.emulators.standin import KinematicCell

pytestmark = pytest.mark.timeout(60)
_channels = itertools.count()
SCALE = 1e-5
ENABLE, NSP, IMMEDIATE, RELATIVE, HALT = 0x0F, 0x10, 0x20, 0x40, 0x100


class Host:
    """A canopen host on the drive's bus that records every frame of node 1."""

    def __init__(self, channel: str) -> None:
        self.net = canopen.Network().connect(interface="virtual", channel=channel)
        self.node = canopen.BaseNode402(1, str(AXIS_EDS))
        self.net.add_node(self.node)
        self.node.sdo.RESPONSE_TIMEOUT = 0.2
        self.frames: list[tuple[float, int, bytes]] = []
        self._lock = threading.Lock()
        self.net.notifier.add_listener(self._on)

    def _on(self, msg: can.Message) -> None:
        with self._lock:
            self.frames.append((time.monotonic(), msg.arbitration_id, bytes(msg.data)))

    def seen(self, cob: int, since: float = 0.0) -> list[tuple[float, bytes]]:
        with self._lock:
            return [(t, d) for t, c, d in self.frames if c == cob and t >= since]

    def sdo(self, index: int, sub: int | None = None):
        obj = self.node.sdo[index]
        return obj if sub is None else obj[sub]

    def rpdo(self, cw: int, target: int = 0) -> None:
        self.net.send_message(0x201, cw.to_bytes(2, "little") + target.to_bytes(4, "little",
                                                                                signed=True))

    def enable(self) -> None:
        self.node.nmt.send_command(0x01)
        for cw in (0x06, 0x07, 0x0F):
            self.rpdo(cw, self.sdo(0x6064).raw)
            time.sleep(0.02)
        assert cia402.state_of(self.sdo(0x6041).raw) == cia402.OPERATION_ENABLED

    def close(self) -> None:
        self.net.disconnect()


@pytest.fixture
def cell():
    world = KinematicCell()
    world.gantry.position.update({"x": 0.4})
    with running(world):
        yield world


@pytest.fixture
def make(cell):
    made = []

    def start(settings: DriveSettings | None = None, nodes=None):
        ch = f"zp-emu-{next(_channels)}-{id(object())}"
        emu = Cia402Gantry(cell, channel=ch, nodes=nodes or {"x": 1},
                           settings=settings or DriveSettings())
        emu.start()
        host = Host(ch)
        made.append((emu, host))
        return emu, host
    yield start
    for emu, host in made:
        host.close()
        emu.stop()


def wait_for(pred, timeout: float = 5.0) -> None:
    t0 = time.monotonic()
    while not pred():
        assert time.monotonic() - t0 < timeout, "condition not met in time"
        time.sleep(0.005)


def x(cell) -> float:
    with cell.lock:
        return cell.gantry.position["x"]


def vx(cell) -> float:
    with cell.lock:
        return cell.gantry.axis_velocity("x")


# -- CiA 301: PDO communication ------------------------------------------------------

def test_event_timer_sends_periodically_and_zero_sends_on_change_only(make):
    _emu, host = make(DriveSettings(event_timer=10))
    host.node.nmt.send_command(0x01)
    time.sleep(0.5)
    n = len(host.seen(0x181))
    assert 35 <= n <= 60                        # ~100 per second while nothing changes
    _emu2, host2 = make(DriveSettings(event_timer=0))
    host2.node.nmt.send_command(0x01)
    time.sleep(0.3)
    t0 = time.monotonic()
    time.sleep(0.3)
    assert host2.seen(0x181, t0) == []          # nothing changes: nothing is sent
    host2.rpdo(0x06)                             # shutdown: the statusword changes
    time.sleep(0.05)
    got = host2.seen(0x181, t0)
    assert len(got) == 1 and cia402.state_of(int.from_bytes(got[0][1][:2], "little")) == \
        cia402.READY_TO_SWITCH_ON


def test_inhibit_time_limits_the_rate_of_changes(make, cell):
    _emu, host = make(DriveSettings(event_timer=0, inhibit=500))        # 50 ms
    enable_pp(host)
    t0 = time.monotonic()
    host.rpdo(ENABLE | NSP | IMMEDIATE, round(1.2 / SCALE))          # a move: changes
    time.sleep(0.5)
    times = [t for t, _ in host.seen(0x181, t0)]
    assert len(times) >= 5
    gaps = [b - a for a, b in itertools.pairwise(times)]
    assert min(gaps) >= 0.045                   # never closer than the inhibit time


def test_cob_id_invalid_bit_silences_the_tpdo(make):
    _emu, host = make(DriveSettings(event_timer=10))
    host.sdo(0x1800, 1).raw = 0x80000181
    host.node.nmt.send_command(0x01)
    t0 = time.monotonic()
    time.sleep(0.2)
    assert host.seen(0x181, t0) == []


def test_synchronous_tpdo_every_nth_sync_and_rpdo_applied_at_sync(make):
    _emu, host = make()
    host.sdo(0x1800, 1).raw = 0x80000181
    host.sdo(0x1800, 2).raw = 2                  # every 2nd SYNC
    host.sdo(0x1800, 1).raw = 0x181
    host.sdo(0x1400, 2).raw = 1                  # RPDO data take effect at the SYNC
    host.node.nmt.send_command(0x01)
    t0 = time.monotonic()
    time.sleep(0.1)
    assert host.seen(0x181, t0) == []
    for _ in range(6):
        host.net.send_message(0x080, b"")
        time.sleep(0.01)
    assert len(host.seen(0x181, t0)) == 3
    host.rpdo(0x06)
    time.sleep(0.05)
    assert cia402.state_of(host.sdo(0x6041).raw) == cia402.SWITCH_ON_DISABLED   # not yet
    host.net.send_message(0x080, b"")
    time.sleep(0.02)
    assert cia402.state_of(host.sdo(0x6041).raw) == cia402.READY_TO_SWITCH_ON


def test_rpdo_cob_id_invalid_is_ignored_and_a_short_rpdo_is_an_emcy(make):
    _emu, host = make()
    host.sdo(0x1400, 1).raw = 0x80000201              # RPDO1 not valid
    host.node.nmt.send_command(0x01)
    time.sleep(0.02)
    host.rpdo(0x06)
    time.sleep(0.03)
    assert cia402.state_of(host.sdo(0x6041).raw) == cia402.SWITCH_ON_DISABLED
    host.sdo(0x1400, 1).raw = 0x201                   # valid again
    t0 = time.monotonic()
    host.net.send_message(0x201, b"\x06\x00\x00")      # 3 bytes for a 6-byte mapping
    time.sleep(0.03)
    assert cia402.state_of(host.sdo(0x6041).raw) == cia402.SWITCH_ON_DISABLED
    emcy = host.seen(0x081, t0)
    assert len(emcy) == 1 and int.from_bytes(emcy[0][1][:2], "little") == 0x8210
    host.rpdo(0x06)
    time.sleep(0.03)
    assert cia402.state_of(host.sdo(0x6041).raw) == cia402.READY_TO_SWITCH_ON


def test_mapping_rules_and_a_remapped_tpdo(make):
    _emu, host = make(DriveSettings(event_timer=10))
    with pytest.raises(SdoAbortedError) as e:      # mapping in use: sub 0 must be 0 first
        host.sdo(0x1A00, 1).raw = 0x60610008
    assert e.value.code == 0x08000022
    with pytest.raises(SdoAbortedError) as e:      # count while the PDO is valid
        host.sdo(0x1A00, 0).raw = 0
    assert e.value.code == 0x08000022
    host.sdo(0x1800, 1).raw = 0x80000181
    host.sdo(0x1A00, 0).raw = 0
    with pytest.raises(SdoAbortedError) as e:      # 0x6065 has PDOMapping=0
        host.sdo(0x1A00, 1).raw = 0x60650020
    assert e.value.code == 0x06040041
    host.sdo(0x1A00, 1).raw = 0x60410010
    host.sdo(0x1A00, 2).raw = 0x60610008           # statusword + mode display
    host.sdo(0x1A00, 0).raw = 2
    host.sdo(0x1800, 1).raw = 0x181
    host.sdo(0x6060).raw = 6
    host.node.nmt.send_command(0x01)
    time.sleep(0.05)
    data = host.seen(0x181)[-1][1]
    assert len(data) == 3 and data[2] == 6
    with pytest.raises(SdoAbortedError) as e:      # RTR-only types are not supported
        host.sdo(0x1800, 2).raw = 253
    assert e.value.code == 0x06090030


# -- CiA 301: NMT ---------------------------------------------------------------------

def test_no_sdo_in_stopped_and_pdos_only_in_operational(make):
    _emu, host = make()
    assert host.sdo(0x1000).raw == 0x00020192
    host.node.nmt.send_command(0x02)                # stop
    time.sleep(0.02)
    with pytest.raises(SdoCommunicationError):
        _ = host.sdo(0x1000).raw
    host.rpdo(0x06)
    time.sleep(0.02)
    host.node.nmt.send_command(0x80)                # pre-operational: SDO again, no PDO
    time.sleep(0.02)
    assert cia402.state_of(host.sdo(0x6041).raw) == cia402.SWITCH_ON_DISABLED
    hb = host.seen(0x701)
    assert 4 in {d[0] for _, d in hb}                # heartbeat goes on in STOPPED


@pytest.mark.parametrize("command", [0x81, 0x82])
def test_nmt_reset_sends_boot_up_and_restores_defaults(make, command):
    _emu, host = make()
    host.sdo(0x1017).raw = 20
    host.sdo(0x6081).raw = 12345
    t0 = time.monotonic()
    host.node.nmt.send_command(command)
    time.sleep(0.05)
    assert (t0 < host.seen(0x701, t0)[0][0]) and host.seen(0x701, t0)[0][1] == b"\x00"
    assert host.sdo(0x1017).raw == 50                # communication objects: defaults
    app = host.sdo(0x6081).raw
    assert app == (100000 if command == 0x81 else 12345)   # reset node: every object


# -- CiA 402 -------------------------------------------------------------------------

def test_supported_modes_and_an_unsupported_mode_refused(make):
    _emu, host = make()
    assert host.sdo(0x6502).raw == 0x21
    with pytest.raises(SdoAbortedError) as e:
        host.sdo(0x6060).raw = 3                     # profile velocity: not supported
    assert e.value.code == 0x06090030
    with pytest.raises(SdoAbortedError):
        host.sdo(0x6098).raw = 1                     # a homing method it does not have
    host.sdo(0x6060).raw = 6
    assert host.sdo(0x6061).raw == 6


def test_canopen_base_node402_helpers_work_against_the_eds(make, cell):
    _emu, host = make(DriveSettings(homing_method=37, home_offset=500))
    node = host.node
    node.nmt.state = "PRE-OPERATIONAL"
    node.setup_402_state_machine()
    assert [v.index for v in node.tpdo[1]] == [0x6041, 0x6064]
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    assert node.is_op_mode_supported("PROFILED POSITION")
    assert node.is_op_mode_supported("HOMING")
    assert not node.is_op_mode_supported("CYCLIC SYNCHRONOUS POSITION")
    node.state = "OPERATION ENABLED"
    assert node.state == "OPERATION ENABLED"
    assert node.homing(timeout=3) and node.is_homed()
    assert node.sdo[0x6064].raw == 500
    node.op_mode = "PROFILED POSITION"
    node.rpdo_pointers[0x607A].raw = 20500           # 0.2 m from home
    node.controlword = 0x2F                          # homing() left bit 4 set: drop it
    node.controlword = 0x3F
    # check_statusword reads it by SDO (the TPDO is event-driven, not periodic)
    wait_for(lambda: node.check_statusword() & cia402.SW_SET_POINT_ACK)
    node.controlword = 0x2F
    wait_for(lambda: node.check_statusword() & cia402.SW_TARGET_REACHED)
    assert x(cell) == pytest.approx(0.6, abs=1e-4)


@pytest.mark.parametrize("method", [35, 37])
def test_homing_on_the_current_position_moves_nothing(make, cell, method):
    _emu, host = make(DriveSettings(homing_method=method))
    host.sdo(0x607C).raw = -4321
    host.enable()
    host.sdo(0x6060).raw = 6
    host.rpdo(ENABLE)
    host.rpdo(ENABLE | NSP)
    time.sleep(0.05)
    sw = host.sdo(0x6041).raw
    assert sw & cia402.SW_HOMING_ATTAINED and sw & cia402.SW_TARGET_REACHED
    assert host.sdo(0x6064).raw == -4321
    assert x(cell) == 0.4


@pytest.mark.parametrize("method, start", [(19, 0.4), (19, 0.7), (20, 0.4), (20, 0.7)])
def test_homing_on_the_home_switch(make, cell, method, start):
    with cell.lock:
        cell.gantry.position["x"] = start
    _emu, host = make(DriveSettings(homing_method=method, home_switch=0.55))
    fast, slow = 0.3, 0.02
    host.sdo(0x6099, 1).raw = round(fast / SCALE)
    host.sdo(0x6099, 2).raw = round(slow / SCALE)
    host.sdo(0x609A).raw = round(5.0 / SCALE)
    host.sdo(0x607C).raw = 1000
    host.enable()
    host.sdo(0x6060).raw = 6
    host.rpdo(ENABLE)
    host.rpdo(ENABLE | NSP)
    speeds = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < 10:
        speeds.append(abs(vx(cell)))
        sw = host.sdo(0x6041).raw
        if sw & cia402.SW_HOMING_ATTAINED and sw & cia402.SW_TARGET_REACHED:
            break
        time.sleep(0.005)
    assert sw & cia402.SW_HOMING_ATTAINED and not sw & cia402.SW_HOMING_ERROR
    assert x(cell) == pytest.approx(0.55, abs=1.5e-3)        # at the switch edge
    pos = host.sdo(0x6064).raw
    assert (pos - 1000) * SCALE == pytest.approx(x(cell) - 0.55, abs=2e-4)
    assert max(speeds) == pytest.approx(fast if (method == 19) == (start < 0.55) else slow,
                                        rel=0.05)
    tail = speeds[-5:]                                         # the last leg is slow
    assert max(tail) <= slow * 1.05


def test_homing_without_a_switch_in_range_is_a_homing_error(make, cell):
    _emu, host = make(DriveSettings(homing_method=19, home_switch=5.0, home_search=0.05))
    host.sdo(0x6099, 1).raw = round(0.2 / SCALE)
    host.enable()
    host.sdo(0x6060).raw = 6
    host.rpdo(ENABLE)
    host.rpdo(ENABLE | NSP)
    wait_for(lambda: host.sdo(0x6041).raw & cia402.SW_HOMING_ERROR)
    assert not host.sdo(0x6041).raw & cia402.SW_HOMING_ATTAINED


def enable_pp(host, v=1.0, a=5.0, d=5.0):
    host.enable()
    host.sdo(0x6060).raw = 1
    host.sdo(0x6081).raw = round(v / SCALE)
    host.sdo(0x6083).raw = round(a / SCALE)
    host.sdo(0x6084).raw = round(d / SCALE)


def test_each_axis_moves_on_its_own_profile(make, cell):
    _emu, host = make(nodes={"x": 1, "y": 2})
    host2 = canopen.RemoteNode(2, str(AXIS_EDS))
    host.net.add_node(host2)
    enable_pp(host, v=1.0)
    host2.nmt.send_command(0x01)
    for cw in (0x06, 0x07, 0x0F):
        host.net.send_message(0x202, cw.to_bytes(2, "little") + (0).to_bytes(4, "little"))
        time.sleep(0.02)
    host2.sdo[0x6060].raw = 1
    host2.sdo[0x6081].raw = round(0.25 / SCALE)                # y four times slower
    start_x = host.sdo(0x6064).raw
    start_y = host2.sdo[0x6064].raw
    t0 = time.monotonic()
    host.rpdo(ENABLE | NSP | IMMEDIATE, start_x + round(0.5 / SCALE))
    host.net.send_message(0x202, (ENABLE | NSP | IMMEDIATE).to_bytes(2, "little")
                          + (start_y + round(0.5 / SCALE)).to_bytes(4, "little", signed=True))
    done = {}
    while len(done) < 2 and time.monotonic() - t0 < 5:
        with cell.lock:
            for ax in ("x", "y"):
                if ax not in done and not cell.gantry.axis_moving(ax) and \
                        time.monotonic() - t0 > 0.05:
                    done[ax] = time.monotonic() - t0
        time.sleep(0.005)
    assert done["x"] == pytest.approx(0.5 / 1.0 + 1.0 / 5.0, abs=0.05)   # d/v + v/a
    assert done["y"] == pytest.approx(0.5 / 0.25 + 0.25 / 5.0, abs=0.08)


def test_buffered_and_relative_set_points(make, cell):
    _emu, host = make()
    enable_pp(host, v=1.0)
    p0 = host.sdo(0x6064).raw
    host.rpdo(ENABLE | NSP, p0 + round(0.3 / SCALE))           # bit 5 = 0: a set of set-points
    time.sleep(0.02)
    host.rpdo(ENABLE)
    time.sleep(0.02)
    host.rpdo(ENABLE | NSP | RELATIVE, round(0.2 / SCALE))     # relative to the last target
    time.sleep(0.02)
    assert host.sdo(0x6041).raw & cia402.SW_SET_POINT_ACK      # buffered: the buffer is full
    host.rpdo(ENABLE | RELATIVE, round(0.2 / SCALE))
    peak = 0.0
    t0 = time.monotonic()
    while time.monotonic() - t0 < 3:
        peak = max(peak, x(cell))
        if host.sdo(0x6041).raw & cia402.SW_TARGET_REACHED and x(cell) > 0.85:
            break
        time.sleep(0.005)
    assert x(cell) == pytest.approx(0.4 + 0.5, abs=1e-4)       # 0.3 then 0.2 more
    assert peak <= 0.9 + 1e-6
    # change immediately: a new target replaces the move in progress
    host.rpdo(ENABLE | IMMEDIATE, p0)
    host.rpdo(ENABLE | NSP | IMMEDIATE, p0)
    time.sleep(0.15)
    host.rpdo(ENABLE | IMMEDIATE, p0)
    host.rpdo(ENABLE | NSP | IMMEDIATE, p0 + round(0.8 / SCALE))
    wait_for(lambda: x(cell) > 1.19 and host.sdo(0x6041).raw & cia402.SW_TARGET_REACHED)
    assert x(cell) == pytest.approx(1.2, abs=1e-4)


def cruise(host, cell, target_m=1.5):
    host.rpdo(ENABLE | NSP | IMMEDIATE, host.sdo(0x6064).raw + round(target_m / SCALE))
    wait_for(lambda: abs(vx(cell)) >= 0.99)
    return x(cell), vx(cell)


@pytest.mark.parametrize("option, ramp, end_state", [
    (1, 0x6084, cia402.SWITCH_ON_DISABLED), (2, 0x6085, cia402.SWITCH_ON_DISABLED),
    (5, 0x6084, cia402.QUICK_STOP_ACTIVE), (6, 0x6085, cia402.QUICK_STOP_ACTIVE)])
def test_quick_stop_option_codes(make, cell, option, ramp, end_state):
    _emu, host = make(DriveSettings(quick_stop_option=option))
    enable_pp(host, v=1.0, a=10.0, d=4.0)
    host.sdo(0x6085).raw = round(20.0 / SCALE)
    x0, v = cruise(host, cell)
    host.rpdo(0x0B)                                  # quick stop (bit 2 = 0)
    wait_for(lambda: vx(cell) == 0.0)
    dec = {0x6084: 4.0, 0x6085: 20.0}[ramp]
    assert x(cell) - x0 == pytest.approx(v * v / (2 * dec), rel=0.15, abs=0.01)
    time.sleep(0.03)
    assert cia402.state_of(host.sdo(0x6041).raw) == end_state
    if end_state == cia402.QUICK_STOP_ACTIVE:        # transition 16: back to operation
        host.rpdo(ENABLE)
        time.sleep(0.02)
        assert cia402.state_of(host.sdo(0x6041).raw) == cia402.OPERATION_ENABLED


def test_quick_stop_option_code_the_drive_does_not_have_is_refused(make):
    _emu, host = make()
    with pytest.raises(SdoAbortedError) as e:
        host.sdo(0x605A).raw = 0
    assert e.value.code == 0x06090030


@pytest.mark.parametrize("option, dec", [(1, 4.0), (2, 20.0)])
def test_halt_option_codes_and_resume(make, cell, option, dec):
    _emu, host = make(DriveSettings(halt_option=option))
    enable_pp(host, v=1.0, a=10.0, d=4.0)
    host.sdo(0x6085).raw = round(20.0 / SCALE)
    x0, v = cruise(host, cell)
    host.rpdo(ENABLE | IMMEDIATE | HALT)
    wait_for(lambda: vx(cell) == 0.0)
    assert x(cell) - x0 == pytest.approx(v * v / (2 * dec), rel=0.15, abs=0.01)
    time.sleep(0.02)
    sw = host.sdo(0x6041).raw
    assert sw & cia402.SW_TARGET_REACHED                     # halted and standing
    assert cia402.state_of(sw) == cia402.OPERATION_ENABLED
    host.rpdo(ENABLE | IMMEDIATE)                            # halt released: it goes on
    wait_for(lambda: x(cell) > 1.89 and host.sdo(0x6041).raw & cia402.SW_TARGET_REACHED)
    assert x(cell) == pytest.approx(0.4 + 1.5, abs=1e-4)


def test_motion_commands_are_recorded_at_the_drive(make):
    emu, host = make()
    t0 = time.monotonic()
    host.sdo(0x607A).raw = 77
    host.sdo(0x6081).raw = 5000                      # not a motion command
    host.node.nmt.send_command(0x01)
    time.sleep(0.02)
    host.rpdo(0x06, 88)
    time.sleep(0.02)
    rec = emu.motion_commands("x")
    assert [(r.via, r.index, r.value) for r in rec] == [
        ("sdo", 0x607A, 77), ("rpdo", 0x6040, 0x06), ("rpdo", 0x607A, 88)]
    assert all(t0 <= r.t <= time.monotonic() for r in rec)
    assert rec == sorted(rec, key=lambda r: r.t)
