"""The transition table itself: what it allows and refuses, as the stop
contract needs it (the property test drives the real daemon)."""

from __future__ import annotations

import pytest

from zenpickd.states import (
    CONTROL_REQUESTS,
    STATES,
    TABLE,
    CellState,
    Job,
    Machine,
    Refused,
)

M, J = Machine, Job


def test_only_a_reset_leaves_fault():
    for (m, j, req), new in TABLE.items():
        if m is M.FAULT and new[0] not in (M.FAULT, M.STOPPING):
            assert req == "estop_reset", (m, j, req, new)


def test_a_job_starts_only_from_no_job_and_every_state_can_fault_and_stop():
    jobs = {J.HOMING, J.CALIBRATING, J.PICKING}
    for (m, j, req), (_, j2) in TABLE.items():
        if j2 in jobs and j2 is not j:
            assert j is J.NONE or (j2 is J.PICKING and j in (J.PAUSING, J.PAUSED)), (m, j, req)
    for m, j in STATES:
        if m is not M.STOPPING:
            assert (m, j, "fault") in TABLE and TABLE[(m, j, "fault")] == (M.FAULT, J.NONE)
            assert TABLE[(m, j, "shutdown")] == (M.STOPPING, J.NONE)


def test_calibrate_and_home_only_from_idle_or_bring_up():
    for (m, j, req) in TABLE:
        if req in ("calibrate", "home"):
            assert j is J.NONE and m in (M.READY, M.STARTING)


def test_every_state_reached_is_a_listed_state():
    for new in TABLE.values():
        assert new in STATES


def test_apply_refuses_with_the_reason_and_tells_listeners():
    s = CellState()
    seen = []
    s.listeners.append(seen.append)
    with pytest.raises(Refused, match="start refused while starting"):
        s.apply("start")
    s.apply("ready")
    s.apply("start")
    s.apply("fault", "e-stop")
    for req in CONTROL_REQUESTS:
        if req not in ("estop_reset", "stop"):
            with pytest.raises(Refused, match="reset first"):
                s.apply(req)
    assert s.label == "fault"
    s.apply("estop_reset")
    assert s.label == "idle"
    assert [t.request for t in seen] == ["ready", "start", "fault", "estop_reset"]
    assert seen[2].detail == "e-stop" and seen[2].old == (M.READY, J.PICKING)
