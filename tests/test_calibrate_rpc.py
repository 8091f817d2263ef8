"""`calibrate` checks its arguments before anything moves (hostile or mistyped
points), and never replaces a calibration from too few points."""

from __future__ import annotations

import asyncio
import time

import pytest
from cellkit import kinematic_supervisor
from test_stop_contract import _up

from zenpickd.control import INVALID_PARAMS, RpcError


@pytest.mark.parametrize("points", [10**30, -5, 0, 8, 19, 401, 61, 2.5, "60", True])
def test_bad_points_are_refused_at_once_and_nothing_moves(tmp_path, points):
    async def main():
        sup, world = kinematic_supervisor(tmp_path)
        run = await _up(sup)
        n = len(world.commands)
        t0 = time.perf_counter()
        with pytest.raises(RpcError) as e:
            await sup.rpc_calibrate(points=points)
        took = time.perf_counter() - t0
        assert e.value.code == INVALID_PARAMS
        assert "points" in e.value.message
        assert took < 0.5, f"refusing {points!r} took {took:.2f} s"
        assert world.commands[n:] == [] and sup.state.label == "idle"
        sup.request_stop()
        await run

    asyncio.run(main())
