"""Which driver backs which interface: chosen by config, built here only.

``build_devices(cfg)`` returns the four devices and the clock. The sim
backends share one pybullet world (and its clock, so the daemon runs
faster than real time); wire backends import their modules lazily, so a
cell without, say, OpenNI2 installed never imports it.
"""

from __future__ import annotations

import importlib
import inspect
from dataclasses import dataclass
from typing import Any

from drivers.clock import Clock, MonotonicClock
from drivers.gantry.base import MotionLimits, Travel
from zenpickd.config import Config, ConfigError

# backend name -> "module:Class" per device kind
BACKENDS: dict[str, dict[str, str]] = {
    "camera": {
        "sim": "drivers.camera.sim:SimCamera",
        "replay": "drivers.camera.replay:ReplayCamera",
        "openni2": "drivers.camera.openni2:OpenNI2Camera",
    },
    "gantry": {
        "sim": "drivers.gantry.sim:SimGantry",
        "canopen": "drivers.gantry.canopen402:CanopenGantry",
        "serial": "drivers.gantry.grbl:GrblGantry",
    },
    "gripper": {
        "sim": "drivers.gripper.sim:SimGripper",
        "canopen": "drivers.gripper.canopen401:CanopenGripper",
        "plc": "drivers.gripper.plc:PlcGripper",
    },
    "plc": {
        "sim": "drivers.plc.sim:SimPlc",
        "modbus": "drivers.plc.modbus:ModbusPlc",
    },
}


@dataclass
class Devices:
    camera: Any
    gantry: Any
    gripper: Any
    plc: Any
    clock: Clock
    world: Any = None
    emulators: list | None = None

    def items(self):
        return {"camera": self.camera, "gantry": self.gantry, "gripper": self.gripper,
                "plc": self.plc}.items()


def travel_of(cfg: Config) -> Travel:
    return Travel(**cfg.gantry.travel.model_dump())


def limits_of(cfg: Config) -> MotionLimits:
    g = cfg.gantry
    return MotionLimits(v_xy=g.v_xy, a_xy=g.a_xy, v_z=g.v_z, a_z=g.a_z,
                        v_yaw=g.v_yaw, a_yaw=g.a_yaw)


def _load(kind: str, backend: str):
    try:
        target = BACKENDS[kind][backend]
    except KeyError:
        raise ConfigError(
            f"{kind}.backend = {backend!r}: unknown; choose one of {sorted(BACKENDS[kind])}"
        ) from None
    mod, cls = target.split(":")
    try:
        return getattr(importlib.import_module(mod), cls)
    except (ImportError, AttributeError) as err:
        raise ConfigError(f"{kind}.backend = {backend!r}: {target} unavailable: {err}") from None


def _construct(kind: str, cls, args: dict[str, Any], options: dict[str, Any]):
    params = inspect.signature(cls).parameters
    takes_kwargs = any(p.kind is p.VAR_KEYWORD for p in params.values())
    for key in options:
        if key not in params and not takes_kwargs:
            raise ConfigError(
                f"{kind}.options.{key} = {options[key]!r}: unknown option for {cls.__name__}"
            )
    kw = {k: v for k, v in args.items() if k in params or takes_kwargs}
    try:
        return cls(**kw, **options)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{kind}.options: {cls.__name__} refused them: {err}") from None


def make_world(cfg: Config):
    """The pybullet world for sim backends (one per daemon), built from the
    daemon's own gripper geometry and motion limits so both sides agree."""
    import dataclasses

    from drivers.gripper.geometry import FingerGeometry
    from drivers.sim.config import GripperConfig, WorldConfig
    from drivers.sim.waste import ObjectMix
    from drivers.sim.world import World

    geom = FingerGeometry(**cfg.gripper_geometry.model_dump())
    extra = dict(cfg.sim.world)
    known = {f.name for f in dataclasses.fields(WorldConfig)}
    for key in extra:
        if key not in known:
            raise ConfigError(f"sim.world.{key} = {extra[key]!r}: unknown; known: {sorted(known)}")
    try:
        wcfg = WorldConfig(gripper=GripperConfig(geometry=geom), limits=limits_of(cfg), **extra)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"sim.world: {err}") from None
    try:
        mix = ObjectMix.load(cfg.sim.objects_file)
    except ValueError as err:
        raise ConfigError(f"sim.objects_file: {err}") from None
    if cfg.sim.objects is not None:
        mix = mix.model_copy(update={"count": cfg.sim.objects})
    return World(wcfg, seed=cfg.sim.seed, objects=mix)


class _Realtime:
    """Steps the world against the wall clock in a thread (for wire emulators)."""

    def __init__(self, world) -> None:
        import threading

        self.world, self._stop = world, threading.Event()
        self._thread = threading.Thread(target=world.run_realtime, args=(self._stop,),
                                        name="world-realtime", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


def start_emulators(cfg: Config, world, options: dict[str, dict]) -> list:
    """Start the emulator of every device whose options say ``emulate = true``,
    on ``world``; fills in the addresses they got (pty path, TCP port) in
    ``options`` (kind -> driver options). Returns objects with ``stop()``."""
    started: list = [_Realtime(world)]
    park = world.config.park
    home = dict(zip(("x", "y", "z", "yaw"), park.as_tuple(), strict=True))
    want = {k: bool(d.options.get("emulate")) for k, d in
            (("camera", cfg.camera), ("gantry", cfg.gantry), ("gripper", cfg.gripper),
             ("plc", cfg.plc))}
    if want["plc"] and cfg.plc.backend == "modbus":
        from drivers.emulators.modbus_plc import ModbusPlcEmulator

        emu = ModbusPlcEmulator(world, host="127.0.0.1", port=0,
                                drive_gripper=cfg.gripper.backend == "plc")
        port = emu.start()
        started.append(emu)
        options["plc"]["port"] = port
        if cfg.gripper.backend == "plc":
            options["gripper"]["port"] = port
    if want["gantry"] and cfg.gantry.backend == "canopen":
        # emulate = "processes": one process per drive on the loopback relay bus,
        # the world follows their positions (drivers/emulators/cia402_process.py);
        # emulate = true: the drives in this process on the configured bus
        o = options["gantry"]
        if cfg.gantry.options.get("emulate") == "processes":
            from drivers.emulators.cia402_process import DriveProcesses

            emu = DriveProcesses(world, home_positions=home).start()
            o["interface"], o["channel"] = emu.interface, emu.channel
        else:
            from drivers.emulators.cia402 import Cia402Gantry

            emu = Cia402Gantry(world, channel=o.get("channel", "zenpick"),
                               interface=o.get("interface", "virtual"), home_positions=home)
            emu.start()
        started.append(emu)
    if want["gantry"] and cfg.gantry.backend == "serial":
        from drivers.emulators.grbl import GrblEmulator

        # [gantry.options.emulator]: the emulated controller (firmware, $ settings,
        # switch positions, boot); the driver never sees these options
        spec = dict(options["gantry"].pop("emulator", None) or {})
        try:
            emu = GrblEmulator(world, limits=limits_of(cfg), **spec)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"gantry.options.emulator: {err}") from None
        options["gantry"]["port"] = emu.start()
        started.append(emu)
    if want["gripper"] and cfg.gripper.backend == "canopen":
        from drivers.emulators.cia401 import Cia401Gripper

        o = options["gripper"]
        emu = Cia401Gripper(world, channel=o.get("channel", "zenpick"),
                            interface=o.get("interface", "virtual"))
        emu.start()
        started.append(emu)
    return started


def build_devices(cfg: Config) -> Devices:
    if cfg.gantry.backend == "serial" and cfg.gantry.options.get("axes", "xyza") != "xyza":
        raise ConfigError(
            f"gantry.options.axes = {cfg.gantry.options.get('axes')!r}: the daemon picks at "
            "every angle and needs the yaw axis; use a 4-axis (grblHAL-class) controller "
            "with axes = 'xyza'")
    kinds = {"camera": cfg.camera, "gantry": cfg.gantry, "gripper": cfg.gripper, "plc": cfg.plc}
    needs_world = any(d.backend == "sim" or d.options.get("emulate") for d in kinds.values())
    world = make_world(cfg) if needs_world else None
    options = {k: {o: v for o, v in d.options.items() if o != "emulate"}
               for k, d in kinds.items()}
    clock: Clock = MonotonicClock()
    emulators: list = []
    if world is not None and all(d.backend == "sim" for d in kinds.values()):
        from drivers.sim.lockstep import SimClock

        # lockstep: the world moves when awaited; computing is charged on it
        clock = SimClock(world, compute_latency=cfg.sim.compute_latency)
    elif world is not None:
        emulators = start_emulators(cfg, world, options)  # the world runs in wall time
    args = {"world": world, "limits": limits_of(cfg), "clock": clock, "travel": travel_of(cfg),
            "frame_rate": cfg.sim.camera_fps}
    built = {}
    try:
        for kind, dev in kinds.items():
            cls = _load(kind, dev.backend)
            built[kind] = _construct(kind, cls, args, options[kind])
    except BaseException:
        stop_emulators(emulators)
        raise
    return Devices(clock=clock, world=world, emulators=emulators, **built)


def stop_emulators(emulators: list | None) -> None:
    for emu in reversed(emulators or []):
        try:
            emu.stop()
        except Exception:  # stopping one must not keep the others running
            pass
