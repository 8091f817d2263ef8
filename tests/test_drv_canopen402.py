"""CANopen CiA 402 gantry driver against emulated drives on a virtual bus,
in each of the drives' TPDO settings (event timer 10 ms; on change only)."""

from __future__ import annotations

import asyncio
import itertools
import math
import threading
import time

import pytest
from realtime import aio, running

from drivers.canopen import cia402
from drivers.emulators.cia402 import Cia402Gantry, DriveSettings
from drivers.emulators.standin import KinematicCell
from drivers.errors import DeviceError, DeviceFault, DeviceLatched, DeviceLost, DeviceRefused
from drivers.gantry.base import MotionLimits, Pose
from drivers.gantry.canopen402 import AxisConfig, Canopen402Gantry
from drivers.health import HealthState

pytestmark = pytest.mark.timeout(90)
AXES = ("x", "y", "z", "yaw")
START = {"x": 0.4, "y": 0.2, "z": 0.1, "yaw": 0.5}
SCALES = {"x": 1e-5, "y": 1e-5, "z": 1e-5, "yaw": 1e-4}
_channels = itertools.count()

# (drive factory settings, driver options): how the drives' TPDO1 is set up
TPDO_SETTINGS = {
    "timer-10ms": (DriveSettings(event_timer=10), {}),
    "on-change": (DriveSettings(event_timer=0), {"pdo": "verify"}),
    "configured-on-change": (DriveSettings(event_timer=10), {"tpdo_event_timer": 0.0}),
}


@pytest.fixture
def cell():
    world = KinematicCell()
    world.gantry.position.update(START)
    with running(world):
        yield world


@pytest.fixture
def channel():
    return f"zp-test-{next(_channels)}-{id(object())}"


@pytest.fixture(params=sorted(TPDO_SETTINGS))
def tpdo(request):
    return TPDO_SETTINGS[request.param]


def start_drives(cell, channel, settings=None, **kw) -> Cia402Gantry:
    emu = Cia402Gantry(cell, channel=channel, settings=settings or DriveSettings(), **kw)
    emu.start()
    return emu


@pytest.fixture
def drives(cell, channel, tpdo):
    emu = start_drives(cell, channel, tpdo[0])
    try:
        yield emu
    finally:
        emu.stop()


def driver(channel: str, **kw) -> Canopen402Gantry:
    return Canopen402Gantry(interface="virtual", channel=channel, sdo_timeout=0.2, **kw)


def world_pose(cell) -> dict[str, float]:
    with cell.lock:
        return dict(cell.gantry.position)


def as_tuple(p: dict[str, float]) -> tuple[float, ...]:
    return tuple(p[a] for a in AXES)


def test_state_machine_reaches_operation_enabled():
    s = cia402.SWITCH_ON_DISABLED
    for cw, want in ((cia402.SHUTDOWN, cia402.READY_TO_SWITCH_ON),
                     (cia402.SWITCH_ON, cia402.SWITCHED_ON),
                     (cia402.ENABLE_OPERATION, cia402.OPERATION_ENABLED),
                     (cia402.QUICK_STOP, cia402.QUICK_STOP_ACTIVE),
                     (cia402.DISABLE_VOLTAGE, cia402.SWITCH_ON_DISABLED)):
        s = cia402.next_state(s, cw, 0)
        assert s == want
        assert cia402.state_of(cia402.STATUS_OF_STATE[s] | cia402.SW_REMOTE) == s
    assert cia402.next_state(cia402.FAULT, cia402.FAULT_RESET, 0) == cia402.SWITCH_ON_DISABLED
    assert cia402.next_state(cia402.FAULT, cia402.FAULT_RESET, cia402.FAULT_RESET) == cia402.FAULT


@aio
async def test_connect_configures_pdos_and_moves_in_each_tpdo_setting(drives, cell, channel,
                                                                      tpdo):
    g = driver(channel, **tpdo[1])
    await g.connect()
    assert g.health().state is HealthState.OK
    for d in drives.drives.values():
        assert d.value(0x1800, 1) == 0x180 + d.node_id          # valid, its own COB-ID
        assert d.value(0x1800, 2) in (254, 255)
        assert d.mapping(0x1A00, 0) == [(0x6041, 0, 16), (0x6064, 0, 32)]
        assert d.mapping(0x1600, 0) == [(0x6040, 0, 16), (0x607A, 0, 32)]
        want_timer = 0 if tpdo[1] else 10
        assert d.value(0x1800, 5) == want_timer
        assert d.value(0x1016, 1) == (0x7F << 16) | 200         # the host's dead-man time
    with pytest.raises(DeviceRefused, match=r"^gantry: not homed"):
        await g.move_to(Pose(0.1, 0.1, 0.2))
    await g.home(timeout=10)                                   # method 35: here is home
    assert g.homed
    assert world_pose(cell) == pytest.approx(START, abs=1e-9)  # nothing moved
    assert as_tuple(world_pose(cell)) != pytest.approx((await g.pose()).as_tuple(), abs=1e-3)
    for target in (Pose(0.3, 0.5, 0.2, 0.8), Pose(1.2, 0.1, 0.05, -1.0), Pose(0.3, 0.3, 0.3)):
        got = await g.move_to(target, speed=1.0, timeout=5)
        assert got.as_tuple() == pytest.approx(target.as_tuple(), abs=2e-4)
    await g.close()


@aio
async def test_configure_rewrites_a_drive_mapped_otherwise(cell, channel):
    emu = start_drives(cell, channel)
    try:
        for d in emu.drives.values():       # commissioning left TPDO1 = statusword only
            d.set_default(0x1A00, 0, 1)
            d.set_default(0x1800, 2, 1)     # and synchronous
        g = driver(channel)
        await g.connect()
        assert all(d.mapping(0x1A00, 0) == [(0x6041, 0, 16), (0x6064, 0, 32)]
                   and d.value(0x1800, 2) == 255 for d in emu.drives.values())
        await g.close()
    finally:
        emu.stop()


@pytest.mark.parametrize("change, match", [
    ({(0x1800, 2): 1}, r"^gantry\.x: 0x1800:2 TPDO1 transmission type = 1: needs 254 or 255"),
    ({(0x1800, 1): 0x80000181}, r"^gantry\.x: 0x1800:1 TPDO1 COB-ID = 0x80000181: not valid"),
    ({(0x1A00, 0): 1}, r"^gantry\.x: 0x1A00 TPDO1 mapping = \['0x60410010'\]: needs"),
    ({(0x1400, 2): 0}, r"^gantry\.x: 0x1400:2 RPDO1 transmission type = 0"),
])
@aio
async def test_verify_refuses_a_drive_set_otherwise_naming_object_and_value(cell, channel,
                                                                            change, match):
    emu = start_drives(cell, channel)
    try:
        for (index, sub), v in change.items():
            emu.drives["x"].set_default(index, sub, v)
        g = driver(channel, pdo="verify")
        with pytest.raises(DeviceRefused, match=match):
            await g.connect()
        await g.close()
    finally:
        emu.stop()


@aio
async def test_unsupported_drive_modes_refused_at_connect(cell, channel):
    emu = start_drives(cell, channel, {"x": DriveSettings(), "y": DriveSettings(),
                                       "z": DriveSettings(supported_modes=0x01),
                                       "yaw": DriveSettings()})
    try:
        g = driver(channel)
        with pytest.raises(DeviceRefused, match=r"^gantry\.z: 0x6502 supported drive modes = "
                                                r"0x00000001: no homing"):
            await g.connect()
        await g.close()
    finally:
        emu.stop()


SWITCHES = {"x": 0.55, "y": 0.1, "z": 0.25, "yaw": 0.45}
OFFSETS = {"x": 0.6, "y": 0.05, "z": 0.3, "yaw": 0.0}


@pytest.mark.parametrize("method", [35, 37, 19])
@aio
async def test_homing_by_the_configured_method_and_offset(cell, channel, method):
    emu = start_drives(cell, channel, {ax: DriveSettings(home_switch=SWITCHES[ax])
                                       for ax in AXES})
    try:
        axes = {ax: AxisConfig(k + 1, SCALES[ax], homing_method=method,
                               home_offset=OFFSETS[ax], homing_speeds=(0.2, 0.05),
                               homing_acceleration=2.0) for k, ax in enumerate(AXES)}
        g = driver(channel, axes=axes)
        await g.connect()
        await g.home(timeout=30)
        pose = (await g.pose()).as_tuple()
        w = world_pose(cell)
        assert all(emu.drives[ax].value(0x6098) == method for ax in AXES)
        if method in (35, 37):              # current position is home: no motion
            assert w == pytest.approx(START, abs=1e-9)
            assert pose == pytest.approx(as_tuple(OFFSETS), abs=1e-9)
        else:                               # the switch edge is home; the axis stops past it
            for k, ax in enumerate(AXES):
                assert w[ax] == pytest.approx(SWITCHES[ax], abs=2e-3)
                assert pose[k] - OFFSETS[ax] == pytest.approx(w[ax] - SWITCHES[ax], abs=5e-4)
        got = await g.move_to(Pose(0.7, 0.2, 0.35, 0.1), timeout=5)
        w = world_pose(cell)                # the gantry frame = offset + travel from home
        assert got.x - OFFSETS["x"] == pytest.approx(w["x"] - (START["x"] if method != 19
                                                               else SWITCHES["x"]), abs=2e-3)
        await g.close()
    finally:
        emu.stop()


def world_frame_axes() -> dict[str, AxisConfig]:
    """Homing method 37 with START as home offset: driver frame = world frame."""
    return {ax: AxisConfig(k + 1, SCALES[ax], homing_method=37, home_offset=START[ax])
            for k, ax in enumerate(AXES)}


class Sampler:
    """World positions (t, {axis: position}) every ~2 ms, in a thread."""

    def __init__(self, cell) -> None:
        self.cell, self.rows, self._stop = cell, [], threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            with self.cell.lock:
                self.rows.append((time.monotonic(), dict(self.cell.gantry.position)))
            time.sleep(0.002)

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join(1)


def line_metrics(rows, start: dict, end: dict) -> tuple[float, float]:
    """(spread of the axes' arrival times s, largest distance of the xyz path
    from the straight start-end segment m)."""
    arrive = {}
    for ax in AXES:
        if abs(end[ax] - start[ax]) < 1e-6:
            continue
        tol = 1e-3 * abs(end[ax] - start[ax]) + 1e-6
        for t, p in rows:
            if abs(p[ax] - end[ax]) <= tol:
                arrive[ax] = t
                break
    a = [start[ax] for ax in ("x", "y", "z")]
    b = [end[ax] for ax in ("x", "y", "z")]
    ab = [bi - ai for ai, bi in zip(a, b, strict=True)]
    n2 = sum(v * v for v in ab)
    dev = 0.0
    for _, p in rows:
        q = [p[ax] - ai for ax, ai in zip(("x", "y", "z"), a, strict=True)]
        u = max(0.0, min(1.0, sum(qi * vi for qi, vi in zip(q, ab, strict=True)) / n2))
        dev = max(dev, math.dist(q, [u * v for v in ab]))
    return max(arrive.values()) - min(arrive.values()), dev


@aio
async def test_coordinated_straight_line_in_each_tpdo_setting(drives, cell, channel, tpdo):
    limits = MotionLimits(v_xy=1.5, a_xy=6.0, v_z=0.8, a_z=4.0, v_yaw=3.0, a_yaw=10.0)
    g = driver(channel, limits=limits, axes=world_frame_axes(), **tpdo[1])
    await g.connect()
    await g.home()                        # method 37 at START: the gantry frame = the world's
    start = world_pose(cell)
    assert (await g.pose()).as_tuple() == pytest.approx(as_tuple(start), abs=1e-4)
    delta = {"x": 0.9, "y": 0.35, "z": 0.25, "yaw": -1.2}
    target = Pose(*(start[ax] + delta[ax] for ax in AXES))
    with Sampler(cell) as s:
        await g.move_to(target, speed=0.8, timeout=10)
    end = {ax: start[ax] + delta[ax] for ax in AXES}
    assert world_pose(cell) == pytest.approx(end, abs=2e-4)
    spread, dev = line_metrics(s.rows, start, end)
    assert spread < 0.03                  # every axis arrives within 30 ms of the others
    assert dev < 2e-3                     # and the path stays within 2 mm of the line
    # independent drives: each got its own profile, scaled to its distance
    v = {ax: emu_v for ax, emu_v in ((ax, drives.drives[ax].value(0x6081)) for ax in AXES)}
    ratio = {ax: v[ax] * SCALES[ax] / abs(delta[ax]) for ax in AXES}
    assert max(ratio.values()) == pytest.approx(min(ratio.values()), rel=0.02)
    await g.close()


@pytest.mark.parametrize("halt_option, decel_index", [(1, 0x6084), (2, 0x6085)])
@aio
async def test_stop_halts_on_the_ramp_of_the_halt_option_code(cell, channel, halt_option,
                                                              decel_index):
    emu = start_drives(cell, channel, DriveSettings(halt_option=halt_option))
    try:
        g = driver(channel, limits=MotionLimits(v_xy=1.0, a_xy=4.0), halt_option=None)
        await g.connect()
        await g.home()
        for d in emu.drives.values():
            d.store(0x6085, 0, round(40.0 / d.scale))          # quick-stop ramp 40 m/s^2
        move = asyncio.create_task(g.move_to(Pose(1.2, 0.0, 0.0, 0.0), timeout=10))
        while True:                                            # wait for cruise speed
            await asyncio.sleep(0.01)
            with cell.lock:
                v = cell.gantry.axis_velocity("x")
            if abs(v) >= 0.99:
                break
        with cell.lock:
            x0 = cell.gantry.position["x"]
        await g.stop("test")
        with pytest.raises(DeviceError, match="stopped by stop"):
            await move
        await asyncio.sleep(0.6)
        with cell.lock:
            assert not cell.gantry.moving
            x1 = cell.gantry.position["x"]
        dec = emu.drives["x"].value(decel_index) * SCALES["x"]
        want = v * v / (2 * dec)                               # v^2 / 2d on that ramp
        assert x1 - x0 == pytest.approx(want, rel=0.25, abs=0.012)
        assert cia402.state_of(emu.drives["x"].statusword) == cia402.OPERATION_ENABLED
        await g.close()
    finally:
        emu.stop()


@aio
async def test_stop_latches_and_nothing_reaches_the_drives_until_release(drives, cell, channel,
                                                                         tpdo):
    g = driver(channel, **tpdo[1])
    await g.connect()
    await g.home()
    move = asyncio.create_task(g.move_to(Pose(1.4, 0.9, 0.3), speed=0.3, timeout=10))
    await asyncio.sleep(0.3)
    t_stop = time.monotonic()
    await g.stop("e-stop")
    with pytest.raises(DeviceError, match="stopped by stop"):
        await move
    await asyncio.sleep(0.2)                # on the quick-stop ramp (halt option 2)
    with cell.lock:
        assert not cell.gantry.moving
        assert cell.gantry.position["x"] < 1.0
    with pytest.raises(DeviceLatched, match=r"^gantry: move to .* refused: stop latched"):
        await g.move_to(Pose(0.2, 0.2, 0.2), timeout=5)
    with pytest.raises(DeviceLatched, match=r"^gantry: homing refused"):
        await g.home()
    await g.reset()                         # re-configures; enables nothing while latched
    await g.close()
    for ax in AXES:                         # after stop(): only the stop's own halt
        after = [r for r in drives.motion_commands(ax) if r.t >= t_stop]
        cws = [r.value for r in after if r.index == 0x6040]
        assert len(cws) == 1 and cws[0] & cia402.CW_HALT, (ax, after)
    g2 = driver(channel, **tpdo[1])
    await g2.connect()
    g2.release()
    await g2.home()
    got = await g2.move_to(Pose(0.2, 0.2, 0.2), timeout=5)   # released: moves again
    assert got.x == pytest.approx(0.2, abs=2e-4)
    await g2.close()


@aio
async def test_release_then_move_clears_the_halt(drives, cell, channel):
    g = driver(channel)
    await g.connect()
    await g.home()
    move = asyncio.create_task(g.move_to(Pose(1.4, 0.9, 0.3), speed=0.3, timeout=10))
    await asyncio.sleep(0.2)
    await g.stop()
    with pytest.raises(DeviceError):
        await move
    g.release()
    got = await g.move_to(Pose(0.2, 0.2, 0.2), timeout=5)
    assert got.x == pytest.approx(0.2, abs=2e-4)
    await g.close()


@aio
async def test_target_outside_travel_refused_with_nothing_sent(drives, channel):
    g = driver(channel, travel={"x": (0.0, 1.0)})
    await g.connect()
    await g.home()
    before = {ax: len(drives.motion_commands(ax)) for ax in AXES}
    sdo_before = sum(len(d.received) for d in drives.drives.values())
    with pytest.raises(DeviceRefused, match=r"^gantry\.x: target x=1\.2 m outside travel"):
        await g.move_to(Pose(1.2, 0.2, 0.2))
    await asyncio.sleep(0.05)
    assert {ax: len(drives.motion_commands(ax)) for ax in AXES} == before
    assert sum(len(d.received) for d in drives.drives.values()) == sdo_before
    await g.close()


@aio
async def test_drive_reboot_mid_run_is_a_fault_and_loses_homing(drives, cell, channel, tpdo):
    g = driver(channel, **tpdo[1])
    await g.connect()
    await g.home()
    await g.move_to(Pose(0.5, 0.3, 0.2), timeout=5)
    drives.reboot("y")
    for _ in range(100):
        if g.health().state is HealthState.FAULT:
            break
        await asyncio.sleep(0.01)
    assert g.health().detail.startswith("gantry.y: boot-up: the drive restarted")
    assert not g.homed
    with pytest.raises(DeviceFault, match=r"^gantry\.y: boot-up"):
        await g.pose()
    with pytest.raises(DeviceRefused, match="not homed"):
        await g.move_to(Pose(0.5, 0.3, 0.2))
    await g.reset()                          # the rebooted drive is configured again
    assert drives.drives["y"].value(0x1016, 1) == (0x7F << 16) | 200
    assert not g.homed
    with pytest.raises(DeviceRefused, match="not homed"):
        await g.move_to(Pose(0.5, 0.3, 0.2))
    await g.home()
    assert (await g.move_to(Pose(0.6, 0.3, 0.2), timeout=5)).x == pytest.approx(0.6, abs=2e-4)
    await g.close()


@aio
async def test_silent_node_is_lost_naming_the_axis(drives, channel):
    g = driver(channel)
    await g.connect()
    drives.silence("y")
    for _ in range(100):
        if g.health().state is HealthState.FAULT:
            break
        await asyncio.sleep(0.01)
    assert g.health().state is HealthState.FAULT
    assert g.health().detail.startswith("gantry.y: no heartbeat for")
    assert "(limit 150 ms)" in g.health().detail
    with pytest.raises(DeviceLost, match=r"^gantry\.y: no heartbeat"):
        await g.pose()
    await g.close()


@aio
async def test_following_error_is_a_fault_then_reset(drives, cell, channel):
    g = driver(channel)
    await g.connect()
    await g.home()
    move = asyncio.create_task(g.move_to(Pose(1.0, 0.8, 0.3), speed=0.5, timeout=10))
    await asyncio.sleep(0.2)
    drives.inject_following_error("x")
    with pytest.raises(DeviceFault, match=r"^gantry\.x: .*(EMCY 0x8611 following error|fault)"):
        await move
    with pytest.raises(DeviceFault):
        await g.move_to(Pose(0.2, 0.2, 0.2))
    await g.reset()
    assert g.health().ok and g.homed
    got = await g.move_to(Pose(0.2, 0.2, 0.2), timeout=5)
    assert got.as_tuple() == pytest.approx((0.2, 0.2, 0.2, 0.0), abs=2e-4)
    await g.close()


@aio
async def test_drive_deadman_stops_when_host_goes_quiet(drives, cell, channel):
    g = driver(channel)
    await g.connect()
    await g.home()
    move = asyncio.create_task(g.move_to(Pose(1.4, 0.9, 0.3), speed=0.2, timeout=10))
    await asyncio.sleep(0.2)
    g._tasks[0].cancel()              # the host heartbeat stops, as if the host hung
    with pytest.raises(DeviceFault, match=r"EMCY 0x8130 heartbeat"):
        await move
    await asyncio.sleep(0.3)
    with cell.lock:
        assert not cell.gantry.moving and cell.gantry.position["x"] < 1.0
    await g.close()


@aio
async def test_garbage_frames_and_sdo_abort_survived(drives, cell, channel):
    g = driver(channel)
    await g.connect()
    await g.home()
    drives.abort_sdo("x", 0x6081, times=1)   # the first speed write is aborted, then retried
    drives.send_garbage("z")
    got = await g.move_to(Pose(0.5, 0.5, 0.2), speed=0.7, timeout=5)
    assert got.x == pytest.approx(0.5, abs=2e-4)
    assert g.bad_frames >= 1          # the short TPDO; the short EMCY stops in canopen
    assert g.health().ok
    drives.abort_sdo("y", 0x6081, times=5)   # more aborts than retries: a typed fault
    with pytest.raises(DeviceFault, match=r"^gantry\.y: SDO write 0x6081.*aborted"):
        await g.move_to(Pose(0.9, 0.1, 0.3), speed=0.5)
    await g.close()


@aio
async def test_reconnect_after_drives_come_back(cell, channel):
    emu = start_drives(cell, channel)
    g = driver(channel)
    try:
        await g.connect()
        await g.home()
        emu.stop()                                   # power loss of the drives
        for _ in range(100):
            if g.health().state is HealthState.FAULT:
                break
            await asyncio.sleep(0.01)
        with pytest.raises(DeviceLost, match=r"^gantry\.(x|y|z|yaw): no heartbeat"):
            await g.move_to(Pose(0.2, 0.2, 0.2))
        emu = start_drives(cell, channel)           # back, freshly booted
        await asyncio.sleep(0.1)
        await g.reset()
        assert g.health().ok
        assert not g.homed                           # a reboot loses the reference
        await g.home()
        got = await g.move_to(Pose(0.6, 0.3, 0.2), timeout=5)
        assert got.x == pytest.approx(0.6, abs=2e-4)
    finally:
        await g.close()
        emu.stop()


@aio
async def test_no_drives_on_the_bus_is_lost(channel):
    g = driver(channel)
    with pytest.raises(DeviceLost, match=r"^gantry\.x: SDO read 0x1000"):
        await g.connect(timeout=0.5)
    await g.close()


def test_axes_from_config_tables_and_their_validation():
    from drivers.gantry.canopen402 import CanopenGantry
    axes = {ax: {"node_id": k + 1, "scale": 1e-5} for k, ax in enumerate(AXES)}
    g = CanopenGantry(axes=axes, interface="virtual", channel="unused")
    assert g.axes["yaw"].cfg.node_id == 4 and g.axes["z"].device == "gantry.z"
    axes["x"] |= {"homing_method": 19, "home_offset": 0.1, "homing_speeds": [0.1, 0.01]}
    assert CanopenGantry(axes=axes).axes["x"].cfg.homing_speeds == (0.1, 0.01)
    with pytest.raises(ValueError, match=r"node_id must be 1\.\.127, got 200"):
        CanopenGantry(axes=axes | {"x": {"node_id": 200, "scale": 1e-5}})
    with pytest.raises(ValueError, match=r"axes must be exactly"):
        CanopenGantry(axes={"x": {"node_id": 1, "scale": 1e-5}})
    with pytest.raises(ValueError, match=r"pdo must be one of"):
        CanopenGantry(pdo="trust")


def test_cia402_eds_has_identity_mapping_flags_and_every_object_used():
    import canopen

    from drivers.canopen import AXIS_EDS
    od = canopen.import_od(str(AXIS_EDS), 1)
    ident = [od[0x1018][k].default for k in (1, 2, 3)]
    assert ident == [0x5A, 0x00040201, 0x00020000]
    info = od.device_information
    assert (info.vendor_number, info.product_number, info.revision_number) == tuple(ident)
    for entry in cia402.RPDO1_MAP + cia402.TPDO1_MAP:       # what the PDOs map is mappable
        assert od[entry >> 16].pdo_mappable and len(od[entry >> 16]) == entry & 0xFF
    for index in (0x605A, 0x605D, 0x6060, 0x6061, 0x6067, 0x607C, 0x6081, 0x6083, 0x6084,
                  0x6085, 0x6098, 0x609A, 0x6502):
        assert index in od, hex(index)
    assert [od[0x6099][k].name for k in (1, 2)] == ["Speed during search for switch",
                                                    "Speed during search for zero"]
    assert od[0x6098].default == 35 and od[0x6502].default == 0x21


@aio
async def test_a_halt_never_disables_a_drive_that_is_not_in_operation(drives, cell, channel,
                                                                      tpdo):
    """A halt is controlword bit 8 on top of "enable operation"; sent to a drive
    that is not enabled (after a latched reset, which enables none) a halt word
    with the low bits clear would mean "disable voltage": a z axis without a
    brake would drop. The driver sends nothing to such a drive."""
    g = driver(channel, **tpdo[1])
    g.latch_now("latched before connect")    # e.g. a daemon that starts in FAULT
    await g.connect()                        # latched: configured, enables none
    t0 = time.monotonic()
    await g.stop("a stop")
    await g.close()
    for ax in AXES:
        cws = [r.value for r in drives.motion_commands(ax) if r.t >= t0 and r.index == 0x6040]
        assert all(v & 0x0F == cia402.ENABLE_OPERATION for v in cws), (ax, [hex(v) for v in cws])
