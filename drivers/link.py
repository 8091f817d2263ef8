"""Link bookkeeping shared by the wire drivers: reconnect backoff and health.

A driver keeps one ``Link``: it records failures and successes, says how
long to wait before the next connection attempt (exponential backoff with
a cap) and turns its state into a ``Health``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from drivers.health import Health, HealthState


@dataclass
class Backoff:
    """Exponential backoff: ``first`` s, doubled per failure, capped at ``cap`` s."""

    first: float = 0.05
    cap: float = 2.0
    failures: int = 0

    def delay(self) -> float:
        if self.failures == 0:
            return 0.0
        return min(self.cap, self.first * 2.0 ** (self.failures - 1))

    def failed(self) -> None:
        self.failures += 1

    def reset(self) -> None:
        self.failures = 0


@dataclass
class Link:
    """Connection state of one device link, with backoff and health."""

    device: str
    backoff: Backoff = field(default_factory=Backoff)
    state: HealthState = HealthState.OFFLINE
    detail: str = "not connected"
    last_failure: float = 0.0

    def up(self, detail: str = "") -> None:
        self.state, self.detail = HealthState.OK, detail
        self.backoff.reset()

    def degraded(self, detail: str) -> None:
        if self.state is HealthState.OK:
            self.state, self.detail = HealthState.DEGRADED, detail

    def down(self, detail: str, state: HealthState = HealthState.FAULT) -> None:
        self.state, self.detail = state, detail
        self.backoff.failed()
        self.last_failure = time.monotonic()

    def retry_in(self) -> float:
        """Seconds until a reconnect attempt is allowed (0 = now)."""
        return max(0.0, self.last_failure + self.backoff.delay() - time.monotonic())

    def health(self) -> Health:
        return Health(self.state, self.detail)
