"""Product speed, the parts that make a cycle honest and short: compute time is
charged on the sim clock, the camera delivers frames at its own rate, the
next decision is made during the carry and used only when it is still good,
and the lift flows into the carry without a stop."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from cellkit import kinematic_supervisor
from test_stop_contract import _until, _up

from drivers.camera.sim import SimCamera
from drivers.sim.kinematic import KinematicWorld
from drivers.sim.lockstep import SimClock


def test_the_sim_clock_charges_computing_and_a_fixed_latency_overrides_it():
    w = KinematicWorld()
    measured = SimClock(w)
    assert measured.compute_time(0.123) == 0.123
    fixed = SimClock(w, compute_latency=0.05)
    assert fixed.compute_time(0.5) == 0.05
    t0 = w.t
    asyncio.run(fixed.charge(0.2))
    assert w.t - t0 == pytest.approx(0.2, abs=w.config.physics_dt)
    assert fixed.charged == pytest.approx(0.2)
    # 0 only when asked: the old free count, to compare the two
    assert SimClock(w, compute_latency=0.0).compute_time(0.5) == 0.0
    with pytest.raises(ValueError):
        SimClock(w, compute_latency=-1)


def test_the_sim_camera_waits_for_its_next_frame():
    w = KinematicWorld()
    cam = SimCamera(w, frame_rate=30.0)

    async def main():
        await cam.open()
        await SimClock(w).sleep(0.01)
        f = await cam.capture()
        return f.t

    t = asyncio.run(main())
    assert t == pytest.approx(1 / 30, abs=w.config.physics_dt)   # the frame at 33 ms
    assert SimCamera(w, frame_rate=0).fps == 0.0


def test_picks_charge_their_compute_and_prefetch_overlaps_it_with_the_carry(tmp_path):
    async def main():
        sup, _ = kinematic_supervisor(tmp_path, p_hold=1.0, sim={"compute_latency": 0.3},
                                          picking={"prefetch": True})
        sup.devices.clock.compute_latency = 0.3
        run = await _up(sup)
        results = []
        sup.observers.append(lambda s, r: results.append(r))
        await sup.rpc_start()
        await _until(lambda: len(results) >= 6, "six picks")
        await sup.rpc_stop()
        sup.request_stop()
        await run
        return results

    results = asyncio.run(main())
    first, later = results[0], results[1:]
    assert first.phases["charged"] == pytest.approx(0.3)          # nothing to overlap with
    assert not first.prefetched
    pre = [r for r in later if r.prefetched]
    assert len(pre) >= 3, [(r.prefetched, r.reason) for r in later]
    # made during the carry: only what the motion did not cover is charged
    assert all(r.phases["charged"] < 0.3 - 1e-6 for r in pre)


def _picks(tmp_path, n: int, picking: dict, before_start=None):
    async def main():
        sup, _ = kinematic_supervisor(tmp_path, p_hold=1.0, picking=picking)
        run = await _up(sup)
        if before_start is not None:
            before_start(sup)
        results = []
        sup.observers.append(lambda s, r: results.append(r))
        await sup.rpc_start()
        await _until(lambda: len(results) >= n, f"{n} picks")
        state = sup.state.label
        await sup.rpc_stop()
        sup.request_stop()
        await run
        return results, state

    return asyncio.run(main())


@pytest.mark.parametrize("radius, replanned", [(5.0, True), (0.0, False)])
def test_a_prefetched_handle_near_the_last_grasp_is_planned_again(tmp_path, radius, replanned):
    results, _ = _picks(tmp_path, 5, {"replan_radius": radius})
    pre = [r.prefetched for r in results[1:]]
    assert not any(pre) if replanned else any(pre), pre


def test_a_prefetched_frame_older_than_the_bound_is_planned_again(tmp_path):
    results, _ = _picks(tmp_path, 5, {"max_frame_age": 1e-3})
    assert not any(r.prefetched for r in results)


def test_a_failed_background_capture_is_a_fresh_one_not_a_fault(tmp_path):
    from drivers.errors import DeviceTimeout

    def flaky(sup):
        cam, real, calls = sup.devices.camera, sup.devices.camera.capture, [0]

        async def capture(*a, **k):
            calls[0] += 1
            if calls[0] == 2:                # the first background capture
                raise DeviceTimeout("camera", "no frame within 1 s (injected)")
            return await real(*a, **k)

        cam.capture = capture

    results, state = _picks(tmp_path, 4, {}, flaky)
    assert state == "picking"
    assert not results[1].prefetched                 # planned afresh after the failure
    assert all(r.attempted for r in results)


def test_the_lift_flows_into_the_carry(tmp_path):
    async def main():
        sup, world = kinematic_supervisor(tmp_path, p_hold=1.0, picking={"blend": 0.05})
        plans = []
        real = world.gantry.command_plan
        world.gantry.command_plan = lambda plan: (plans.append(plan), real(plan))[1]
        run = await _up(sup)
        results = []
        sup.observers.append(lambda s, r: results.append(r))
        await sup.rpc_start()
        await _until(lambda: len(results) >= 2, "two picks")
        await sup.rpc_stop()
        sup.request_stop()
        await run
        return plans

    plans = asyncio.run(main())
    carries = [p for p in plans if len(p.segments) == 2 and p.segments[0].end.x ==
               p.segments[0].start.x and p.segments[0].end.z > p.segments[0].start.z]
    assert carries, "no lift-and-carry path"
    for p in carries:
        lift, carry = p.segments
        assert carry.t0 < lift.t0 + lift.duration - 1e-6      # overlapped: no stop between
        # still never below the lift's start while it climbs out
        ts = np.linspace(0, p.duration, 400)
        assert min(p.pose(t).z for t in ts) >= lift.start.z - 1e-9
