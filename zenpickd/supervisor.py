"""The asyncio supervisor: brings the parts up in order, runs the one job that
owns motion, and owns the one safe stop every fault fans into.

Parts (each its own module): the devices (``wiring``), the safety monitors
(``safety``), the belt modes (``belt``), learning (``training``), the jobs
(``jobs``: picking, homing, calibrating), the counters (``stats``) and the
control socket (``control``). States and their allowed transitions live in
``zenpickd.states``; every change goes through ``CellState.apply``.

The safe stop (``safe_stop``): enter FAULT, latch every motion device (all
latches are set before any halt is awaited, so nothing the running job still
sends reaches a device), cancel the job at its current phase, halt each
device in its own try. FAULT is left only by ``estop-reset`` (or ``start``,
which resets first) after its checks.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import sqlite3
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from drivers.errors import DeviceError, DeviceRefused
from drivers.gripper.geometry import FingerGeometry
from drivers.health import Health, HealthState
from zenpickd import jobs, safety
from zenpickd.belt import MODES, Belt
from zenpickd.config import MAX_CAL_POINTS, MIN_CAL_POINTS, Config, ConfigError
from zenpickd.control import INVALID_PARAMS, REFUSED, ControlServer, RpcError
from zenpickd.logs import get_logger
from zenpickd.notify import Notifier
from zenpickd.picking import PhaseTimeout, Picker, PickSettings
from zenpickd.states import CellState, Job, Machine, Refused
from zenpickd.stats import PickStats
from zenpickd.wiring import Devices, build_devices, limits_of, stop_emulators

log = get_logger("zenpickd.supervisor")

class StartupError(Exception):
    """The daemon cannot start with this config, directory or backend: it exits 2
    with this one line (not a fault to wait in: nothing a reset could fix)."""


#: Request -> control method name (``zenpickctl`` subcommands map 1:1).
METHODS = ("status", "start", "stop", "pause", "resume", "calibrate", "home", "estop_reset",
           "model", "mode")
#: Methods that change nothing (not logged with their caller, unlike the others).
READ_ONLY = ("status", "model")


class Supervisor:
    """The daemon. ``devices`` and ``make_planner`` replace what config would
    build (tests and tools); ``observers`` are called after every pick with
    ``(supervisor, PickResult)`` (experiments score against the sim there)."""

    def __init__(self, cfg: Config, notifier: Notifier | None = None,
                 progress: bool = False, *, devices: Devices | None = None,
                 make_planner=None) -> None:
        self.cfg = cfg
        self.notifier = notifier or Notifier()
        self.progress = progress
        self.state = CellState()
        self.state.listeners.append(self._log_transition)
        self.mode = cfg.cell.mode
        self.fault: str | None = None
        self.devices: Devices | None = devices
        self._injected_devices = devices is not None
        self._make_planner_fn = make_planner
        self.picker: Picker | None = None
        self.planner = None
        self.calibration = None
        self.store = None
        self.training = None
        self.belt: Belt | None = None
        self.stats = PickStats()
        self.exit_code = 0
        self.observers: list = []
        self.trainer_stderr = None
        """File for the trainer subprocess's logs (None: inherit ours)."""
        self.rng = np.random.default_rng(cfg.picking.seed)
        self.feature_schema: int | None = None
        self.disk: safety.DiskGuard | None = None
        self.loop_health = safety.LoopHealth(self.notifier, self._status_line,
                                             lag_warn=cfg.watchdog.lag_warn,
                                             lag_fault=cfg.watchdog.lag_fault)
        self._stop = asyncio.Event()
        self._job_task: asyncio.Task | None = None
        self._ending_job: asyncio.Task | None = None
        self._jobs_started = 0
        self._faults = 0                  # safe stops so far (a reset re-checks it)
        self._unstored: list = []         # attempts the store refused, kept until it takes them
        self.store_failure: str | None = None
        self._bring_up_stopped = False
        self._picking: jobs.PickingJob | None = None
        self._safe_stopping = False
        self._perception_pool = ThreadPoolExecutor(1, thread_name_prefix="perception")
        self._store_pool = ThreadPoolExecutor(1, thread_name_prefix="store")
        self._tasks: list[asyncio.Task] = []
        self.control = ControlServer(cfg.socket_path, cfg.control)
        for name in METHODS:
            self.control.register(name, getattr(self, f"rpc_{name}"),
                                  changes=name not in READ_ONLY)

    # -- compatibility views ---------------------------------------------------------
    @property
    def state_label(self) -> str:
        return self.state.label

    @property
    def motion_devices(self) -> list:
        d = self.devices
        return [] if d is None else [d.gantry, d.gripper, d.plc]

    # -- lifecycle ---------------------------------------------------------------------
    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, self.request_stop, sig.name)
        log.info("starting", config_cell=self.cfg.cell.name, pid=os.getpid(),
                 state_dir=str(self.cfg.cell.state_dir))
        try:
            await self._open_files()
            self._spawn(self.loop_health.run(), "loop_health")
            if self.progress:
                self._spawn(self._progress(), "progress")
            try:
                await self._bring_up()
            except StartupError:
                raise
            except Exception as err:
                log.exception("bring_up_failed", error=str(err))
                await self.safe_stop(f"bring-up failed: {err}")
            # READY in every case but an unusable config: a cell in FAULT is up and
            # waits for a person (systemd must not restart it into homing again)
            self.notifier.ready(self._status_line())
        except StartupError as err:
            log.error("cannot_start", reason=str(err))
            print(f"zenpickd: cannot start: {err}", file=sys.stderr)
            self.exit_code = 2
            self.request_stop("cannot start")
        await self._stop.wait()
        await self._shutdown()
        return self.exit_code

    async def _open_files(self) -> None:
        """State directory, attempt store, control socket: StartupError naming the
        path when one cannot be used."""
        from zenpickd.learning.store import StoreError

        cfg = self.cfg
        for what, d in (("cell.state_dir", cfg.cell.state_dir),
                        ("control socket directory", cfg.socket_path.parent)):
            try:
                d.mkdir(parents=True, exist_ok=True)
            except OSError as err:
                raise StartupError(f"{what} {d}: {err.strerror or err}") from None
            if not os.access(d, os.W_OK | os.X_OK):
                raise StartupError(f"{what} {d}: not writable by uid {os.getuid()}")
        try:
            await self._open_store()
        except (StoreError, OSError, sqlite3.Error) as err:
            raise StartupError(f"attempt store {cfg.db_path}: {err}") from None
        try:
            await self.control.start()
        except (OSError, ValueError) as err:       # ValueError: a path AF_UNIX cannot take
            raise StartupError(f"control socket {cfg.socket_path}: {err}") from None

    def request_stop(self, why: str = "request") -> None:
        if not self._stop.is_set():
            log.info("stop_requested", why=why)
            self._stop.set()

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
                self.safe_stop(f"task {t.get_name()} died: {exc!r}"))

    async def _open_store(self) -> None:
        from zenpickd.learning.store import AttemptStore

        def open_():
            self.store = AttemptStore(self.cfg.db_path)
            return self.store.recent_labels(100), self.store.count()

        labels, n = await self.in_store(open_)
        self.stats.seed(labels, n)
        log.info("store_open", path=str(self.cfg.db_path), attempts=n)

    async def in_store(self, fn, *args):
        return await asyncio.get_running_loop().run_in_executor(self._store_pool, fn, *args)

    async def in_executor(self, fn, *args):
        """Run array code off the event loop (the perception thread)."""
        return await asyncio.get_running_loop().run_in_executor(self._perception_pool, fn,
                                                                *args)

    async def _bring_up(self) -> None:
        """In order: heavy imports, devices built, learning, calibration and the
        planner (warmed up before any driver runs), devices connected, safety
        monitors, belt halted, homing (if configured), autocalibration, ready,
        autostart. A fault on the way leaves the cell in FAULT; the caller sends
        READY either way (the daemon serves; its state tells the rest)."""
        cfg = self.cfg
        # Import the heavy modules (sklearn, skops, numba kernels) before any
        # driver runs: an import holds the event loop for seconds, and a
        # drive whose host heartbeat stalls that long quick-stops.
        import zenpickd.calibrate
        import zenpickd.learning.model
        import zenpickd.perception.pipeline  # noqa: F401
        from zenpickd.calibration import CalibrationError
        from zenpickd.perception.features import FeatureConfig, feature_length, schema_version
        from zenpickd.training import Training

        if self.devices is None:
            try:
                self.devices = await asyncio.get_running_loop().run_in_executor(
                    None, build_devices, cfg)
            except ConfigError as err:
                raise StartupError(str(err)) from None
        d = self.devices
        fcfg = FeatureConfig(use_unknown=cfg.picking.use_unknown)
        self.feature_schema = schema_version(fcfg)
        self.training = Training(cfg, d.clock, self.feature_schema, feature_length(fcfg),
                                 stderr=self.trainer_stderr)
        await self.training.start(self.stats.total_attempts, self._spawn)
        self.belt = Belt(d.plc, d.clock, cfg.picking.belt_speed, cfg.picking.clean_advance)
        await self._load_calibration()
        try:
            for name, dev in d.items():
                await self._connect_with_backoff(name, dev)
        finally:            # the monitors run even when a device did not connect
            in_fault = lambda: self.state.machine is Machine.FAULT  # noqa: E731
            self._spawn(safety.plc_heartbeat(d.plc, self.safe_stop, in_fault=in_fault),
                        "plc_heartbeat")
            self._spawn(safety.estop_monitor(d.plc, self.safe_stop, in_fault=in_fault),
                        "estop")
            dc = cfg.disk
            self.disk = safety.DiskGuard(cfg.cell.state_dir, dc.warn_free, dc.pause_free,
                                         dc.period, self._disk_low)
            self.disk.check()
            self._spawn(self.disk.run(), "disk")
        await d.plc.belt_halt()
        go_on = lambda: (self.state.machine is Machine.STARTING  # noqa: E731
                         and not self._bring_up_stopped)
        if cfg.gantry.home_on_start and not d.gantry.homed and go_on():
            await self._run_job("home", jobs.home_job(self))
        if not d.gantry.homed:
            log.warning("gantry_not_homed",
                        hint="run `zenpickctl home` (or `start`, which homes first)")
        if self.calibration is None and cfg.cell.autostart and go_on():
            log.info("no_calibration_autocalibrating", path=str(cfg.calibration_path))
            try:
                await self._run_job("calibrate",
                                    jobs.calibrate_job(self, cfg.calibration.points))
            except (CalibrationError, ValueError) as err:
                log.error("autocalibration_failed", error=str(err))
        if self.state.machine is not Machine.STARTING:
            return                                          # a fault during bring-up
        self.state.apply("ready")
        log.info("ready", attempts=self.stats.total_attempts, homed=d.gantry.homed,
                 model=self.training.model_info().get("version"))
        if cfg.cell.autostart and not self._bring_up_stopped:
            try:
                await self.rpc_start()
            except RpcError as err:            # e.g. the disk is low: idle, and it says why
                log.warning("autostart_refused", reason=err.message)

    async def _connect_with_backoff(self, name: str, dev, tries: int = 5) -> None:
        delay = 0.2
        for i in range(tries):
            try:
                await dev.connect() if hasattr(dev, "connect") else await dev.open()
                return
            except DeviceError as err:
                if i == tries - 1 or isinstance(err, DeviceRefused):
                    raise                   # a refusal (wrong device, map) will not pass
                log.warning("connect_retry", device=name, error=str(err), delay_s=delay)
                await asyncio.sleep(delay)
                delay = min(delay * 2, 5.0)

    async def build_planner(self) -> None:
        """Build the planner off the event loop and warm it up on a blank frame:
        the first call compiles the numba kernels (seconds), which must not
        stall driver heartbeats on the loop nor the first pick."""
        await self.in_executor(self._make_planner)
        shape = (480, 640)
        intr = getattr(self.devices.camera, "intrinsics", None)
        if intr is not None and getattr(intr, "height", None):
            shape = (intr.height, intr.width)
        t0 = time.perf_counter()
        await self.in_executor(self.planner.plan, np.zeros(shape, np.float32), None,
                               np.random.default_rng(0))
        log.info("planner_ready", warmup_s=round(time.perf_counter() - t0, 3))

    def grid_out_of_view(self, cal) -> str:
        """Why ``[grid]`` is unusable with calibration ``cal`` (less than half of its
        belt area in the camera's image), or "" when it is fine or cannot be told."""
        from zenpickd.calibration import share_in_view
        from zenpickd.perception.grid import Grid

        if cal is None or cal.image_size is None:
            return ""
        share = share_in_view(cal, Grid(**self.cfg.grid.model_dump()).extent, cal.image_size)
        if share >= 0.5:
            return ""
        return (f"grid: only {100 * share:.0f} % of the grid's belt area (grid.x0, y0, nx, ny,"
                f" cell) is in the camera's view; fix [grid] or the camera")

    def _make_planner(self) -> None:
        cfg, p = self.cfg, self.cfg.picking
        self.geometry = FingerGeometry(**cfg.gripper_geometry.model_dump())
        if self._make_planner_fn is not None:
            self.planner = self._make_planner_fn(self)
        else:
            self.planner = planner_from_config(cfg, self.calibration, self.geometry)
        from zenpickd.perception.grid import Grid

        settings = PickSettings(
            safe_z=cfg.gantry.safe_z, approach_clearance=p.approach_clearance,
            lift_height=p.lift_height, chute=tuple(cfg.gantry.chute),
            slip_opening=p.slip_opening, phase_timeout=p.phase_timeout,
            release_dwell=p.release_dwell, blend=p.blend, prefetch=p.prefetch,
            view=Grid(**cfg.grid.model_dump()).extent, max_frame_age=p.max_frame_age,
            replan_radius=p.replan_radius, finger_speed=p.finger_speed,
            follow_pile=p.follow_pile, pile_clearance=p.pile_clearance,
            pile_margin=p.pile_margin, chute_margin=p.chute_margin, release_gap=p.release_gap,
            memory_size=p.memory_size, memory_s=p.memory_s,
            chute_mouth=None if cfg.gantry.chute_mouth is None else tuple(cfg.gantry.chute_mouth))
        from zenpickd.perception.frames import FrameLimits

        f = cfg.frames
        shape = getattr(self.calibration, "image_size", None)
        if self.calibration is not None and shape is None:
            log.warning("calibration_without_image_size", path=str(cfg.calibration_path),
                        hint="written by an older version: frames are not checked against "
                             "its size; re-calibrate")
        d = self.devices
        self.picker = Picker(camera=d.camera, gantry=d.gantry, gripper=d.gripper, plc=d.plc,
                             clock=d.clock, planner=self.planner, model_slot=self.training,
                             geometry=self.geometry, limits=limits_of(cfg), settings=settings,
                             rng=self.rng, executor=self._perception_pool,
                             frame_limits=FrameLimits(f.min_range, f.max_range, f.min_valid,
                                                      shape, f.max_unknown))

    async def _load_calibration(self) -> None:
        from zenpickd.calibration import CalibrationError, ProjectiveCalibration

        path = self.cfg.calibration_path
        if self._make_planner_fn is None and not path.exists():
            log.warning("no_calibration", path=str(path))
            return
        if path.exists():
            try:
                cal = ProjectiveCalibration.load(path)
            except (CalibrationError, ValueError, OSError) as err:
                log.error("calibration_unusable", path=str(path), error=str(err))
                return
            why = self.grid_out_of_view(cal)
            if why:
                raise StartupError(f"{why} (calibration {path})")
            self.calibration = cal
        await self.build_planner()
        log.info("calibration_loaded", path=str(path),
                 rms_m=getattr(self.calibration, "rms", None))

    async def _shutdown(self) -> None:
        self.notifier.stopping()
        # a picking job finishes its pick (it ends holding nothing), bounded
        if self._picking is not None and self._job_task is not None:
            self._picking.stop_requested = True
            self._picking.wake()
            await asyncio.wait({self._job_task}, timeout=10.0)
        await self._cancel_job()        # any other job: halted and ended while it still owns
        if self.state.machine is not Machine.STOPPING:
            self.state.apply("shutdown")
        # cancel again until they end: Python 3.11's wait_for can swallow a cancel
        # that arrives as the awaited call completes (a monitor would keep polling)
        pending = set(self._tasks)
        for _ in range(20):
            if not pending:
                break
            for t in pending:
                t.cancel()
            pending = (await asyncio.wait(pending, timeout=0.5))[1]
        if pending:
            log.error("tasks_not_stopping", tasks=sorted(t.get_name() for t in pending))
        if self.devices is not None:
            await self._halt_all("shutdown")
            for name, dev in self.devices.items():
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(dev.close(), 2.0)
                log.debug("closed", device=name)
            if not self._injected_devices:
                stop_emulators(self.devices.emulators)
                w = self.devices.world
                if w is not None and hasattr(w, "close"):
                    with contextlib.suppress(Exception):
                        w.close()
        if self.training is not None:
            await self.training.close()
        if self.store is not None:
            if self._unstored:
                try:
                    await self._flush_unstored()
                except Exception as err:
                    log.error("attempts_lost_at_shutdown", count=len(self._unstored),
                              error=str(err))
            await self.in_store(self.store.close)
        await self.control.stop()
        self._perception_pool.shutdown(wait=False, cancel_futures=True)
        self._store_pool.shutdown(wait=True)
        log.info("stopped", picks=self.stats.picks, successes=self.stats.successes)

    # -- the safe stop -------------------------------------------------------------------
    async def _halt_all(self, why: str) -> None:
        """Latch every motion device at once, then halt them together (bounded; each
        failure logged): the belt does not wait for the gantry's deceleration."""
        devs = self.motion_devices
        for dev in devs:
            dev.latch_now(why)
        results = await asyncio.gather(*(asyncio.wait_for(dev.stop(why), 3.0) for dev in devs),
                                       return_exceptions=True)
        for dev, r in zip(devs, results, strict=True):
            if isinstance(r, BaseException):
                log.error("halt_failed", device=dev.name, why=why, error=repr(r))

    async def safe_stop(self, reason: str) -> None:
        """The one safe stop every fault fans into (idempotent)."""
        if self._safe_stopping or self.state.machine is Machine.FAULT:
            return
        self._safe_stopping = True
        try:
            self._faults += 1
            for dev in self.motion_devices:        # refuse motion before anything else runs
                dev.latch_now(reason)
            if self.state.machine is not Machine.STOPPING:
                self.fault = reason
                self.state.apply("fault", reason)
            log.error("safe_stop", reason=reason)
            if self.picker is not None:
                self.picker.abort()
            job = self._job_task
            if job is asyncio.current_task():
                job = None                         # the job itself failed: it ends by raising
            if job is not None and not job.done():
                job.cancel()
            await self._halt_all(reason)
            if job is not None:
                await asyncio.wait({job}, timeout=5.0)
            if self.cfg.cell.exit_on_fault:
                self.exit_code = 1
                self.request_stop(f"fault: {reason}")
        finally:
            self._safe_stopping = False

    # -- jobs ------------------------------------------------------------------------------
    def _log_transition(self, t) -> None:
        log.info("state", old=f"{t.old[0].value}/{t.old[1].value}",
                 new=f"{t.new[0].value}/{t.new[1].value}", request=t.request,
                 detail=t.detail or None)

    def _check(self, request: str) -> None:
        """RpcError(REFUSED) with the table's reason unless ``request`` is allowed now."""
        try:
            self.state.check(request)
        except Refused as err:
            raise RpcError(REFUSED, str(err)) from None

    def _request(self, request: str, detail: str = ""):
        try:
            return self.state.apply(request, detail)
        except Refused as err:
            raise RpcError(REFUSED, str(err)) from None

    def _start_job(self, request: str, coro, benign: tuple = ()) -> asyncio.Task:
        """Enter the job ``request`` starts (the table refuses otherwise) and run
        ``coro`` as the one task that owns motion. An exception of a ``benign``
        type ends the job without a fault (a calibration that found too few
        points); every other error is a safe stop."""
        try:
            self._request(request)
        except BaseException:
            coro.close()
            raise
        self._jobs_started += 1
        name = f"job-{request}-{self._jobs_started}"
        task = asyncio.create_task(self._job_body(name, coro, benign), name=name)
        task.add_done_callback(lambda t: t.cancelled() or t.exception())  # retrieved
        task.add_done_callback(lambda t: coro.close())  # cancelled before it ran
        task.add_done_callback(self._job_finished)      # ... its finally never ran
        self._job_task = task
        return task

    async def _job_body(self, name: str, coro, benign: tuple):
        jobs.MOTION_OWNER.set(name)
        me = asyncio.current_task()
        try:
            return await coro
        except asyncio.CancelledError:
            raise
        except Exception as err:
            if self._ending_job is me and isinstance(err, DeviceError):
                log.info("job_ended_by_stop", job=name, error=str(err))
                raise                               # the operator's stop halted it
            if benign and isinstance(err, benign):
                log.warning("job_failed", job=name, error=str(err))
                raise                               # the job failed; the cell is fine
            if isinstance(err, DeviceError | PhaseTimeout):
                await self.safe_stop(str(err))
            else:
                log.exception("job_crashed", job=name)
                await self.safe_stop(f"job {name} crashed: {err!r}")
            raise
        finally:
            self._job_finished(me)

    def _job_finished(self, task) -> None:
        """The job ``task`` has ended (idempotent): no job owns motion now."""
        if self._job_task is task:
            self._job_task = None
            self._picking = None
            if self.state.allowed("job_done"):
                self.state.apply("job_done")

    async def _run_job(self, request: str, coro, benign: tuple = ()):
        """Start a job and wait for it (bring-up). A job ended by a fault or a stop
        returns None; a benign failure raises to the caller."""
        from zenpickd.calibration import CalibrationError

        task = self._start_job(request, coro, benign or (CalibrationError, ValueError))
        await asyncio.wait({task})
        if task.cancelled():
            return None
        err = task.exception()
        if err is None:
            return task.result()
        if isinstance(err, CalibrationError | ValueError):
            raise err
        return None                              # a fault: the safe stop has run

    async def _cancel_job(self) -> None:
        """End the job now: halt the devices first (unlatched; a move or homing in
        progress ends with a DeviceError, taken as this stop, not a fault), then
        cancel the task and wait for it."""
        task = self._job_task
        if task is None or task.done():
            return
        self._ending_job = task
        try:
            if self.picker is not None:
                self.picker.abort()
            results = await asyncio.gather(
                *(asyncio.wait_for(dev.halt(), 3.0) for dev in self.motion_devices),
                return_exceptions=True)
            for dev, r in zip(self.motion_devices, results, strict=True):
                if isinstance(r, BaseException):
                    log.error("halt_failed", device=dev.name, why="stop", error=repr(r))
            task.cancel()
            await asyncio.wait({task}, timeout=5.0)
        finally:
            self._ending_job = None

    async def _disk_low(self, why: str) -> None:
        """Free space ran low: pause picking at its next safe point (cleanly, before
        the store can fail)."""
        if self.state.allowed("pause") and self.state.job is Job.PICKING:
            self.state.apply("pause", why)
            if self._picking is not None:
                self._picking.wake()

    async def _store_held_attempts(self, what: str) -> None:
        """Store the attempts held in memory first; refuse ``what`` while the store
        still fails."""
        if not self._unstored:
            return
        from zenpickd.learning.store import StoreError

        try:
            await self._flush_unstored()
        except (sqlite3.Error, OSError, StoreError) as err:
            raise RpcError(REFUSED, f"{what} refused: the attempt store still fails "
                                    f"({type(err).__name__}: {err}); "
                                    f"{len(self._unstored)} attempts held in memory") from None

    def _refuse_if_disk_low(self, what: str) -> None:
        if self.disk is not None:
            self.disk.check()
            if self.disk.low:
                raise RpcError(REFUSED, f"{what} refused: {self.disk.warning}")

    async def record(self, res, label: int) -> int | None:
        """Store an attempt (its id once committed). When the store fails (a full disk,
        an I/O error) the attempt — a pick that happened — is kept in memory with any
        before it, picking pauses at its next safe point, and they are stored first
        when picking resumes; None then."""
        from zenpickd.learning.store import StoreError

        self._unstored.append(jobs.attempt_of(res, label, self.feature_schema,
                                              self.devices.clock.now(), self.mode))
        try:
            return await self._flush_unstored()
        except (sqlite3.Error, OSError, StoreError) as err:
            self.store_failure = f"{type(err).__name__}: {err}"
            log.error("attempts_not_stored", error=self.store_failure,
                      held_in_memory=len(self._unstored))
            if self.state.job is Job.PICKING and self.state.allowed("pause"):
                self.state.apply("pause", f"attempt store failed: {self.store_failure}")
            return None

    async def _flush_unstored(self) -> int | None:
        ident = None
        while self._unstored:
            ident = await self.in_store(self.store.record, self._unstored[0])
            self._unstored.pop(0)
        self.store_failure = None
        return ident

    # -- control methods ------------------------------------------------------------------
    def _status_line(self) -> str:
        r = self.stats.rate(25)
        m = self.training.model_info().get("version") if self.training else None
        return (f"{self.state.label}; picks {self.stats.picks}; last25 "
                f"{'-' if r is None else f'{100 * r:.0f}%'}; model {m or 'none'}; {self.mode}")

    async def rpc_status(self) -> dict:
        drivers: dict[str, Any] = {}
        if self.devices is not None:
            for name, dev in self.devices.items():
                try:
                    drivers[name] = dev.health().as_dict()
                except Exception as err:
                    drivers[name] = Health(HealthState.FAULT, repr(err)).as_dict()
                latch = getattr(dev, "latch", None)
                if latch is not None:
                    drivers[name]["latched"] = latch.reason
            bad = self.stats.bad_frames_in_a_row
            if bad and drivers.get("camera", {}).get("state") == HealthState.OK.value:
                drivers["camera"] = Health(HealthState.DEGRADED, f"{bad} bad frames in a row: "
                                           f"{self.stats.last_bad_frame}").as_dict()
        g = self.devices.gantry if self.devices is not None else None
        tr = self.training
        return {
            "state": self.state.label, "machine": self.state.machine.value,
            "job": self.state.job.value, "mode": self.mode, "fault": self.fault,
            "homed": bool(g.homed) if g is not None else False,
            "picks": self.stats.picks, "successes": self.stats.successes,
            "attempts_stored": self.stats.total_attempts,
            "success_last_25": self.stats.rate(25), "success_last_100": self.stats.rate(100),
            "model": tr.model_info() if tr else {}, "model_swaps": tr.swaps if tr else 0,
            "trainer": tr.status()["state"] if tr else "off",
            "training": tr.status() if tr else None,
            "calibrated": self.planner is not None,
            "clock_s": self.devices.clock.now() if self.devices else None,
            "loop_lag_s": round(self.loop_health.lag, 4), "drivers": drivers,
            "disk": None if self.disk is None else {"free_bytes": self.disk.free,
                                                    "warning": self.disk.warning},
            "store": {"failure": self.store_failure, "held_in_memory": len(self._unstored)},
            "control": {"connections": self.control.connections,
                        "refused": dict(self.control.counts)},
        }

    async def rpc_start(self) -> dict:
        if self.state.machine is Machine.FAULT:
            await self.rpc_estop_reset()
        st = self.state
        self._check("start")
        self._refuse_if_disk_low("start")
        await self._store_held_attempts("start")
        if self.planner is None:
            raise RpcError(REFUSED, "not calibrated: run `zenpickctl calibrate` first")
        if st.job is Job.PICKING:
            return {"state": st.label}
        if st.job in (Job.PAUSED, Job.PAUSING):
            return await self.rpc_resume()
        job = jobs.PickingJob(self)
        self._start_job("start", self._picking_body(job))
        self._picking = job
        return {"state": st.label}

    async def _picking_body(self, job: jobs.PickingJob) -> str:
        why = await job.run()
        if why == "max_picks" and self.cfg.cell.exit_when_done:
            self.request_stop("max_picks reached")
        return why

    async def rpc_stop(self) -> dict:
        """End the job: picking after its pick in flight (then the gantry parks),
        homing and calibration at once. Returns when the job has ended."""
        st = self.state
        if st.machine is Machine.STARTING:
            self._bring_up_stopped = True          # no autocalibration, no autostart
        if st.job is Job.NONE:
            self._request("stop")
            return {"state": st.label}
        job, task = st.job, self._job_task
        self._request("stop")
        if self._picking is not None and job is not Job.HOMING and job is not Job.CALIBRATING:
            self._picking.stop_requested = True
            self._picking.wake()
            if task is not None:
                done, _ = await asyncio.wait({task}, timeout=60.0)
                if done:
                    return {"state": self.state.label}
        await self._cancel_job()
        return {"state": self.state.label}

    async def rpc_pause(self) -> dict:
        """Pause at the pick's next safe point; waits for it (bounded) and says so."""
        self._request("pause")
        if self._picking is not None:
            self._picking.wake()
        bound = self.cfg.picking.phase_timeout * 3
        t0 = time.monotonic()
        while self.state.job is Job.PAUSING and time.monotonic() - t0 < bound:
            await asyncio.sleep(0.05)
        out = {"state": self.state.label}
        if self.state.job is Job.PAUSING:
            out["waiting"] = "for the pick in flight to reach a safe point"
        return out

    async def rpc_resume(self) -> dict:
        self._check("resume")
        self._refuse_if_disk_low("resume")
        await self._store_held_attempts("resume")
        self._request("resume")
        if self._picking is not None:
            self._picking.wake()
        return {"state": self.state.label}

    async def rpc_home(self) -> dict:
        """Home the gantry (idle only); returns once homed."""
        if self.devices is None:
            raise RpcError(REFUSED, "devices not up")
        await self._run_job_rpc("home", jobs.home_job(self))
        return {"state": self.state.label, "homed": self.devices.gantry.homed}

    async def rpc_estop_reset(self) -> dict:
        """Leave FAULT after the checks: e-stop released, faulted devices reset,
        latches released. Moves nothing."""
        st = self.state
        self._check("estop_reset")
        if st.machine is not Machine.FAULT:
            return {"state": st.label}
        if self.devices is None:
            raise RpcError(REFUSED, f"devices not up: {self.fault}")
        if self._job_task is not None and not self._job_task.done():
            raise RpcError(REFUSED, "the stopped job is still ending; try again")
        faults = self._faults
        await self._estop_released()
        for name, dev in self.devices.items():
            if dev.health().state is HealthState.FAULT:
                reset = getattr(dev, "reset", None)
                try:
                    if reset is not None:
                        await reset()
                    else:
                        await self._connect_with_backoff(name, dev, tries=2)
                except DeviceError as err:
                    raise RpcError(REFUSED, f"{name} still faulted: {err}") from None
        # the resets took time: check again, just before anything is released
        await self._estop_released()
        if self._faults != faults or self.state.machine is not Machine.FAULT:
            raise RpcError(REFUSED, f"a new fault during the reset: {self.fault}")
        self._request("estop_reset")              # first out of FAULT, then release
        self.fault = None
        for dev in self.motion_devices:
            dev.release()
        if not self.devices.gantry.homed:
            log.warning("gantry_not_homed",
                        hint="run `zenpickctl home` (or `start`, which homes first)")
        return {"state": self.state.label, "homed": self.devices.gantry.homed}

    async def _estop_released(self) -> None:
        try:
            if await self.devices.plc.estop():
                raise RpcError(REFUSED, "e-stop still active: release it first")
        except DeviceError as err:
            raise RpcError(REFUSED, f"cannot read the e-stop: {err}") from None

    async def rpc_calibrate(self, points: int | None = None) -> dict:
        pts = self.cfg.calibration.points if points is None else points
        if isinstance(pts, bool) or not isinstance(pts, int) \
                or not MIN_CAL_POINTS <= pts <= MAX_CAL_POINTS:
            raise RpcError(INVALID_PARAMS, f"points must be an integer in [{MIN_CAL_POINTS}, "
                                           f"{MAX_CAL_POINTS}], got {points!r}")
        from zenpickd.calibration import grid_positions
        try:
            grid_positions(pts, **self.cfg.calibration_volume())
        except ValueError as err:
            raise RpcError(INVALID_PARAMS, f"points={pts}: {err}") from None
        if self.devices is None:
            raise RpcError(REFUSED, "devices not up")
        from zenpickd.calibration import CalibrationError
        cal = await self._run_job_rpc("calibrate", jobs.calibrate_job(self, pts),
                                      benign=(CalibrationError, ValueError))
        return {"rms_m": cal.rms, "max_residual_m": cal.max_residual, "points": pts,
                "path": str(self.cfg.calibration_path)}

    async def _run_job_rpc(self, request: str, coro, benign: tuple = ()):
        task = self._start_job(request, coro, benign)
        try:
            return await asyncio.shield(task)
        except asyncio.CancelledError:
            if task.cancelled():
                raise RpcError(REFUSED, f"{request} ended: "
                                        f"{self.fault or 'stopped'}") from None
            raise
        except (DeviceError, PhaseTimeout) as err:
            raise RpcError(REFUSED, f"{request} failed: {err}") from None
        except Exception as err:
            raise RpcError(REFUSED, f"{request} failed: {err}") from None

    async def rpc_model(self) -> dict:
        m = self.training.current() if self.training is not None else None
        if m is None:
            return {"model": None, "note": "no model yet: stage-1 random handles"}
        return dict(m.manifest)

    async def rpc_mode(self, mode: str) -> dict:
        """Set the belt mode; a picking job applies it at its next safe point."""
        if mode not in MODES:
            raise RpcError(INVALID_PARAMS, f"mode {mode!r}: expected one of {list(MODES)}")
        self.mode = mode
        if self._picking is not None:
            self._picking.wake()
        return {"mode": self.mode}

    # -- progress display ---------------------------------------------------------------
    async def _progress(self) -> None:
        while True:
            await asyncio.sleep(0.5)
            sys.stderr.write("\r" + self._status_line().ljust(78))
            sys.stderr.flush()


def planner_from_config(cfg, calibration, geometry):
    """The daemon's Planner from ``[grid]`` and ``[picking]`` (``geometry``: the
    fingers' FingerGeometry, ``calibration``: the camera's)."""
    from zenpickd.gripper import GripperModel
    from zenpickd.perception.features import FeatureConfig
    from zenpickd.perception.grid import Grid
    from zenpickd.perception.pipeline import Planner

    p = cfg.picking
    grid = Grid(**cfg.grid.model_dump())
    return Planner(calibration, grid, GripperModel(geometry, cell=grid.cell),
                   FeatureConfig(use_unknown=p.use_unknown), n_sample=p.n_sample,
                   n_angles=p.n_angles, low=p.low_score, p_low=p.p_low,
                   low_rel=p.low_score_rel, cascade=p.cascade, cascade_top=p.cascade_top,
                   memory_radius=p.memory_radius, memory_penalty=p.memory_penalty)
