"""The stop contract on the wire: the daemon over the real drivers and their
emulators (config/sim-wire*.toml), a safe stop injected in every phase of a
pick, counted at the devices' side: after the stop no motion command reaches
them (GRBL: G0-G3/$H/$J= lines; CiA 402: RPDOs and SDO writes of 0x6040 /
0x607A beyond the stop's own halt; the PLC: belt-run requests and gripper
commands) until a reset, and the reset itself sends none.
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import pytest
from test_stop_contract import PICK_PHASES, _until

from zenpickd import config as cfgmod
from zenpickd.calibration import ProjectiveCalibration
from zenpickd.supervisor import Supervisor

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(600)


def motion_since(devices, t0: float) -> list:
    """Every motion command the emulators received after ``t0`` (monotonic s),
    the stop's own halt excepted: GRBL motion lines; CiA 402 RPDOs and SDO writes
    of 0x6040/0x607A but a halt word (and the target in its RPDO); PLC belt-run requests,
    command writes with the run bit and gripper commands."""
    from drivers.canopen.cia402 import CW_HALT, CW_NEW_SET_POINT
    from drivers.emulators.grbl import GrblEmulator
    from drivers.emulators.modbus_plc import ModbusPlcEmulator

    out: list = []
    seen = 0
    for emu in devices.emulators:
        if isinstance(emu, GrblEmulator):
            seen += 1
            out += [r for r in emu.motion_lines if r.t > t0]
        elif isinstance(emu, ModbusPlcEmulator):
            seen += 1
            out += [w for w in emu.writes if w.t > t0 and (
                w.register in ("run_request", "gripper_cmd")
                or (w.register == "command" and w.value & 1))]
        elif hasattr(emu, "motion_commands"):
            seen += 1
            for ax in ("x", "y", "z", "yaw"):
                # only a halt word may pass, with the target that rides in its RPDO
                # (a target takes effect only with a new-set-point word, never a halt)
                prev = None
                for r in emu.motion_commands(ax):
                    if r.t > t0:
                        halt_word = (r.index == 0x6040 and r.value & CW_HALT
                                     and not r.value & CW_NEW_SET_POINT)
                        its_target = (r.index == 0x607A and r.via == "rpdo" and prev is not None
                                      and prev.index == 0x6040 and prev.value & CW_HALT)
                        if not (halt_word or its_target):
                            out.append((ax, r))
                    prev = r
    assert seen >= 2, f"no emulator records motion: {devices.emulators}"
    return out


CONFIGS = {
    # looser silence limits for a loaded 2-core CI box (detection is measured per driver)
    "grbl": ("sim-wire-grbl.toml", {
        "gantry": {"options": {"lost_after": 2.0, "reply_timeout": 2.0, "stop_margin": 1.0}}}),
    "canopen": ("sim-wire.toml", {
        "gantry": {"options": {"lost_max": 2.0, "drive_heartbeat": 0.5, "deadman": 2.0}}}),
}


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_safe_stop_in_every_phase_sends_nothing_after_it(tmp_path, name):
    file, extra = CONFIGS[name]
    over = cfgmod.merge({
        "cell": {"state_dir": str(tmp_path / "s"), "runtime_dir": str(tmp_path / "r"),
                 "autostart": False},
        "learning": {"schedule": "never"}, "sim": {"objects": 25, "seed": 5},
        "picking": {"low_score": 0.0},
        "plc": {"options": {"timeout": 1.0}}, "gripper": {"options": {"timeout": 1.0}},
    }, extra)
    cfg = cfgmod.load(ROOT / "config" / file, over)

    async def main():
        from drivers.sim.waste import ObjectMix
        from drivers.sim.world import World

        cfg.cell.state_dir.mkdir(parents=True)
        w = World(objects=ObjectMix.load().model_copy(update={"count": 0}))
        ProjectiveCalibration(matrix=w.true_projective_matrix(), rms=0.0,
                              max_residual=0.0).save(cfg.calibration_path)
        w.close()
        sup = Supervisor(cfg)
        run = asyncio.create_task(sup.run())
        await _until(lambda: sup.state.label in ("idle", "fault"), "idle", 180)
        assert sup.state.label == "idle", sup.fault
        loop = asyncio.get_running_loop()
        for phase in PICK_PHASES:
            at_fault: list[float] = []

            def listener(t, a=at_fault):
                if t.request == "fault":
                    a.append(time.monotonic())

            sup.state.listeners.append(listener)
            armed = [True]

            def inject(p, phase=phase, armed=armed):
                if p is phase and armed[0]:
                    armed[0] = False
                    loop.call_later(0.05, lambda: loop.create_task(
                        sup.safe_stop(f"injected in {p.value}")))

            sup.picker.on_phase[:] = [inject]
            await sup.rpc_start()
            await _until(lambda a=at_fault: a, f"the fault in {phase.value}", 300)
            await _until(lambda: sup._job_task is None, "the job to end")
            await asyncio.sleep(2.0)                        # wall time: the devices run on
            await sup.rpc_estop_reset()
            await asyncio.sleep(0.5)
            after = motion_since(sup.devices, at_fault[0])
            assert after == [], f"after the stop in {phase.value} (or its reset): {after[:5]}"
            sup.state.listeners.remove(listener)
        sup.request_stop()
        assert await run == 0

    asyncio.run(main())
