"""Lockstep stepping of a World from asyncio, and the sim clock.

Simulated devices advance the world only while someone awaits them: a
gantry move steps until the move is done, ``SimClock.sleep`` steps until the
time has passed. Steps run in a worker thread (``asyncio.to_thread``) in
chunks of ``CHUNK`` simulated seconds, so the event loop stays responsive
and several awaiting tasks take turns (one asyncio lock per loop): time
advances as far as the slowest waiter needs, not once per waiter.
"""

from __future__ import annotations

import asyncio
import weakref
from collections.abc import Callable

from drivers.errors import DeviceTimeout

CHUNK = 0.02  # s of simulated time per worker-thread call

_locks: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _step_lock(world) -> asyncio.Lock:
    loop = asyncio.get_running_loop()
    entry = _locks.get(world)
    if entry is None or entry[0] is not loop:
        entry = (loop, asyncio.Lock())
        _locks[world] = entry
    return entry[1]


async def advance_until(world, done: Callable[[], bool], timeout: float, device: str,
                        what: str) -> None:
    """Step ``world`` until ``done()`` is true; DeviceTimeout naming ``device``
    after ``timeout`` simulated seconds."""
    deadline = world.t + timeout
    lock = _step_lock(world)
    while not done():
        if world.t >= deadline - 1e-9:
            raise DeviceTimeout(device, f"{what} not done within {timeout:.3g} s")
        async with lock:
            if done():
                break
            dt = min(CHUNK, max(deadline - world.t, world.config.physics_dt))
            await asyncio.to_thread(world.step, dt)


async def advance(world, dt: float) -> None:
    """Let ``dt`` simulated seconds pass (stepping as needed)."""
    target = world.t + max(0.0, dt)
    lock = _step_lock(world)
    h = world.config.physics_dt
    while world.t < target - 0.5 * h:
        async with lock:
            rest = target - world.t
            if rest < 0.5 * h:
                break
            await asyncio.to_thread(world.step, min(CHUNK, rest))


class SimClock:
    """``drivers.clock.Clock`` on simulated time: ``await sleep(dt)`` steps the world."""

    def __init__(self, world) -> None:
        self.world = world

    def now(self) -> float:
        return self.world.t

    async def sleep(self, dt: float) -> None:
        await advance(self.world, dt)
