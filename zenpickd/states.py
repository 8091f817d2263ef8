"""The cell's two states and the one table of allowed transitions.

Two states, not one enum (Moonraker's ``KlippyState`` beside its job state):

- ``Machine`` — the daemon's life and safety: STARTING (bring-up), READY,
  FAULT (after a safe stop, with its reason; only a reset leaves it),
  STOPPING (shutdown).
- ``Job`` — what owns motion now: NONE, HOMING, CALIBRATING, PICKING,
  PAUSING (picking, stopping at the next safe point), PAUSED, ENDING (a
  stopped job finishing: the pick in flight ends, then the gantry parks).

At most one job runs, and only a job moves the cell: every request that
starts one is allowed only from ``Job.NONE`` (or resumes the same picking
job), and the job is NONE again only once the job's task has ended
(``job_done``), never while it still runs. ``TABLE`` maps (machine, job,
request) to the new pair; a pair with no entry for a request is refused
with ``refusal()``'s reason. ``CellState`` checks every change against the
table in ``apply`` and tells its listeners (old, new, request, detail), so
each transition is one event.

``python -m zenpickd.states`` prints the table as Markdown (it is in
docs/architecture.md, and a test keeps the two equal).
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass


class Machine(enum.Enum):
    STARTING = "starting"
    READY = "ready"
    FAULT = "fault"
    STOPPING = "stopping"


class Job(enum.Enum):
    NONE = "none"
    HOMING = "homing"
    CALIBRATING = "calibrating"
    PICKING = "picking"
    PAUSING = "pausing"
    PAUSED = "paused"
    ENDING = "ending"


M, J = Machine, Job

#: Requests from the control socket (an operator or a script).
CONTROL_REQUESTS = ("start", "stop", "pause", "resume", "calibrate", "home", "estop_reset")
#: Events from inside the daemon.
INTERNAL_EVENTS = ("ready", "fault", "safe_point", "job_done", "shutdown")

_PICK = (J.PICKING, J.PAUSING, J.PAUSED)

#: (machine, job, request) -> (machine, job). Absent: refused.
TABLE: dict[tuple[Machine, Job, str], tuple[Machine, Job]] = {
    # bring-up: homing and autocalibration run as jobs while STARTING
    (M.STARTING, J.NONE, "home"): (M.STARTING, J.HOMING),
    (M.STARTING, J.NONE, "calibrate"): (M.STARTING, J.CALIBRATING),
    (M.STARTING, J.NONE, "ready"): (M.READY, J.NONE),
    # operator requests when ready
    (M.READY, J.NONE, "start"): (M.READY, J.PICKING),
    (M.READY, J.PICKING, "start"): (M.READY, J.PICKING),
    (M.READY, J.PAUSING, "start"): (M.READY, J.PICKING),
    (M.READY, J.PAUSED, "start"): (M.READY, J.PICKING),
    (M.READY, J.NONE, "stop"): (M.READY, J.NONE),
    (M.STARTING, J.NONE, "stop"): (M.STARTING, J.NONE),   # no autostart then
    (M.READY, J.NONE, "home"): (M.READY, J.HOMING),
    (M.READY, J.NONE, "calibrate"): (M.READY, J.CALIBRATING),
    (M.READY, J.PICKING, "pause"): (M.READY, J.PAUSING),
    (M.READY, J.PAUSING, "pause"): (M.READY, J.PAUSING),
    (M.READY, J.PAUSED, "pause"): (M.READY, J.PAUSED),
    (M.READY, J.PAUSING, "resume"): (M.READY, J.PICKING),
    (M.READY, J.PAUSED, "resume"): (M.READY, J.PICKING),
    (M.READY, J.PAUSING, "safe_point"): (M.READY, J.PAUSED),
    (M.READY, J.NONE, "estop_reset"): (M.READY, J.NONE),
    # a fault is left only by a reset (start from FAULT resets first)
    (M.FAULT, J.NONE, "estop_reset"): (M.READY, J.NONE),
    (M.FAULT, J.NONE, "stop"): (M.FAULT, J.NONE),
}
for _j in (J.HOMING, J.CALIBRATING, *_PICK, J.ENDING):
    # stop ends any job (picking at its next safe point, the others at once);
    # the job is NONE only when its task has ended
    TABLE[(M.READY, _j, "stop")] = (M.READY, J.ENDING)
    TABLE[(M.READY, _j, "job_done")] = (M.READY, J.NONE)
for _j in (J.HOMING, J.CALIBRATING, J.ENDING):
    # bring-up's jobs stop as any (the rest of bring-up then starts no other job)
    TABLE[(M.STARTING, _j, "stop")] = (M.STARTING, J.ENDING)
    TABLE[(M.STARTING, _j, "job_done")] = (M.STARTING, J.NONE)
for _m in (M.STARTING, M.READY, M.FAULT):
    for _j in Job:
        if _m is M.FAULT and _j is not J.NONE:
            continue
        TABLE[(_m, _j, "fault")] = (M.FAULT, J.NONE)
        TABLE[(_m, _j, "shutdown")] = (M.STOPPING, J.NONE)
TABLE[(M.FAULT, J.NONE, "job_done")] = (M.FAULT, J.NONE)

#: The states that can exist.
STATES: tuple[tuple[Machine, Job], ...] = (
    (M.STARTING, J.NONE), (M.STARTING, J.HOMING), (M.STARTING, J.CALIBRATING),
    (M.STARTING, J.ENDING),
    (M.READY, J.NONE), (M.READY, J.HOMING), (M.READY, J.CALIBRATING),
    (M.READY, J.PICKING), (M.READY, J.PAUSING), (M.READY, J.PAUSED), (M.READY, J.ENDING),
    (M.FAULT, J.NONE), (M.STOPPING, J.NONE),
)


def label(machine: Machine, job: Job) -> str:
    """The one-word state operators see: fault/starting/stopping win, else the job
    (``idle`` for none)."""
    if machine is M.FAULT or machine is M.STOPPING:
        return machine.value
    if job is J.NONE:
        return "starting" if machine is M.STARTING else "idle"
    return job.value


def refusal(machine: Machine, job: Job, request: str) -> str:
    """Why ``request`` is refused in (machine, job)."""
    state = label(machine, job)
    if machine is M.FAULT:
        return (f"{request} refused in fault: reset first (`zenpickctl estop-reset`, or "
                f"`start`, which resets)")
    if machine is M.STOPPING:
        return f"{request} refused: the daemon is stopping"
    if machine is M.STARTING:
        return f"{request} refused while starting (state {state})"
    if request in ("pause",):
        return f"pause refused: not picking (state {state})"
    if request == "resume":
        return f"resume refused: not paused (state {state})"
    if request in ("calibrate", "home"):
        return f"{request} needs state idle, not {state}: stop first"
    return f"{request} refused in state {state}"


class Refused(Exception):
    """A request the table does not allow; the message says why."""


@dataclass(frozen=True)
class Transition:
    old: tuple[Machine, Job]
    new: tuple[Machine, Job]
    request: str
    detail: str = ""


Listener = Callable[[Transition], None]


class CellState:
    """The current (machine, job) and the one place it changes."""

    def __init__(self) -> None:
        self.machine = M.STARTING
        self.job = J.NONE
        self.listeners: list[Listener] = []
        self.history: list[Transition] = []
        self.keep = 200

    @property
    def pair(self) -> tuple[Machine, Job]:
        return self.machine, self.job

    @property
    def label(self) -> str:
        return label(self.machine, self.job)

    def allowed(self, request: str) -> bool:
        return (self.machine, self.job, request) in TABLE

    def check(self, request: str) -> tuple[Machine, Job]:
        """The pair ``request`` leads to; Refused if the table has no entry."""
        new = TABLE.get((self.machine, self.job, request))
        if new is None:
            raise Refused(refusal(self.machine, self.job, request))
        return new

    def apply(self, request: str, detail: str = "") -> Transition:
        """Make the table's transition for ``request`` (Refused if none) and tell
        the listeners. A transition to the same pair is still an event."""
        new = self.check(request)
        t = Transition(self.pair, new, request, detail)
        self.machine, self.job = new
        self.history.append(t)
        del self.history[:-self.keep]
        for fn in list(self.listeners):
            try:
                fn(t)
            except Exception:  # a listener must not break a transition
                pass
        return t


def markdown_table() -> str:
    """The transition table as Markdown: one row per state, one column per request."""
    reqs = [*CONTROL_REQUESTS, *INTERNAL_EVENTS]
    head = "| state (machine, job) | " + " | ".join(f"`{r}`" for r in reqs) + " |"
    rows = [head, "|" + "---|" * (len(reqs) + 1)]
    for m, j in STATES:
        cells = []
        for r in reqs:
            new = TABLE.get((m, j, r))
            cells.append("—" if new is None else (
                "=" if new == (m, j) else label(*new)))
        rows.append(f"| {label(m, j)} ({m.value}, {j.value}) | " + " | ".join(cells) + " |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(markdown_table())
