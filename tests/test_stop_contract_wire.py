"""The stop contract on the wire: the daemon over the real drivers and their
emulators (config/sim-wire*.toml), a safe stop injected in every phase of a
pick, counted at the devices' side: after the stop no motion command reaches
them (GRBL: G0-G3/$H/$J= lines; CiA 402: RPDOs and SDO writes of 0x6040 /
0x607A beyond the stop's own halt; the PLC: belt-run requests and gripper
commands) until a reset, and the reset itself sends none.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest
from test_stop_contract import PICK_PHASES, _until

from zenpickd import config as cfgmod
from zenpickd.calibration import ProjectiveCalibration
from zenpickd.supervisor import Supervisor

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(600)


def plc_motion(emu) -> int:
    return sum(1 for w in emu.writes if w.register in ("run_request", "gripper_cmd")
               or (w.register == "command" and w.value & 1))


def counter(devices):
    """A function counting every motion command the emulators have received."""
    from drivers.emulators.grbl import GrblEmulator
    from drivers.emulators.modbus_plc import ModbusPlcEmulator

    parts = []
    for emu in devices.emulators:
        if isinstance(emu, GrblEmulator):
            parts.append(lambda e=emu: len(e.motion_lines))
        elif isinstance(emu, ModbusPlcEmulator):
            parts.append(lambda e=emu: plc_motion(e))
        elif hasattr(emu, "motion_writes"):
            parts.append(lambda e=emu: len(e.motion_writes()))
    assert len(parts) >= 2, f"no emulator counts motion: {devices.emulators}"
    return lambda: sum(p() for p in parts)


CONFIGS = {
    "grbl": ("sim-wire-grbl.toml", {
        "gantry": {"options": {"lost_after": 2.0, "reply_timeout": 2.0, "stop_margin": 1.0}}}),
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
        sent = counter(sup.devices)
        loop = asyncio.get_running_loop()
        for phase in PICK_PHASES:
            at_fault: list[int] = []

            def listener(t, a=at_fault):
                if t.request == "fault":
                    a.append(sent())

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
            assert sent() == at_fault[0], f"{sent() - at_fault[0]} commands after the " \
                                          f"stop in {phase.value}"
            await sup.rpc_estop_reset()
            await asyncio.sleep(0.5)
            assert sent() == at_fault[0], f"the reset after {phase.value} moved something"
            sup.state.listeners.remove(listener)
        sup.request_stop()
        assert await run == 0

    asyncio.run(main())
