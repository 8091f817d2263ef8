"""Stateful property test of the daemon's states: random sequences of control
requests and injected faults against the real Supervisor on the kinematic
cell (tests/cellkit.py), with the devices recording every command.

Invariants, checked as each command arrives and after every step:
- at no point are two motion owners active: every command comes from the
  one job that runs (``MOTION_OWNER``), and a running job is never NONE;
- FAULT is left only by a reset (``estop_reset``; or the daemon stopping);
- after a fault no motion command reaches a device until that reset.
"""

from __future__ import annotations

import asyncio
import shutil
import tempfile
from pathlib import Path

import pytest
from cellkit import kinematic_supervisor
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule

from zenpickd import logs
from zenpickd.control import RpcError
from zenpickd.jobs import MOTION_OWNER
from zenpickd.states import Job, Machine

pytestmark = pytest.mark.timeout(900)

REQUESTS = ("start", "stop", "pause", "resume", "calibrate", "home", "estop_reset",
            "mode_clean", "mode_continuous", "status")


class Cell(RuleBasedStateMachine):
    def __init__(self) -> None:
        super().__init__()
        logs.configure("critical")
        self.tmp = Path(tempfile.mkdtemp(prefix="zp-prop-"))
        self.loop = asyncio.new_event_loop()
        asyncio.set_event_loop(self.loop)
        self.sup, self.world = kinematic_supervisor(self.tmp, p_hold=0.6)
        self.world.tagger = MOTION_OWNER.get
        self.violations: list[str] = []
        self.commands_in_fault = 0
        self.world.on_command.append(self._on_command)
        self.sup.state.listeners.append(self._on_transition)
        self.calls: list[asyncio.Task] = []
        self.run_task = self.loop.create_task(self.sup.run())
        self._spin_until(lambda: self.sup.state.machine is not Machine.STARTING, 20.0)

    # -- checks as things happen -------------------------------------------------
    def _on_command(self, cmd) -> None:
        sup = self.sup
        job = sup._job_task
        if sup.state.machine is Machine.FAULT:
            self.violations.append(f"command in fault: {cmd}")
        if job is None or job.done() or cmd.task != job.get_name():
            self.violations.append(f"command from {cmd.task}, job task "
                                   f"{None if job is None else job.get_name()}: {cmd}")
        if sup.state.job is Job.NONE:
            self.violations.append(f"command while no job: {cmd}")

    def _on_transition(self, t) -> None:
        if t.old[0] is Machine.FAULT and t.new[0] not in (Machine.FAULT, Machine.STOPPING) \
                and t.request != "estop_reset":
            self.violations.append(f"left fault by {t.request}: {t}")

    # -- driving the loop --------------------------------------------------------------
    def _spin(self, dt: float) -> None:
        self.loop.run_until_complete(asyncio.sleep(dt))

    def _spin_until(self, pred, bound: float) -> None:
        async def wait():
            t0 = asyncio.get_running_loop().time()
            while not pred() and asyncio.get_running_loop().time() - t0 < bound:
                await asyncio.sleep(0.005)
        self.loop.run_until_complete(wait())

    async def _call(self, name: str) -> None:
        s = self.sup
        fn = {"mode_clean": lambda: s.rpc_mode("clean"),
              "mode_continuous": lambda: s.rpc_mode("continuous"),
              "estop_reset": s.rpc_estop_reset}.get(name) or getattr(s, f"rpc_{name}")
        try:
            await fn()
        except RpcError:
            pass

    # -- rules ---------------------------------------------------------------------------
    @rule(name=st.sampled_from(REQUESTS), ticks=st.integers(0, 3))
    def request(self, name: str, ticks: int) -> None:
        self.calls.append(self.loop.create_task(self._call(name)))
        for _ in range(ticks):
            self._spin(0)

    @rule(dt=st.sampled_from([0.0, 0.01, 0.05, 0.15]))
    def wait(self, dt: float) -> None:
        self._spin(dt)

    @rule()
    def press_estop(self) -> None:
        self.world.estop = True

    @rule()
    def release_estop(self) -> None:
        self.world.estop = False

    @rule()
    def drive_fault_on_next_move(self) -> None:
        self.world.fail_next_move = True

    @rule()
    def planner_error_on_next_decision(self) -> None:
        planner = self.sup.planner
        if planner is None or getattr(planner, "_armed", False):
            return
        real = planner.plan

        def once(*a, **k):
            planner.plan, planner._armed = real, False
            raise ValueError("injected: Input X contains NaN")

        planner.plan, planner._armed = once, True

    @rule()
    def monitor_fault(self) -> None:
        self.calls.append(self.loop.create_task(self.sup.safe_stop("injected fault")))

    # -- invariants ---------------------------------------------------------------------
    @invariant()
    def no_violation(self) -> None:
        assert self.violations == [], self.violations[:3]

    @invariant()
    def a_running_job_is_never_none(self) -> None:
        self._spin(0)                 # done-callbacks of a job that just ended
        sup = self.sup
        job = sup._job_task
        if sup.state.machine is Machine.READY:
            running = job is not None and not job.done()
            assert running == (sup.state.job is not Job.NONE), (sup.state.pair, job)

    def teardown(self) -> None:
        try:
            self.world.estop = False
            self.sup.request_stop()
            self.loop.run_until_complete(asyncio.wait_for(self.run_task, 60.0))
            for t in self.calls:
                t.cancel()
            if self.calls:
                self.loop.run_until_complete(asyncio.wait(self.calls, timeout=10.0))
            assert self.violations == [], self.violations[:3]
        finally:
            self.loop.close()
            asyncio.set_event_loop(None)
            logs.configure("info")        # as the other tests expect it
            shutil.rmtree(self.tmp, ignore_errors=True)


Cell.TestCase.settings = settings(max_examples=200, stateful_step_count=14, deadline=None,
                                  suppress_health_check=list(HealthCheck))
test_states = Cell.TestCase


def test_the_documented_table_is_the_codes_table():
    from zenpickd.states import markdown_table

    doc = (Path(__file__).resolve().parents[1] / "docs" / "architecture.md").read_text()
    assert markdown_table() in doc, "docs/architecture.md: paste `python -m zenpickd.states`"
