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
    """``drivers.clock.Clock`` on simulated time: ``await sleep(dt)`` steps the world.

    The world does not move while the daemon computes (a capture, a plan), so
    ``charge(dt)`` lets that time pass on the sim clock as it would on a cell:
    the measured wall time (``compute_latency`` None, the default), or
    ``compute_latency`` s when one is configured (a machine-independent figure;
    0 is the old free computing, only to compare the two counts).
    ``charged`` sums what was charged."""

    def __init__(self, world, compute_latency: float | None = None) -> None:
        self.world = world
        if compute_latency is not None and not compute_latency >= 0:
            raise ValueError(f"compute_latency must be >= 0 s, got {compute_latency}")
        self.compute_latency = compute_latency
        self.charged = 0.0

    def now(self) -> float:
        return self.world.t

    async def sleep(self, dt: float) -> None:
        await advance(self.world, dt)

    def compute_time(self, measured: float) -> float:
        return self.compute_latency if self.compute_latency is not None else max(0.0, measured)

    async def charge(self, dt: float) -> None:
        self.charged += max(0.0, dt)
        await advance(self.world, max(0.0, dt))
