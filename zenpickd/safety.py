"""The safety monitors: e-stop, the PLC's heartbeat (its dead-man feed) and
the event loop's health (systemd's watchdog).

Each is a task that reads its own config and calls the one safe stop
(``safe_stop(reason)``) on a fault; none moves anything. They start as soon
as the devices are connected, before homing, so an e-stop during bring-up
is seen.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable

from zenpickd.logs import get_logger
from zenpickd.notify import Notifier, watchdog_interval

log = get_logger("zenpickd.safety")

SafeStop = Callable[[str], Awaitable[None]]


async def estop_monitor(plc, safe_stop: SafeStop, *, period: float = 0.05,
                        timeout: float = 1.0, in_fault: Callable[[], bool]) -> None:
    """Safe stop when the PLC reports the e-stop (or light curtain), or cannot be read."""
    while True:
        await asyncio.sleep(period)
        try:
            active = await asyncio.wait_for(plc.estop(), timeout)
        except Exception as err:
            if not in_fault():
                await safe_stop(f"plc: cannot read e-stop: {err}")
            await asyncio.sleep(0.5)
            continue
        if active and not in_fault():
            await safe_stop("e-stop active")


async def plc_heartbeat(plc, safe_stop: SafeStop, *, period: float = 0.1,
                        timeout: float = 1.0, in_fault: Callable[[], bool]) -> None:
    """Feed the PLC's dead-man every ``period`` s; a failed feed is a safe stop."""
    while True:
        try:
            await asyncio.wait_for(plc.heartbeat(), timeout)
        except Exception as err:
            if not in_fault():
                await safe_stop(f"plc: heartbeat failed: {err}")
        await asyncio.sleep(period)


class DiskGuard:
    """Watches the free space where the attempts are stored (``shutil.disk_usage``
    every ``period`` s). ``low`` below ``pause_free`` bytes (``on_low`` is called
    once as it goes low: the supervisor pauses picking); ``warning`` below
    ``warn_free``. Thresholds are attributes: a test or an operator tool may
    change them."""

    def __init__(self, path, warn_free: int, pause_free: int, period: float,
                 on_low: Callable[[str], Awaitable[None]]) -> None:
        self.path, self.period, self.on_low = path, period, on_low
        self.warn_free, self.pause_free = warn_free, pause_free
        self.free: int | None = None
        self.low = False
        self.warning: str | None = None

    def check(self) -> None:
        import shutil

        try:
            self.free = shutil.disk_usage(self.path).free
        except OSError as err:
            self.warning = f"cannot read free space of {self.path}: {err}"
            return
        mb = self.free / 2**20
        self.low = self.free < self.pause_free
        if self.low:
            self.warning = (f"{mb:.0f} MB free on {self.path} < disk.pause_free "
                            f"{self.pause_free / 2**20:.0f} MB: picking paused")
        elif self.free < self.warn_free:
            self.warning = (f"{mb:.0f} MB free on {self.path} < disk.warn_free "
                            f"{self.warn_free / 2**20:.0f} MB")
        else:
            self.warning = None

    async def run(self) -> None:
        was_low, said = False, None
        while True:
            self.check()
            kind = "low" if self.low else "warn" if self.warning else None
            if kind != said:                       # log each change once, not every period
                log.warning("disk_space", warning=self.warning, free_bytes=self.free)
                said = kind
            if self.low and not was_low:
                await self.on_low(self.warning or "disk low")
            was_low = self.low
            await asyncio.sleep(self.period)


class LoopHealth:
    """Measures the event loop's lag every ``tick`` s; feeds systemd's watchdog
    (with a status line) while the lag stays below ``lag_fault``; logs lags above
    ``lag_warn``. ``lag`` decays by 10 % a tick after a peak."""

    def __init__(self, notifier: Notifier, status_line: Callable[[], str], *,
                 lag_warn: float, lag_fault: float, tick: float = 0.1) -> None:
        self.notifier, self.status_line = notifier, status_line
        self.lag_warn, self.lag_fault, self.tick = lag_warn, lag_fault, tick
        self.lag = 0.0

    async def run(self) -> None:
        period = watchdog_interval() or 1.0
        last_feed = 0.0
        while True:
            t0 = time.perf_counter()
            await asyncio.sleep(self.tick)
            lag = time.perf_counter() - t0 - self.tick
            self.lag = max(lag, 0.9 * self.lag)
            if lag > self.lag_warn:
                log.warning("event_loop_lag", lag_s=round(lag, 3))
            now = time.monotonic()
            if lag < self.lag_fault and now - last_feed >= period:
                self.notifier.watchdog()
                self.notifier.status(self.status_line())
                last_feed = now
