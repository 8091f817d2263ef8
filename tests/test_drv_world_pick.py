"""End to end: one simulated pick through the wire drivers and the pybullet world.

CANopen gantry (four emulated CiA 402 drives) + Modbus PLC (belt, chute
sensor, gripper on PLC registers), all moving ``drivers.sim.world.World``
stepped in wall time.
"""

from __future__ import annotations

import asyncio
import contextlib

import pytest
from realtime import aio, running

from drivers.emulators.cia402 import Cia402Gantry
from drivers.emulators.modbus_plc import ModbusPlcEmulator
from drivers.gantry.base import Pose
from drivers.gantry.canopen402 import Canopen402Gantry
from drivers.gripper.plc import PlcGripper
from drivers.plc.modbus import ModbusPlc

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def world():
    from drivers.sim.waste import ObjectMix, Part, WasteSpec
    from drivers.sim.world import World
    w = World(objects=ObjectMix.load().model_copy(update={"count": 0}), seed=3)
    box = WasteSpec("brick", [Part("box", half_extents=(0.04, 0.04, 0.03))], 0.3, 0.8,
                    (0.08, 0.08, 0.06))
    w.add_object(box, (0.7, 0.5, 0.031))
    w.step(0.3)
    with running(w):
        yield w


@aio
async def test_pick_through_canopen_gantry_and_modbus_plc(world):
    park = world.config.park
    home = dict(zip(("x", "y", "z", "yaw"), park.as_tuple()))
    drives = Cia402Gantry(world, channel=f"zp-e2e-{id(world)}", home_positions=home)
    plc_emu = ModbusPlcEmulator(world)
    drives.start()
    plc_emu.start()
    gantry = Canopen402Gantry(interface="virtual", channel=drives.channel)
    plc = ModbusPlc("127.0.0.1", plc_emu.port)
    gripper = PlcGripper(plc)

    async def feed():
        while True:
            with contextlib.suppress(Exception):
                await plc.heartbeat()
            await asyncio.sleep(0.1)

    feeder = None
    try:
        await gantry.connect()
        await gripper.connect()
        feeder = asyncio.create_task(feed())
        await gantry.home(timeout=20)
        chute0 = await plc.chute_count()
        await gantry.move_to(Pose(0.7, 0.5, 0.3, 0.0))
        assert await gripper.set_opening(0.15) == pytest.approx(0.15, abs=3e-3)
        await gantry.move_to(Pose(0.7, 0.5, 0.01, 0.0), speed=0.5)
        held = await gripper.set_opening(0.0)
        assert 0.06 < held < 0.10                     # stopped on the 8 cm brick
        await gantry.move_to(Pose(0.7, 0.5, 0.4, 0.0))
        assert await gripper.opening() > 0.06         # the sensor still shows it held
        throw = world.config.chute.throw
        await gantry.move_to(throw)
        await gripper.set_opening(0.2)
        for _ in range(60):
            if await plc.chute_count() > chute0:
                break
            await asyncio.sleep(0.05)
        assert await plc.chute_count() == chute0 + 1
    finally:
        if feeder is not None:
            feeder.cancel()
        await gantry.close()
        await plc.close()
        drives.stop()
        plc_emu.stop()
