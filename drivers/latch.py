"""The stop latch every device that moves something holds.

A stop holds until a deliberate reset (IEC 60204-1's stop categories are
the model): ``stop(reason)`` halts the device and latches; while latched
every motion request (a move, homing, a gripper command, a belt run)
raises ``DeviceLatched`` at once, naming the device and the reason, and
never reaches the wire. Only ``release()`` clears the latch; the daemon
calls it from ``estop-reset`` after its checks. Halting (``stop``,
``belt_halt``) and reading (poses, sensors) are always allowed.
"""

from __future__ import annotations

import abc

from drivers.errors import DeviceLatched


class StopLatch:
    """Latched stop state of one device; the first reason is kept until released."""

    def __init__(self, device: str) -> None:
        self.device = device
        self.reason: str | None = None

    @property
    def latched(self) -> bool:
        return self.reason is not None

    def set(self, reason: str) -> None:
        if self.reason is None:
            self.reason = str(reason) or "stop"

    def release(self) -> None:
        self.reason = None

    def check(self, what: str) -> None:
        """Raise DeviceLatched if latched: ``what`` names the refused request."""
        if self.reason is not None:
            raise DeviceLatched(self.device, f"{what} refused: stop latched ({self.reason}); "
                                             "a reset must release it first")


class Latching(abc.ABC):
    """Base of every motion device: ``stop`` latches and halts, ``release`` clears.

    Backends implement ``_halt()`` (stop what moves now; a motion request in
    progress must end with a DeviceError) and check ``self.latch`` before
    anything reaches the wire; the device interfaces above do that check in
    their public methods, so a backend only writes hooks.
    """

    name: str = "device"
    _latch: StopLatch | None = None
    _stop_count: int = 0

    @property
    def latch(self) -> StopLatch:
        if self._latch is None or self._latch.device != self.name:
            old = self._latch
            self._latch = StopLatch(self.name)
            if old is not None:
                self._latch.reason = old.reason
        return self._latch

    @property
    def stop_count(self) -> int:
        """How many times ``stop`` was called: a wait started before a stop
        compares it to end with an error."""
        return self._stop_count

    def latch_now(self, reason: str) -> None:
        """Latch at once, without waiting for anything: every later request is
        refused, and every wait that began before ends (``stop_count``). The safe
        stop latches every device this way before it halts any of them."""
        self.latch.set(reason)
        self._stop_count += 1

    async def stop(self, reason: str = "stop requested") -> None:
        """Latch, then halt now (idempotent, safe in any state). The latch is
        set even when halting fails; the halt's error propagates."""
        self.latch_now(reason)
        await self._halt()

    async def halt(self) -> None:
        """Stop motion now without latching: a request in progress ends with a
        DeviceError, the next one is allowed (ending a job, not a fault)."""
        self._stop_count += 1
        await self._halt()

    def release(self) -> None:
        """Clear the latch (after a reset's checks); moves nothing."""
        self.latch.release()

    @abc.abstractmethod
    async def _halt(self) -> None:
        """Stop motion now."""
