"""Health of one device, as every driver reports it."""

from __future__ import annotations

import enum
from dataclasses import dataclass


class HealthState(enum.Enum):
    OK = "ok"
    CONNECTING = "connecting"
    DEGRADED = "degraded"   # works, but something is off (retries, lag)
    FAULT = "fault"         # not usable until reset/reconnect
    OFFLINE = "offline"     # not connected (yet)


@dataclass(frozen=True)
class Health:
    """``state`` plus a short human reason naming what is wrong."""

    state: HealthState
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.state is HealthState.OK

    def as_dict(self) -> dict[str, str]:
        return {"state": self.state.value, "detail": self.detail}
