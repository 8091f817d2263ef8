"""The asyncio supervisor: wires drivers, perception, picking, learning and
the control socket, and owns restarts and the one safe stop.

States: STARTING -> HOMING -> IDLE <-> PICKING <-> PAUSED; CALIBRATING;
FAULT (after a safe stop; left by ``estop-reset`` or ``start``); STOPPING.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import enum
import os
import signal
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from drivers.errors import DeviceError
from drivers.gripper.geometry import FingerGeometry
from drivers.health import Health, HealthState
from zenpickd.config import Config
from zenpickd.control import REFUSED, ControlServer, RpcError
from zenpickd.logs import get_logger
from zenpickd.notify import Notifier, watchdog_interval
from zenpickd.picking import PhaseTimeout, Picker, PickResult, PickSettings
from zenpickd.trainer_link import TrainerLink
from zenpickd.wiring import Devices, build_devices, limits_of, stop_emulators

log = get_logger("zenpickd.supervisor")


class State(enum.Enum):
    STARTING = "starting"
    HOMING = "homing"
    IDLE = "idle"
    PICKING = "picking"
    PAUSED = "paused"
    CALIBRATING = "calibrating"
    FAULT = "fault"
    STOPPING = "stopping"


class Supervisor:
    def __init__(self, cfg: Config, notifier: Notifier | None = None,
                 progress: bool = False) -> None:
        self.cfg = cfg
        self.notifier = notifier or Notifier()
        self.progress = progress
        self.state = State.STARTING
        self.mode = cfg.cell.mode
        self.fault: str | None = None
        self.devices: Devices | None = None
        self.picker: Picker | None = None
        self.planner = None
        self.calibration = None
        self.store = None
        self.models = None
        self.trainer: TrainerLink | None = None
        self.recent = collections.deque(maxlen=100)
        self.picks = 0           # attempts this run
        self.successes = 0
        self.total_attempts = 0  # in the store
        self.model_swaps = 0
        self.exit_code = 0
        self._stop = asyncio.Event()
        self._run_gate = asyncio.Event()
        self._in_pick = False
        self._safe_stopping = False
        self._last_train_clock = 0.0
        self._attempts_at_last_train = 0
        self._loop_lag = 0.0
        self._perception_pool = ThreadPoolExecutor(1, thread_name_prefix="perception")
        self._store_pool = ThreadPoolExecutor(1, thread_name_prefix="store")
        self._tasks: list[asyncio.Task] = []
        self.trainer_stderr = None
        """File for the trainer subprocess's logs (None: inherit ours)."""
        self.observers: list = []
        """Callables ``f(supervisor, PickResult)`` run after every pick (tools use
        them to score experiments against the sim's ground truth)."""
        self.rng = np.random.default_rng(cfg.picking.seed)
        self.control = ControlServer(cfg.socket_path, cfg.control.mode)
        for name in ("status", "start", "stop", "pause", "resume", "calibrate",
                     "estop_reset", "model", "mode"):
            self.control.register(name, getattr(self, f"rpc_{name}"))

    # -- lifecycle -----------------------------------------------------------
    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, self.request_stop, sig.name)
        self.cfg.cell.state_dir.mkdir(parents=True, exist_ok=True)
        log.info("starting", config_cell=self.cfg.cell.name, pid=os.getpid(),
                 state_dir=str(self.cfg.cell.state_dir))
        await self._open_store()
        await self.control.start()
        self._spawn(self._loop_health(), "loop_health")
        if self.progress:
            self._spawn(self._progress(), "progress")
        try:
            await self._bring_up()
        except Exception as err:
            log.exception("bring_up_failed", error=str(err))
            await self.safe_stop(f"bring-up failed: {err}")
        self._spawn(self._picking_loop(), "picking")
        self._spawn(self._estop_monitor(), "estop")
        await self._stop.wait()
        await self._shutdown()
        return self.exit_code

    def request_stop(self, why: str = "request") -> None:
        if not self._stop.is_set():
            log.info("stop_requested", why=why)
            self._stop.set()
            self._run_gate.set()  # wake the picking loop so it sees the stop

    def _spawn(self, coro, name: str) -> asyncio.Task:
        t = asyncio.create_task(coro, name=name)
        self._tasks.append(t)
        t.add_done_callback(self._task_done)
        return t

    def _task_done(self, t: asyncio.Task) -> None:
        if t.cancelled() or self._stop.is_set():
            return
        exc = t.exception()
        if exc is not None:
            log.error("task_died", task=t.get_name(), error=repr(exc))
            asyncio.get_running_loop().create_task(
                self.safe_stop(f"task {t.get_name()} died: {exc!r}")
            )

    async def _open_store(self) -> None:
        from zenpickd.learning.store import AttemptStore

        def open_():
            self.store = AttemptStore(self.cfg.db_path)
            return self.store.recent_labels(100), self.store.count()

        labels, n = await self._in_store(open_)
        self.recent.extend(int(v) for v in labels)
        self.total_attempts = n
        self._attempts_at_last_train = n
        log.info("store_open", path=str(self.cfg.db_path), attempts=n)

    async def _in_store(self, fn, *args):
        return await asyncio.get_running_loop().run_in_executor(self._store_pool, fn, *args)

    async def _bring_up(self) -> None:
        cfg = self.cfg
        # Import the heavy modules (sklearn, skops, numba kernels) before any
        # driver runs: an import holds the event loop for seconds, and a
        # drive whose host heartbeat stalls that long quick-stops.
        import zenpickd.calibrate
        import zenpickd.learning.model
        import zenpickd.perception.pipeline  # noqa: F401
        self.devices = await asyncio.get_running_loop().run_in_executor(
            None, build_devices, cfg)
        for name, dev in self.devices.items():
            await self._connect_with_backoff(name, dev)
        self._set_state(State.HOMING)
        await self.devices.gantry.home(timeout=cfg.gantry.home_timeout)
        await self.devices.plc.belt_halt()
        self._spawn(self._heartbeat(), "plc_heartbeat")
        self._load_models()
        await asyncio.get_running_loop().run_in_executor(None, self.models.refresh)
        self._start_trainer()
        await self._load_calibration()
        if self.calibration is None and cfg.cell.autostart:
            log.info("no_calibration_autocalibrating", path=str(cfg.calibration_path))
            await self._calibrate(60)
        self._set_state(State.IDLE)
        self.notifier.ready(f"idle; {self.total_attempts} attempts stored")
        log.info("ready", attempts=self.total_attempts,
                 model=self._model_info().get("version"))
        if cfg.cell.autostart:
            await self.rpc_start()

    async def _connect_with_backoff(self, name: str, dev, tries: int = 5) -> None:
        delay = 0.2
        for i in range(tries):
            try:
                await dev.connect() if hasattr(dev, "connect") else await dev.open()
                return
            except DeviceError as err:
                if i == tries - 1:
                    raise
                log.warning("connect_retry", device=name, error=str(err), delay_s=delay)
                await asyncio.sleep(delay)
                delay = min(delay * 2, 5.0)

    async def _build_planner(self) -> None:
        """Build the planner off the event loop and warm it up on a blank frame:
        the first call compiles the numba kernels (seconds), which must not
        stall driver heartbeats on the loop nor the first pick."""
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(self._perception_pool, self._make_planner)
        shape = (480, 640)
        intr = getattr(self.devices.camera, "intrinsics", None)
        if intr is not None and getattr(intr, "height", None):
            shape = (intr.height, intr.width)
        blank = np.zeros(shape, np.float32)
        t0 = time.perf_counter()
        await loop.run_in_executor(self._perception_pool, self.planner.plan, blank, None,
                                   np.random.default_rng(0))
        log.info("planner_ready", warmup_s=round(time.perf_counter() - t0, 3))

    def _make_planner(self) -> None:
        from zenpickd.gripper import GripperModel
        from zenpickd.perception.features import FeatureConfig
        from zenpickd.perception.grid import Grid
        from zenpickd.perception.pipeline import Planner

        cfg = self.cfg
        self.geometry = FingerGeometry(**cfg.gripper_geometry.model_dump())
        grid = Grid(**cfg.grid.model_dump())
        gm = GripperModel(self.geometry, cell=grid.cell)
        fcfg = FeatureConfig(use_unknown=cfg.picking.use_unknown)
        self.feature_cfg = fcfg
        self.planner = Planner(self.calibration, grid, gm, fcfg,
                               n_sample=cfg.picking.n_sample, n_angles=cfg.picking.n_angles,
                               low=cfg.picking.low_score, p_low=cfg.picking.p_low,
                               low_rel=cfg.picking.low_score_rel)
        p = cfg.picking
        settings = PickSettings(
            safe_z=cfg.gantry.safe_z, approach_clearance=p.approach_clearance,
            lift_height=p.lift_height, chute=tuple(cfg.gantry.chute),
            slip_opening=p.slip_opening, phase_timeout=p.phase_timeout,
            release_dwell=p.release_dwell,
        )
        d = self.devices
        self.picker = Picker(camera=d.camera, gantry=d.gantry, gripper=d.gripper, plc=d.plc,
                             clock=d.clock, planner=self.planner, model_slot=self.models,
                             geometry=self.geometry, limits=limits_of(cfg), settings=settings,
                             rng=self.rng, executor=self._perception_pool)

    async def _load_calibration(self) -> None:
        from zenpickd.calibration import CalibrationError, ProjectiveCalibration

        path = self.cfg.calibration_path
        if not path.exists():
            log.warning("no_calibration", path=str(path))
            return
        try:
            self.calibration = ProjectiveCalibration.load(path)
        except (CalibrationError, ValueError, OSError) as err:
            log.error("calibration_unusable", path=str(path), error=str(err))
            return
        await self._build_planner()
        log.info("calibration_loaded", path=str(path), rms_m=self.calibration.rms)

    def _load_models(self) -> None:
        from zenpickd.learning.model import ModelWatcher
        from zenpickd.perception.features import (
            FEATURE_SCHEMA_VERSION,
            FeatureConfig,
            feature_length,
        )

        fl = feature_length(FeatureConfig(use_unknown=self.cfg.picking.use_unknown))
        self.feature_length = fl
        self.models = ModelWatcher(self.cfg.models_dir, FEATURE_SCHEMA_VERSION, fl)
        if self.picker is not None:
            self.picker.model_slot = self.models

    def _start_trainer(self) -> None:
        lc = self.cfg.learning
        if lc.schedule == "never":
            return
        self.trainer = TrainerLink(
            db=self.cfg.db_path, models=self.cfg.models_dir, min_samples=lc.min_samples,
            min_per_class=lc.min_per_class, keep=lc.keep_models,
            on_published=self._on_model_published, stderr=self.trainer_stderr,
        )
        self._spawn(self.trainer.run(), "trainer")

    async def _on_model_published(self, msg: dict) -> None:
        swapped = await asyncio.get_running_loop().run_in_executor(None, self.models.refresh)
        if swapped:
            self.model_swaps += 1
            log.info("model_swapped", **self._model_info())

    async def _shutdown(self) -> None:
        self._set_state(State.STOPPING)
        self.notifier.stopping()
        # let a pick in flight finish (it ends holding nothing), bounded
        for _ in range(200):
            if not self._in_pick:
                break
            await asyncio.sleep(0.05)
        for t in self._tasks:
            t.cancel()
        # bounded: a task that does not end must not keep the daemon from
        # halting the devices and closing the store
        pending = (await asyncio.wait(self._tasks, timeout=10.0))[1] if self._tasks else ()
        if pending:
            log.error("tasks_not_stopping", tasks=sorted(t.get_name() for t in pending))
        if self.devices is not None:
            await self._halt_all("shutdown")
            for name, dev in self.devices.items():
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(dev.close(), 2.0)
                log.debug("closed", device=name)
            stop_emulators(self.devices.emulators)
            w = self.devices.world
            if w is not None and hasattr(w, "close"):
                with contextlib.suppress(Exception):
                    w.close()
        if self.trainer is not None:
            try:
                await asyncio.wait_for(self.trainer.close(), 15.0)
            except TimeoutError:
                log.error("trainer_not_stopping")
        if self.store is not None:
            await self._in_store(self.store.close)
        await self.control.stop()
        self._perception_pool.shutdown(wait=False, cancel_futures=True)
        self._store_pool.shutdown(wait=True)
        log.info("stopped", picks=self.picks, successes=self.successes)

    # -- safety ------------------------------------------------------------------
    async def _halt_all(self, why: str) -> None:
        """Stop motion and belt; each device in its own try so one cannot block another."""
        if self.devices is None:
            return
        for name, action in (("gantry", self.devices.gantry.stop),
                             ("plc", self.devices.plc.belt_halt)):
            try:
                await asyncio.wait_for(action(), 2.0)
            except Exception as err:
                log.error("halt_failed", device=name, why=why, error=repr(err))

    async def safe_stop(self, reason: str) -> None:
        """The one safe stop every fault fans into (idempotent)."""
        if self.state is State.FAULT or self._safe_stopping:
            return
        self._safe_stopping = True
        try:
            self._run_gate.clear()
            self.fault = reason
            self._set_state(State.FAULT)
            log.error("safe_stop", reason=reason)
            await self._halt_all(reason)
            if self.cfg.cell.exit_on_fault:
                self.exit_code = 1
                self.request_stop(f"fault: {reason}")
        finally:
            self._safe_stopping = False

    async def _estop_monitor(self) -> None:
        while True:
            await asyncio.sleep(0.05)
            if self.devices is None:
                continue
            try:
                active = await asyncio.wait_for(self.devices.plc.estop(), 1.0)
            except Exception as err:
                await self.safe_stop(f"plc: cannot read e-stop: {err}")
                await asyncio.sleep(0.5)
                continue
            if active and self.state is not State.FAULT:
                await self.safe_stop("e-stop active")

    async def _heartbeat(self) -> None:
        while True:
            try:
                await asyncio.wait_for(self.devices.plc.heartbeat(), 1.0)
            except Exception as err:
                await self.safe_stop(f"plc: heartbeat failed: {err}")
            await asyncio.sleep(0.1)

    async def _loop_health(self) -> None:
        period = watchdog_interval() or 1.0
        tick = 0.1
        last_feed = 0.0
        while True:
            t0 = time.perf_counter()
            await asyncio.sleep(tick)
            lag = time.perf_counter() - t0 - tick
            self._loop_lag = max(lag, 0.9 * self._loop_lag)
            if lag > self.cfg.watchdog.lag_warn:
                log.warning("event_loop_lag", lag_s=round(lag, 3))
            now = time.monotonic()
            if lag < self.cfg.watchdog.lag_fault and now - last_feed >= period:
                self.notifier.watchdog()
                self.notifier.status(self._status_line())
                last_feed = now

    # -- picking -------------------------------------------------------------------
    def _set_state(self, s: State) -> None:
        if s is not self.state:
            log.info("state", old=self.state.value, new=s.value)
            self.state = s

    async def _apply_mode(self) -> None:
        if self.mode == "continuous":
            await self.devices.plc.belt_run(self.cfg.picking.belt_speed)
            self.picker.belt_speed = self.cfg.picking.belt_speed
        else:
            await self.devices.plc.belt_halt()
            self.picker.belt_speed = 0.0

    async def _picking_loop(self) -> None:
        while not self._stop.is_set():
            await self._run_gate.wait()
            if self._stop.is_set():
                break
            if self.state is not State.PICKING:
                self._run_gate.clear()
                continue
            self._in_pick = True
            try:
                await self._maybe_train()
                res = await self.picker.pick()
                await self._after_pick(res)
            except (DeviceError, PhaseTimeout) as err:
                await self.safe_stop(str(err))
            except asyncio.CancelledError:
                raise
            except Exception as err:
                log.exception("pick_crashed")
                await self.safe_stop(f"pick crashed: {err!r}")
            finally:
                self._in_pick = False

    async def _after_pick(self, res: PickResult) -> None:
        d = self.devices
        for fn in self.observers:
            try:
                fn(self, res)
            except Exception:
                log.exception("observer_failed")
        if not res.attempted:
            log.info("nothing_to_pick", reason=res.reason, mode=self.mode)
            if self.mode == "clean":
                await self._advance_belt(self.cfg.picking.clean_advance)
            else:
                await d.clock.sleep(self.cfg.picking.empty_wait)
            return
        label = 1 if res.verdict == "success" else 0
        attempt_id = await self._record(res, label)
        res.attempt_id = attempt_id
        self.picks += 1
        self.total_attempts += 1
        self.successes += label
        self.recent.append(label)
        log.info("pick", attempt=attempt_id, verdict=res.verdict, reason=res.reason,
                 handle={k: round(v, 4) for k, v in (res.handle or {}).items()},
                 score=res.score, model_version=res.model_version,
                 phases_s={k: round(v, 3) for k, v in res.phases.items()},
                 success_last_25=self._rate(25))
        mp = self.cfg.cell.max_picks
        if mp and self.picks >= mp:
            log.info("max_picks_reached", picks=self.picks)
            await self._stop_picking()
            if self.cfg.cell.exit_when_done:
                self.request_stop("max_picks reached")

    async def _record(self, res: PickResult, label: int) -> int:
        from zenpickd.learning.store import Attempt
        from zenpickd.perception.features import FEATURE_SCHEMA_VERSION

        plan, i = res.plan, res.plan.choice.index
        h = res.handle
        slices = plan.slices[i] if plan.slices is not None else None
        att = Attempt(
            x=h["x"], y=h["y"], z=h["z"], angle=h["angle"], opening=h["opening"],
            extra_opening=h["extra"], features=np.asarray(plan.features[i], np.float32),
            schema_version=FEATURE_SCHEMA_VERSION, label=label, slices=slices,
            score=res.score, model_version=res.model_version,
            clock_time=self.devices.clock.now(), wall_time=time.time(), timings=res.phases,
            extra={"reason": res.reason, "encoder": res.encoder_at_capture, "mode": self.mode},
        )
        return await self._in_store(self.store.record, att)

    async def _advance_belt(self, dist: float) -> None:
        d = self.devices
        p0 = await d.plc.belt_position()
        speed = max(self.cfg.picking.belt_speed, 0.05)
        await d.plc.belt_run(speed)
        deadline = d.clock.now() + dist / speed * 3 + 2.0
        while (await d.plc.belt_position()) - p0 < dist and d.clock.now() < deadline:
            await d.clock.sleep(0.05)
        await d.plc.belt_halt()

    async def _maybe_train(self) -> None:
        """The daemon owns the training schedule, on its own clock."""
        if self.trainer is None:
            return
        lc = self.cfg.learning
        now = self.devices.clock.now()
        new = self.total_attempts - self._attempts_at_last_train
        due = (lc.schedule == "interval" and now - self._last_train_clock >= lc.interval
               and new > 0) or (lc.schedule == "every-n" and new >= lc.every_n)
        if not due:
            return
        self._last_train_clock = now
        self._attempts_at_last_train = self.total_attempts
        reply = self.trainer.request_round()
        if lc.lockstep:
            with contextlib.suppress(asyncio.TimeoutError):
                msg = await asyncio.wait_for(reply, 120.0)
                if msg.get("event") == "model_published":
                    await self._on_model_published(msg)

    async def _stop_picking(self) -> None:
        self._run_gate.clear()
        if self.state in (State.PICKING, State.PAUSED):
            self._set_state(State.IDLE)
        with contextlib.suppress(Exception):
            await self.devices.plc.belt_halt()

    # -- control methods -------------------------------------------------------------
    def _rate(self, n: int) -> float | None:
        if not self.recent:
            return None
        tail = list(self.recent)[-n:]
        return sum(tail) / len(tail)

    def _model_info(self) -> dict[str, Any]:
        m = self.models.current() if self.models is not None else None
        if m is None:
            return {}
        man = m.manifest
        return {"version": m.version, "samples": man.get("sample_count"),
                "age_s": time.time() - _created(man), "score": man.get("oob_score",
                                                                        man.get("score"))}

    def _status_line(self) -> str:
        r = self._rate(25)
        m = self._model_info().get("version")
        return (f"{self.state.value}; picks {self.picks}; last25 "
                f"{'-' if r is None else f'{100 * r:.0f}%'}; model {m or 'none'}; {self.mode}")

    async def rpc_status(self) -> dict:
        drivers = {}
        if self.devices is not None:
            for name, dev in self.devices.items():
                try:
                    drivers[name] = dev.health().as_dict()
                except Exception as err:
                    drivers[name] = Health(HealthState.FAULT, repr(err)).as_dict()
        return {
            "state": self.state.value, "mode": self.mode, "fault": self.fault,
            "picks": self.picks, "successes": self.successes,
            "attempts_stored": self.total_attempts,
            "success_last_25": self._rate(25), "success_last_100": self._rate(100),
            "model": self._model_info(), "model_swaps": self.model_swaps,
            "trainer": self.trainer.state if self.trainer else "off",
            "calibrated": self.calibration is not None,
            "clock_s": self.devices.clock.now() if self.devices else None,
            "loop_lag_s": round(self._loop_lag, 4), "drivers": drivers,
        }

    async def rpc_start(self) -> dict:
        if self.state in (State.STARTING, State.HOMING, State.CALIBRATING, State.STOPPING):
            raise RpcError(REFUSED, f"cannot start while {self.state.value}")
        if self.state is State.FAULT:
            await self.rpc_estop_reset()
        if self.planner is None:
            raise RpcError(REFUSED, "not calibrated: run `zenpickctl calibrate` first")
        await self._apply_mode()
        self._set_state(State.PICKING)
        self._run_gate.set()
        return {"state": self.state.value}

    async def rpc_stop(self) -> dict:
        """Stop picking; returns once the pick in flight (if any) has finished."""
        await self._stop_picking()
        for _ in range(600):
            if not self._in_pick:
                break
            await asyncio.sleep(0.05)
        return {"state": self.state.value}

    async def rpc_pause(self) -> dict:
        if self.state is not State.PICKING:
            raise RpcError(REFUSED, f"not picking (state {self.state.value})")
        self._run_gate.clear()
        self._set_state(State.PAUSED)
        return {"state": self.state.value}

    async def rpc_resume(self) -> dict:
        if self.state is not State.PAUSED:
            raise RpcError(REFUSED, f"not paused (state {self.state.value})")
        self._set_state(State.PICKING)
        self._run_gate.set()
        return {"state": self.state.value}

    async def rpc_estop_reset(self) -> dict:
        if self.state is not State.FAULT:
            return {"state": self.state.value}
        if self.devices is None:
            raise RpcError(REFUSED, f"devices not up: {self.fault}")
        if await self.devices.plc.estop():
            raise RpcError(REFUSED, "e-stop still active: release it first")
        for name, dev in self.devices.items():
            h = dev.health()
            if h.state is HealthState.FAULT:
                with contextlib.suppress(Exception):
                    await self._connect_with_backoff(name, dev, tries=2)
        if not self.devices.gantry.homed:
            await self.devices.gantry.home(timeout=self.cfg.gantry.home_timeout)
        self.fault = None
        self._set_state(State.IDLE)
        return {"state": self.state.value}

    async def rpc_calibrate(self, points: int = 60) -> dict:
        if self.state not in (State.IDLE, State.PAUSED):
            raise RpcError(REFUSED, f"calibrate needs state idle or paused, not "
                           f"{self.state.value}")
        prev = self.state
        try:
            cal = await self._calibrate(points)
        finally:
            self._set_state(prev if prev is not State.PAUSED else State.IDLE)
        return {"rms_m": cal.rms, "max_residual_m": cal.max_residual, "points": points,
                "path": str(self.cfg.calibration_path)}

    async def _calibrate(self, points: int):
        from zenpickd.calibrate import run_calibration

        self._set_state(State.CALIBRATING)
        d = self.devices
        cal = await run_calibration(d.camera, d.gantry, d.gripper, d.plc, d.clock, n=points,
                                    out_path=self.cfg.calibration_path)
        self.calibration = cal
        await self._build_planner()
        log.info("calibrated", rms_m=cal.rms, max_residual_m=cal.max_residual)
        return cal

    async def rpc_model(self) -> dict:
        m = self.models.current() if self.models is not None else None
        if m is None:
            return {"model": None, "note": "no model yet: stage-1 random handles"}
        return dict(m.manifest)

    async def rpc_mode(self, mode: str) -> dict:
        if mode not in ("continuous", "clean"):
            raise RpcError(REFUSED, f"mode {mode!r}: expected continuous or clean")
        self.mode = mode
        if self.state is State.PICKING:
            await self._apply_mode()
        return {"mode": self.mode}

    # -- progress display -------------------------------------------------------------
    async def _progress(self) -> None:
        while True:
            await asyncio.sleep(0.5)
            sys.stderr.write("\r" + self._status_line().ljust(78))
            sys.stderr.flush()


def _created(man: dict) -> float:
    v = man.get("created_at")
    if isinstance(v, int | float):
        return float(v)
    try:
        from datetime import datetime

        return datetime.fromisoformat(str(v)).timestamp()
    except ValueError:
        return time.time()
