"""One contract, every gantry backend: the checks in ``Gantry`` hold whatever is
behind it, and each refusal happens before anything reaches the device.

Each backend runs against its device: the sim gantry on the kinematic cell,
GRBL (grblHAL, 4 axes) on its pty emulator, CiA 402 on four emulated drives.
``sent()`` counts the motion commands the device side has received.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools

import pytest
from realtime import running

from drivers.emulators.standin import KinematicCell
from drivers.errors import DeviceError, DeviceLatched, DeviceRefused
from drivers.gantry.base import Pose, Travel

pytestmark = pytest.mark.timeout(120)
TRAVEL = Travel(x=(0.0, 1.4), y=(0.0, 1.0), z=(0.0, 0.6), yaw=(-3.0, 3.0))
_n = itertools.count()


@contextlib.asynccontextmanager
async def sim_backend():
    from drivers.gantry.sim import SimGantry
    from drivers.sim.kinematic import KinematicWorld

    w = KinematicWorld()
    g = SimGantry(w, travel=TRAVEL)
    await g.connect()
    yield g, lambda: sum(c.kind == "gantry" for c in w.commands)


@contextlib.asynccontextmanager
async def grbl_backend():
    from test_drv_grbl import SETUPS

    from drivers.emulators.grbl import GrblEmulator
    from drivers.gantry.grbl import GrblGantry

    s = SETUPS["grblhal-wpos"]
    cell = KinematicCell()
    cell.gantry.position.update({"x": 0.1, "y": 1.3, "z": 0.6, "yaw": -2.8})
    with running(cell):
        emu = GrblEmulator(cell, firmware=s["firmware"], settings=s["settings"],
                           boot_delay=0.2, work_offset=s["work_offset"])
        emu.start()
        g = GrblGantry(emu.port, axes=s["axes"], travel=TRAVEL, **s["drv"])
        try:
            await g.connect()
            yield g, lambda: len(emu.motion_lines)
        finally:
            await g.close()
            emu.stop()


@contextlib.asynccontextmanager
async def cia402_backend():
    from drivers.canopen.cia402 import CW_HALT
    from drivers.emulators.cia402 import Cia402Gantry, DriveSettings
    from drivers.gantry.canopen402 import Canopen402Gantry

    cell = KinematicCell()
    cell.gantry.position.update({"x": 0.4, "y": 0.2, "z": 0.1, "yaw": 0.5})
    channel = f"zp-contract-{next(_n)}-{id(cell)}"
    with running(cell):
        emu = Cia402Gantry(cell, channel=channel, settings=DriveSettings(event_timer=0))
        emu.start()
        # silence limits for a loaded box: detection is measured in test_drv_canopen402
        g = Canopen402Gantry(interface="virtual", channel=channel, sdo_timeout=0.5,
                             lost_max=1.0, deadman=1.5, travel=TRAVEL)

        def sent() -> int:        # set-points and enables; the stop's halt is not motion
            n = 0
            for ax in ("x", "y", "z", "yaw"):
                n += sum(1 for r in emu.motion_commands(ax)
                         if r.index == 0x6040 and not r.value & CW_HALT)
            return n

        try:
            await g.connect()
            yield g, sent
        finally:
            await g.close()
            emu.stop()


BACKENDS = {"sim": sim_backend, "grbl": grbl_backend, "cia402": cia402_backend}


@pytest.fixture(params=sorted(BACKENDS))
def backend(request):
    return BACKENDS[request.param]


def run(coro):
    return asyncio.run(coro)


async def _moving(g, start: Pose) -> None:
    """Until the gantry has left ``start`` by 1 cm (it is mid-move)."""
    for _ in range(3000):
        p = await g.pose()
        if abs(p.x - start.x) + abs(p.y - start.y) > 0.01:
            return
        await asyncio.sleep(0.001)
    raise AssertionError("the gantry never moved")


def test_unhomed_and_out_of_travel_are_refused_before_anything_is_sent(backend):
    async def main():
        async with backend() as (g, sent):
            with pytest.raises(DeviceRefused, match="not homed"):
                await g.move_to(Pose(0.5, 0.5, 0.3))
            await g.home(timeout=30)
            n = sent()
            for pose, axis in ((Pose(1.5, 0.5, 0.3), "x"), (Pose(0.5, -0.01, 0.3), "y"),
                               (Pose(0.5, 0.5, 0.7), "z"), (Pose(0.5, 0.5, 0.3, 3.1), "yaw")):
                with pytest.raises(DeviceRefused,
                                   match=rf"^gantry\.{axis}: target {axis}=.* outside travel"):
                    await g.move_to(pose)
            for bad in (0.0, 1.5, float("nan")):
                with pytest.raises(ValueError, match="speed scale"):
                    await g.move_to(Pose(0.5, 0.5, 0.3), speed=bad)
            with pytest.raises(ValueError, match="finite"):
                await g.move_to(Pose(float("inf"), 0.5, 0.3))
            assert sent() == n, "a refused move reached the device"
            assert not g.reachable(Pose(1.5, 0.5, 0.3)) and g.reachable(Pose(0.5, 0.5, 0.3))
            got = await g.move_to(Pose(0.5, 0.5, 0.3), timeout=10)
            assert got.as_tuple() == pytest.approx((0.5, 0.5, 0.3, 0.0), abs=2e-4)
            assert sent() > n

    run(main())


def test_a_stop_latches_until_released_and_ends_the_move_in_progress(backend):
    async def main():
        async with backend() as (g, sent):
            await g.home(timeout=30)
            here = await g.pose()
            move = asyncio.create_task(g.move_to(Pose(1.3, 0.1, 0.5), speed=0.05, timeout=60))
            await _moving(g, here)
            await g.stop("test stop")
            with pytest.raises(DeviceError):
                await move
            n = sent()
            for call in (g.move_to(Pose(0.5, 0.5, 0.3)), g.home()):
                with pytest.raises(DeviceLatched,
                                   match=r"^gantry: .* refused: stop latched \(test stop\)"):
                    await call
            await asyncio.sleep(0.2)
            assert sent() == n, "a latched request reached the device"
            g.release()
            await g.move_to(Pose(0.5, 0.5, 0.3), timeout=10)
            assert sent() > n

    run(main())


def test_halt_ends_a_move_without_latching(backend):
    async def main():
        async with backend() as (g, _):
            await g.home(timeout=30)
            here = await g.pose()
            move = asyncio.create_task(g.move_to(Pose(1.3, 0.1, 0.5), speed=0.05, timeout=60))
            await _moving(g, here)
            await g.halt()
            with pytest.raises(DeviceError):
                await move
            assert not g.latch.latched
            got = await g.move_to(Pose(0.5, 0.5, 0.3), timeout=10)
            assert got.x == pytest.approx(0.5, abs=2e-4)

    run(main())


def test_a_queued_path_passes_its_waypoints_and_a_stop_empties_it(backend):
    from drivers.gantry.path import Waypoint

    async def main():
        async with backend() as (g, sent):
            await g.home(timeout=30)
            await g.move_to(Pose(0.3, 0.3, 0.4), timeout=10)
            n = sent()
            with pytest.raises(DeviceRefused, match=r"^gantry\.z: target z=0\.7"):
                await g.queue([Pose(0.5, 0.5, 0.4), Pose(0.5, 0.5, 0.7)])
            assert sent() == n, "a path with a waypoint out of travel was partly sent"
            wps = [Waypoint(Pose(0.8, 0.3, 0.4), 0.05), Waypoint(Pose(0.8, 0.3, 0.15), 0.0),
                   Waypoint(Pose(0.8, 0.3, 0.4), 0.05), Pose(0.5, 0.6, 0.4)]
            m = await g.queue(wps, timeout=10)
            assert len(m.arrivals) == 4 and list(m.arrivals) == sorted(m.arrivals)
            assert m.arrivals[-1] > 0.3
            low = await m.wait(1)
            assert low.z == pytest.approx(0.15, abs=2e-4)     # a stopped waypoint: exact
            end = await m.wait()
            assert end.as_tuple() == pytest.approx((0.5, 0.6, 0.4, 0.0), abs=2e-4)
            # a stop in the middle of a path: its waits raise, nothing more is sent
            m = await g.queue([Pose(1.3, 0.1, 0.4), Pose(0.2, 0.9, 0.4)], speed=0.05,
                              timeout=60)
            await _moving(g, end)
            await g.stop("stop in a path")
            with pytest.raises(DeviceError):
                await m.wait()
            k = sent()
            await asyncio.sleep(0.5)
            assert sent() == k
            with pytest.raises(DeviceLatched):
                await g.queue([Pose(0.5, 0.5, 0.3)])

    run(main())


async def _idle(g, secs: float) -> None:
    """Let ``secs`` pass for the gantry: wall time, or the sim world stepped (in
    the lockstep sim nothing moves unless something steps it)."""
    world = getattr(g, "world", None)
    if world is not None:
        from drivers.sim.lockstep import advance

        await advance(world, secs)
    else:
        await asyncio.sleep(secs)


def test_a_halt_just_after_queueing_ends_the_path_before_it_moves(backend):
    """A halt between the queue call and the path's first send (the job's end
    halting at once) is seen: the path sends nothing and its waits raise."""
    async def main():
        async with backend() as (g, _sent):
            await g.home(timeout=30)
            start = await g.move_to(Pose(0.3, 0.3, 0.4), timeout=10)
            m = await g.queue([Pose(1.2, 0.8, 0.4), Pose(0.3, 0.8, 0.4)], speed=0.5,
                              timeout=10)
            await g.halt()
            with pytest.raises(DeviceError):
                await m.wait()
            await _idle(g, 1.0)
            p = await g.pose()
            assert abs(p.x - start.x) + abs(p.y - start.y) < 0.05, p
            assert not g.latch.latched           # a halt, not a stop: it moves again
            assert (await g.move_to(Pose(0.4, 0.3, 0.4), timeout=10)).x == pytest.approx(
                0.4, abs=2e-4)

    run(main())


def test_cancelling_a_queued_path_halts_the_gantry(backend):
    async def main():
        async with backend() as (g, _sent):
            await g.home(timeout=30)
            start = await g.move_to(Pose(0.3, 0.3, 0.4), timeout=10)
            m = await g.queue([Pose(1.3, 0.1, 0.4), Pose(0.2, 0.9, 0.4)], speed=0.05,
                              timeout=60)
            await _moving(g, start)
            m.cancel()
            await _idle(g, 0.5)                  # the halt and its deceleration
            p1 = await g.pose()
            await _idle(g, 1.0)
            p2 = await g.pose()
            assert p2.as_tuple() == pytest.approx(p1.as_tuple(), abs=1e-3), (p1, p2)
            assert abs(p2.x - 1.3) > 0.3         # the path did not go on
            with pytest.raises(IndexError):
                await m.wait(5)

    run(main())


def test_predict_gives_the_arrivals_queue_will_report(backend):
    """Conveyor tracking shifts targets by the predicted arrivals before it queues
    them: ``predict`` must give what the path call then reports."""
    from drivers.gantry.path import Waypoint

    async def main():
        async with backend() as (g, _sent):
            await g.home(timeout=30)
            here = await g.move_to(Pose(0.3, 0.3, 0.4), timeout=10)
            wps = [Waypoint(Pose(0.3, 0.3, 0.55), 0.05), Waypoint(Pose(1.0, 0.7, 0.55), 0.05),
                   Pose(1.0, 0.7, 0.2)]
            pred = g.predict(here, wps)
            m = await g.queue(wps, timeout=10)
            assert len(pred) == 3 and pred[-1] > 0.5
            assert list(m.arrivals) == pytest.approx(list(pred), abs=0.01)
            await m.wait()

    run(main())
