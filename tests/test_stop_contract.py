"""The stop contract: a safe stop at any phase of a pick leaves nothing moving,
no command reaches a device until a person resets, and the reset moves
nothing by itself.

The daemon is the real Supervisor with the sim backends on the kinematic
cell (tests/cellkit.py); the devices record every command they receive.
"""

from __future__ import annotations

import asyncio

import pytest
from cellkit import kinematic_supervisor

from zenpickd.control import RpcError
from zenpickd.jobs import MOTION_OWNER
from zenpickd.picking import Phase

pytestmark = pytest.mark.timeout(120)

PICK_PHASES = [Phase.CAPTURE, Phase.PLAN, Phase.APPROACH, Phase.DESCEND, Phase.CLOSE,
               Phase.LIFT, Phase.VERIFY, Phase.THROW]


async def _up(sup):
    run = asyncio.create_task(sup.run())
    for _ in range(2000):
        if sup.state.label == "idle":
            return run
        await asyncio.sleep(0.005)
    raise AssertionError(f"daemon not idle: {sup.state.label} ({sup.fault})")


async def _until(pred, what: str, timeout: float = 20.0):
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    while not pred():
        if loop.time() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.002)


@pytest.mark.parametrize("delay", [0.0, 0.02], ids=["at-start", "inside"])
@pytest.mark.parametrize("phase", PICK_PHASES, ids=[p.value for p in PICK_PHASES])
def test_safe_stop_in_every_phase_leaves_no_motion_after_it(tmp_path, phase, delay):
    async def main():
        sup, world = kinematic_supervisor(tmp_path, p_hold=1.0)   # every pick holds: all phases
        world.tagger = MOTION_OWNER.get
        run = await _up(sup)
        at_fault: list[int] = []
        sup.state.listeners.append(
            lambda t: at_fault.append(len(world.commands)) if t.request == "fault" else None)
        loop = asyncio.get_running_loop()

        armed = [True]
        stops: list[asyncio.Task] = []

        def inject(p):
            if p is phase and armed[0]:      # once: a second decision may begin within delay
                armed[0] = False
                loop.call_later(delay, lambda: stops.append(loop.create_task(
                    sup.safe_stop(f"injected in {p.value}"))))

        await sup.rpc_start()
        await _until(lambda: sup.picker is not None, "picker")
        sup.picker.on_phase.append(inject)
        await _until(lambda: at_fault, f"the fault in {phase.value}")
        await _until(lambda: sup._job_task is None, "the job to end")
        # the halt lands at the end of the world step in flight (the lockstep's grain)
        await stops[0]
        n = at_fault[0]
        with world.lock:
            pose = dict(world.gantry.position)
        # let simulated time pass: nothing moves, nothing is sent
        await sup.devices.clock.sleep(3.0)
        after = world.commands[n:]
        assert after == [], f"commands after the stop in {phase.value}: {after}"
        assert not world.gantry.moving and world.gantry.position == pose
        assert world.belt_speed == 0.0
        assert sup.state.label == "fault" and sup.fault == f"injected in {phase.value}"
        # every device refuses, naming the latch
        st = await sup.rpc_status()
        for name in ("gantry", "gripper", "plc"):
            assert st["drivers"][name]["latched"] == f"injected in {phase.value}"
        # a reset moves nothing by itself
        await sup.rpc_estop_reset()
        await sup.devices.clock.sleep(1.0)
        assert world.commands[n:] == [] and sup.state.label == "idle"
        # and picking starts again
        await sup.rpc_start()
        await _until(lambda: len(world.commands) > n, "motion after the restart")
        await sup.rpc_stop()
        sup.request_stop()
        assert await run == 0

    asyncio.run(main())


def test_calibrate_refused_in_fault_and_cannot_clear_it(tmp_path):
    async def main():
        sup, _ = kinematic_supervisor(tmp_path)
        run = await _up(sup)
        await sup.safe_stop("test fault")
        from zenpickd.control import RpcError
        for call in (sup.rpc_calibrate(), sup.rpc_home(), sup.rpc_pause(), sup.rpc_resume()):
            with pytest.raises(RpcError, match="refused in fault: reset first"):
                await call
        assert sup.state.label == "fault" and sup.fault == "test fault"
        sup.request_stop()
        await run

    asyncio.run(main())


def test_a_fault_during_calibration_ends_in_fault_not_idle(tmp_path):
    async def main():
        sup, world = kinematic_supervisor(tmp_path)
        run = await _up(sup)
        cal = asyncio.create_task(sup.rpc_calibrate())
        await _until(lambda: sup.state.label == "calibrating", "calibrating")
        await sup.devices.clock.sleep(0.5)
        world.estop = True                               # the monitor sees it
        await _until(lambda: sup.state.label == "fault", "fault")
        from zenpickd.control import RpcError
        with pytest.raises(RpcError, match=r"calibrate (ended|failed): .*e-stop active"):
            await cal
        await sup.devices.clock.sleep(1.0)
        assert sup.state.label == "fault"                # calibrate did not restore idle
        with pytest.raises(RpcError, match="e-stop still active"):
            await sup.rpc_start()                        # start resets only after the checks
        world.estop = False
        assert (await sup.rpc_start())["state"] == "picking"
        await sup.rpc_stop()
        sup.request_stop()
        await run

    asyncio.run(main())


def test_pause_waits_for_the_pick_and_calibrate_is_refused_while_paused(tmp_path):
    async def main():
        sup, world = kinematic_supervisor(tmp_path, p_hold=1.0)
        world.tagger = MOTION_OWNER.get
        run = await _up(sup)
        await sup.rpc_start()
        await _until(lambda: sup.picker is not None and sup.picker.phase is Phase.DESCEND,
                     "a pick in flight")
        out = await sup.rpc_pause()
        assert out == {"state": "paused"}
        n = len(world.commands)
        from zenpickd.control import RpcError
        with pytest.raises(RpcError, match="calibrate needs state idle, not paused"):
            await sup.rpc_calibrate()
        await sup.devices.clock.sleep(2.0)
        assert world.commands[n:] == []                  # paused: nothing moves
        await sup.rpc_resume()
        await _until(lambda: len(world.commands) > n, "picking again")
        stop = await sup.rpc_stop()
        assert stop == {"state": "idle"}
        # the stopped job parked at gantry.park, as its last command
        last = [c for c in world.commands if c.kind == "gantry"][-1]
        park = {"x": 0.75, "y": 1.3, "z": 0.6, "yaw": last.value["yaw"]}
        assert last.value == pytest.approx(park)
        owners = {c.task for c in world.commands}
        assert all(o and o.startswith("job-") for o in owners), owners
        sup.request_stop()
        await run

    asyncio.run(main())


def test_unhomed_gantry_waits_for_home_when_home_on_start_is_off(tmp_path):
    async def main():
        sup, world = kinematic_supervisor(tmp_path, gantry={"home_on_start": False})
        run = await _up(sup)
        st = await sup.rpc_status()
        assert st["state"] == "idle" and st["homed"] is False
        assert world.commands == []                      # nothing moved at start
        out = await sup.rpc_home()
        assert out["homed"] is True and sup.state.label == "idle"
        sup.request_stop()
        await run

    asyncio.run(main())


def _record_world(world) -> list:
    """Wrap the pybullet world's motion entry points to record what reaches them."""
    log: list = []
    g = world.gantry
    cmd, path = g.command, g.command_plan
    grip, belt = world.set_gripper_opening, world.set_belt_speed

    def command(target, speed=1.0):
        log.append(("gantry", dict(target), MOTION_OWNER.get()))
        return cmd(target, speed)

    def command_plan(plan):
        log.append(("gantry_path", plan.arrivals, MOTION_OWNER.get()))
        return path(plan)

    def set_gripper_opening(w):
        log.append(("gripper", w, MOTION_OWNER.get()))
        return grip(w)

    def set_belt_speed(v):
        if v > 0:
            log.append(("belt", v, MOTION_OWNER.get()))
        return belt(v)

    g.command, g.command_plan = command, command_plan
    world.set_gripper_opening, world.set_belt_speed = set_gripper_opening, set_belt_speed
    return log


def _pybullet_config(tmp_path):
    """The sim cell's config (25 objects, seed 3, no training, every handle worth a try)."""
    from pathlib import Path

    from zenpickd import config as cfgmod

    root = Path(__file__).resolve().parents[1]
    return cfgmod.load(root / "config" / "sim.toml", {
        "cell": {"state_dir": str(tmp_path / "s"), "runtime_dir": str(tmp_path / "r"),
                 "autostart": False},
        "learning": {"schedule": "never"}, "sim": {"objects": 25, "seed": 3},
        "picking": {"low_score": 0.0}})


async def _pybullet_cell(cfg):
    """(Supervisor, world, the world's motion log, the daemon's task, seen): the daemon
    on the pybullet sim with its true calibration, idle; ``seen`` gets the log's
    length at each entry into FAULT."""
    from zenpickd.calibration import ProjectiveCalibration
    from zenpickd.supervisor import Supervisor
    from zenpickd.wiring import build_devices

    devices = await asyncio.to_thread(build_devices, cfg)
    world = devices.world
    cfg.cell.state_dir.mkdir(parents=True)
    ProjectiveCalibration(matrix=world.true_projective_matrix(), rms=0.0,
                          max_residual=0.0).save(cfg.calibration_path)
    log = _record_world(world)
    sup = Supervisor(cfg, devices=devices)
    run = asyncio.create_task(sup.run())
    await _until(lambda: sup.state.label in ("idle", "fault"), "idle", 120)
    seen: list[int] = []
    sup.state.listeners.append(
        lambda t: seen.append(len(log)) if t.request == "fault" else None)
    return sup, world, log, run, seen


@pytest.mark.parametrize("phase", PICK_PHASES, ids=[p.value for p in PICK_PHASES])
def test_safe_stop_in_every_phase_on_the_pybullet_sim(tmp_path, phase):
    cfg = _pybullet_config(tmp_path)

    async def main():
        sup, world, log, run, seen = await _pybullet_cell(cfg)
        loop = asyncio.get_running_loop()
        stops: list[asyncio.Task] = []
        sup.picker.on_phase.append(lambda p: p is phase and not stops and stops.append(
            loop.create_task(sup.safe_stop(f"injected in {p.value}"))))
        await sup.rpc_start()
        # a pick that never reaches the phase (nothing held) just goes on to the next
        await _until(lambda: seen, f"a fault in {phase.value}", 150)
        await _until(lambda: sup._job_task is None, "the job to end")
        # the halt lands at the end of the world step in flight (the lockstep's grain)
        await stops[0]
        n = seen[0]
        with world.lock:
            pose = dict(world.gantry.position)
        await sup.devices.clock.sleep(2.0)
        assert log[n:] == [], f"after the stop in {phase.value}: {log[n:]}"
        assert not world.gantry.moving
        assert world.gantry.position == pytest.approx(pose, abs=1e-9)
        assert world.belt_speed == 0.0
        sup.request_stop()
        assert await run == 0
        world.close()

    asyncio.run(main())


def test_low_disk_pauses_picking_cleanly_and_refuses_to_resume(tmp_path):
    async def main():
        sup, world = kinematic_supervisor(tmp_path, p_hold=1.0, disk={"period": 0.05})
        world.tagger = MOTION_OWNER.get
        run = await _up(sup)
        await sup.rpc_start()
        await _until(lambda: sup.stats.picks >= 2, "picking")
        sup.disk.pause_free = 2**62              # the state directory's disk is "full"
        sup.disk.warn_free = 2**62
        await _until(lambda: sup.state.label == "paused", "paused at a safe point")
        n = len(world.commands)
        from zenpickd.control import RpcError
        for call in (sup.rpc_resume(), sup.rpc_start()):
            with pytest.raises(RpcError, match=r"refused: .* MB free on .* < disk.pause_free"):
                await call
        st = await sup.rpc_status()
        assert "picking paused" in st["disk"]["warning"] and st["state"] == "paused"
        await sup.devices.clock.sleep(1.0)
        assert world.commands[n:] == []
        sup.disk.pause_free = sup.disk.warn_free = 0   # space again
        assert (await sup.rpc_resume())["state"] == "picking"
        await sup.rpc_stop()
        sup.request_stop()
        await run

    asyncio.run(main())


class _Datagrams:
    """A NOTIFY_SOCKET: what the daemon tells systemd."""

    def __init__(self, tmp_path):
        import socket

        self.path = tmp_path / "notify.sock"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(self.path))
        self.sock.setblocking(False)

    def read(self) -> list[str]:
        out = []
        while True:
            try:
                out.append(self.sock.recv(4096).decode())
            except BlockingIOError:
                return out


@pytest.mark.parametrize("job", ["homing", "calibrating"])
def test_a_fault_in_a_bring_up_job_waits_in_fault_and_still_reports_ready(tmp_path, job):
    from zenpickd.notify import Notifier

    async def main():
        sock = _Datagrams(tmp_path)
        sections = {"cell": {"autostart": job == "calibrating"}}
        sup, world = kinematic_supervisor(tmp_path, **sections)
        sup.notifier = Notifier(str(sock.path))
        if job == "calibrating":
            sup._make_planner_fn = None          # no calibration file: autocalibration runs
        seen = []
        sup.state.listeners.append(lambda t: seen.append(t.new[1].value))
        run = asyncio.create_task(sup.run())
        await _until(lambda: job in seen, f"bring-up {job}")
        world.estop = True
        await _until(lambda: sup.state.label == "fault", "fault")
        await _until(lambda: any(d.startswith("READY=1") for d in sock.read()) or
                     run.done(), "READY=1")
        assert not run.done(), "run() ended (raised?) after a fault in bring-up"
        n = len(world.commands)
        await sup.devices.clock.sleep(1.0)
        assert world.commands[n:] == []
        world.estop = False
        await sup.rpc_estop_reset()
        assert sup.state.label == "idle"
        sup.request_stop()
        assert await run == 0

    asyncio.run(main())


def test_an_unexpected_error_in_the_picking_job_is_a_safe_stop(tmp_path):
    async def main():
        sup, world = kinematic_supervisor(tmp_path)
        run = await _up(sup)
        await sup.rpc_start()
        await _until(lambda: sup.stats.picks >= 1, "picking")

        def broken(depth, model, rng):
            raise ValueError("Input X contains NaN")

        sup.planner.plan = broken
        await _until(lambda: sup.state.label == "fault", "fault")
        assert "ValueError('Input X contains NaN')" in sup.fault
        # the safe stop halts the devices after it entered FAULT
        await _until(lambda: world.belt_speed == 0.0, "the belt halted", 5.0)
        sup.request_stop()
        await run

    asyncio.run(main())


def test_a_stop_during_bring_up_homing_ends_it_and_nothing_starts(tmp_path):
    async def main():
        sup, world = kinematic_supervisor(tmp_path, cell={"autostart": True})
        world.tagger = MOTION_OWNER.get
        world.gantry.position.update({"x": 0.0, "y": 0.0, "z": 0.0})   # far from home
        # slow axes: homing lasts ~30 simulated s, far longer than the world can step
        # between two polls of the state below (the steps run as fast as they can)
        world.gantry.limits = {ax: (0.05, 1.0) for ax in ("x", "y", "z", "yaw")}
        run = asyncio.create_task(sup.run())
        await _until(lambda: sup.state.label == "homing", "bring-up homing")
        await sup.devices.clock.sleep(0.1)
        await sup.rpc_stop()
        await _until(lambda: sup.state.label in ("idle", "fault"), "bring-up done")
        assert sup.state.label == "idle" and not sup.devices.gantry.homed
        n = len(world.commands)
        await sup.devices.clock.sleep(1.0)
        assert world.commands[n:] == [] and not world.gantry.moving   # no autostart
        sup.request_stop()
        await run

    asyncio.run(main())


def test_a_fault_during_the_reset_keeps_the_cell_in_fault(tmp_path):
    async def main():
        sup, _ = kinematic_supervisor(tmp_path)
        run = await _up(sup)
        await sup.safe_stop("first")
        real = sup.devices.plc.estop
        calls = []

        async def estop():                       # a second fault while the reset checks
            calls.append(1)
            if len(calls) == 1:
                sup._faults += 1                 # as a monitor's safe stop would count it
                sup.fault = "second"
            return await real()

        sup.devices.plc.estop = estop
        from zenpickd.control import RpcError
        with pytest.raises(RpcError, match="a new fault during the reset: second"):
            await sup.rpc_estop_reset()
        assert sup.state.label == "fault"
        assert sup.devices.gantry.latch.latched
        sup.request_stop()
        await run

    asyncio.run(main())


def test_a_handle_out_of_reach_is_skipped_and_nothing_moves(tmp_path):
    async def main():
        sup, world = kinematic_supervisor(tmp_path, gantry={"travel": {"x": [0.0, 1.0]},
                                                            "chute": [0.75, 1.3, 0.45],
                                                            "park": [0.75, 1.3, 0.6]},
                                          grid={"nx": 200})
        world.tagger = MOTION_OWNER.get
        run = await _up(sup)
        from zenpickd.perception.policy import Choice

        plan = sup.planner.plan

        def far(depth, model, rng):              # the handle lies beyond x travel
            p = plan(depth, model, rng)
            p.chosen = dict(p.chosen, x=1.2)
            p.choice = Choice(index=0, score=None, reason="test")
            return p

        sup.planner.plan = far
        n = len(world.commands)
        results = []
        sup.observers.append(lambda s, r: results.append(r))
        await sup.rpc_start()
        await _until(lambda: len(results) >= 2, "two decisions")
        await sup.rpc_stop()
        assert all(r.verdict == "nothing" and r.reason == "out_of_reach" for r in results)
        moves = [c for c in world.commands[n:] if c.kind == "gantry"]
        assert all(c.value["x"] <= 1.0 for c in moves)           # only the park
        assert sup.stats.total_attempts == 0
        sup.request_stop()
        await run

    asyncio.run(main())


def test_calibration_moves_in_the_configured_volume_after_a_background_at_park(tmp_path):
    async def main():
        sup, world = kinematic_supervisor(
            tmp_path, gantry={"park": [0.75, 1.3, 0.6]},
            calibration={"points": 27, "z_range": [0.1, 0.3]}, grid={"x0": 0.1, "nx": 200})
        world.tagger = MOTION_OWNER.get
        run = await _up(sup)
        vol = sup.cfg.calibration_volume()
        assert vol["x_range"] == pytest.approx((0.2, 1.0))       # the grid, 10 % inside
        assert vol["y_range"] == pytest.approx((0.1, 0.9))
        from zenpickd.control import RpcError
        with pytest.raises(RpcError, match="sphere found at only 0 of 27"):
            await sup.rpc_calibrate()                            # a flat world: no sphere
        moves = [c.value for c in world.commands
                 if c.kind == "gantry" and c.task.startswith("job-calibrate")]
        assert moves[0] == pytest.approx({"x": 0.75, "y": 1.3, "z": 0.6, "yaw": 0.0})
        grid = moves[1:-1]
        assert len(grid) == 27 and moves[-1] == moves[0]        # back to park at the end
        offset = 0.025 + 0.005                                   # sphere centre below the tips
        for m in grid:
            assert 0.2 - 1e-9 <= m["x"] <= 1.0 + 1e-9 and 0.1 - 1e-9 <= m["y"] <= 0.9 + 1e-9
            assert 0.1 - 1e-9 <= m["z"] - offset <= 0.3 + 1e-9
        assert sup.state.label == "idle"                         # a failed calibration is no fault
        sup.request_stop()
        await run

    asyncio.run(main())


def test_every_numba_kernel_releases_the_gil():
    import importlib
    import pkgutil

    import numba.core.registry

    import zenpickd.perception as perception

    kernels = []
    for m in pkgutil.iter_modules(perception.__path__):
        mod = importlib.import_module(f"zenpickd.perception.{m.name}")
        for name, obj in vars(mod).items():
            if isinstance(obj, numba.core.registry.CPUDispatcher):
                kernels.append((m.name, name, obj.targetoptions.get("nogil", False)))
    assert len(kernels) >= 10
    assert [k for k in kernels if not k[2]] == []


def test_a_store_that_fails_keeps_the_attempt_pauses_and_stores_it_on_resume(tmp_path):
    import sqlite3

    async def main():
        sup, _ = kinematic_supervisor(tmp_path, p_hold=1.0)
        run = await _up(sup)
        await sup.rpc_start()
        await _until(lambda: sup.stats.picks >= 1, "a pick")
        real = sup.store.record
        full = [True]

        def record(att):
            if full[0]:
                raise sqlite3.OperationalError("database or disk is full")
            return real(att)

        sup.store.record = record
        await _until(lambda: sup.state.label == "paused", "paused by the store failure")
        st = await sup.rpc_status()
        assert st["store"]["held_in_memory"] >= 1
        assert "disk is full" in st["store"]["failure"]
        held = st["store"]["held_in_memory"]
        from zenpickd.control import RpcError
        with pytest.raises(RpcError, match=r"resume refused: the attempt store still fails"):
            await sup.rpc_resume()
        stored = await sup.in_store(sup.store.count)
        full[0] = False                                  # space again
        assert (await sup.rpc_resume())["state"] == "picking"
        assert await sup.in_store(sup.store.count) >= stored + held     # nothing lost
        await sup.rpc_stop()
        sup.request_stop()
        await run

    asyncio.run(main())


def test_disk_below_the_warning_level_warns_and_picking_goes_on(tmp_path):
    async def main():
        sup, _ = kinematic_supervisor(tmp_path, disk={"period": 0.05})
        run = await _up(sup)
        sup.disk.warn_free, sup.disk.pause_free = 2**62, 0
        await sup.rpc_start()
        await _until(lambda: sup.disk.warning is not None, "the warning")
        n = sup.stats.picks
        await _until(lambda: sup.stats.picks >= n + 3, "picking goes on")
        st = await sup.rpc_status()
        assert st["state"] == "picking" and "< disk.warn_free" in st["disk"]["warning"]
        assert "paused" not in st["disk"]["warning"]
        await sup.rpc_stop()
        sup.request_stop()
        await run

    asyncio.run(main())


@pytest.mark.parametrize("delay", [0.0, 0.01, 0.03])
def test_a_safe_stop_in_a_blended_descent_with_the_fingers_opening_stops_both(tmp_path, delay):
    """The descent queued with the approach while the fingers move to the handle's
    opening (two devices in motion for one step): a safe stop there leaves
    nothing moving and nothing sent, and only a reset leaves FAULT."""
    async def main():
        sup, world = kinematic_supervisor(tmp_path, p_hold=1.0)
        world.tagger = MOTION_OWNER.get
        run = await _up(sup)
        safe_z = sup.cfg.gantry.safe_z
        at_fault: list[int] = []
        sup.state.listeners.append(
            lambda t: at_fault.append(len(world.commands)) if t.request == "fault" else None)
        loop = asyncio.get_running_loop()
        stops: list[asyncio.Task] = []

        def inject(p):
            gantry = [c for c in world.commands if c.kind == "gantry"]
            blended = p is Phase.APPROACH and gantry and gantry[-1].value["z"] < safe_z - 0.05
            if blended and not stops:             # the path ends at the grasp: blended
                loop.call_later(delay, lambda: stops.append(loop.create_task(
                    sup.safe_stop("injected in a blended descent"))))

        await sup.rpc_start()
        await _until(lambda: sup.picker is not None, "picker")
        sup.picker.on_phase.append(inject)
        await _until(lambda: at_fault, "a blended descent and the fault in it", 60)
        await _until(lambda: stops and sup._job_task is None, "the job to end")
        await stops[0]
        n = at_fault[0]
        with world.lock:
            pose = dict(world.gantry.position)
        await sup.devices.clock.sleep(3.0)
        assert world.commands[n:] == [], world.commands[n:]     # no gantry, no gripper
        assert not world.gantry.moving and world.gantry.position == pose
        assert sup.state.label == "fault"
        with pytest.raises(RpcError):                 # calibrate cannot clear it
            await sup.rpc_calibrate()
        assert sup.state.label == "fault" and world.commands[n:] == []
        await sup.rpc_estop_reset()
        assert sup.state.label == "idle" and world.commands[n:] == []
        sup.request_stop()
        assert await run == 0

    asyncio.run(main())


def test_a_safe_stop_while_the_descent_overlaps_the_travel_leaves_nothing_moving(tmp_path):
    """Over the pile the descent begins while the gantry still travels (x-y and z
    in motion together, on the pybullet sim with a real heightmap): a safe stop
    there freezes the gantry, sends nothing after it and holds FAULT."""
    cfg = _pybullet_config(tmp_path)
    safe_z = cfg.gantry.safe_z

    async def main():
        sup, world, log, run, seen = await _pybullet_cell(cfg)
        stops: list[asyncio.Task] = []
        caught: list[dict] = []

        async def watch():
            while not stops:
                with world.lock:
                    p, v = dict(world.gantry.position), world.gantry.velocity()
                if (sup.picker.phase is Phase.APPROACH and p["z"] < safe_z - 0.03
                        and (v["x"] ** 2 + v["y"] ** 2) ** 0.5 > 0.1 and v["z"] < 0):
                    caught.append({"pose": p, "v": v})
                    stops.append(asyncio.create_task(sup.safe_stop("injected in the overlap")))
                    return
                await asyncio.sleep(0.0005)

        await sup.rpc_start()
        watcher = asyncio.create_task(watch())
        await _until(lambda: seen, "a fault while the descent overlaps the travel", 150)
        await _until(lambda: sup._job_task is None, "the job to end")
        await stops[0]
        await watcher
        n = seen[0]
        with world.lock:
            pose = dict(world.gantry.position)
        await sup.devices.clock.sleep(2.0)
        assert caught and caught[0]["pose"]["z"] < safe_z - 0.03
        assert log[n:] == [], f"after the stop in the overlap: {log[n:]}"
        assert not world.gantry.moving
        assert world.gantry.position == pytest.approx(pose, abs=1e-9)
        assert sup.state.label == "fault"
        with pytest.raises(RpcError):                 # calibrate cannot clear it
            await sup.rpc_calibrate()
        assert sup.state.label == "fault" and log[n:] == []
        await sup.rpc_estop_reset()                   # only a reset leaves FAULT ...
        assert sup.state.label == "idle"
        await sup.devices.clock.sleep(1.0)
        assert log[n:] == []                          # ... and moves nothing by itself
        sup.request_stop()
        assert await run == 0
        world.close()

    asyncio.run(main())
