"""CiA 402 drives in their own processes, one per axis, on a bus across processes.

A drive is its own device with its own clock: each axis runs
``drivers.emulators.cia402.Cia402Gantry`` (one node) in a process of its
own (``python -m drivers.emulators.cia402_process``), with its own
kinematic axis (``KinematicCell``) stepped every 1 ms by its own thread, on the
loopback relay bus (``drivers.canopen.udpbus``; its hub is a process too).

Coupling to the world, not over our CAN traffic: ``SharedAxes``, a
``multiprocessing.shared_memory`` block of (position, velocity) per axis
(float64), that each drive process writes every step and the world's
gantry reads on every step (``GantryModel.follow``). The world therefore
shows where the drives are; it does not command them (an e-stop in the
world does not halt them: the PLC's e-stop chain does that on a real
cell, and the drivers stop them over CAN).

``DriveProcesses`` starts and stops them and speaks to each over its
stdin/stdout (one JSON object a line): faults for tests (``silence``,
``reboot``, ``inject_following_error``), object values (``value``) and
the drive's record of received motion commands (``motion_commands``).
Every child ends when its stdin closes, so none outlives the process that
started it, however that one ended.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import subprocess
import sys
import threading
import time
from multiprocessing import resource_tracker, shared_memory
from pathlib import Path

from drivers.canopen.device import Received
from drivers.emulators.cia402 import DEFAULT_NODES, DEFAULT_SCALES, DriveSettings, settings_for

AXES = ("x", "y", "z", "yaw")
ROOT = Path(__file__).resolve().parents[2]


class SharedAxes:
    """(position, velocity) per axis in shared memory; ``axes`` = the ones read."""

    SIZE = 16 * len(AXES)

    def __init__(self, name: str | None = None, axes: tuple[str, ...] = AXES) -> None:
        if name is None:
            self.shm = shared_memory.SharedMemory(create=True, size=self.SIZE)
            self.owner = True
        else:
            self.shm = shared_memory.SharedMemory(name=name)
            self.owner = False
            # only the creator may unlink it: Python < 3.13 tracks every attach
            with contextlib.suppress(Exception):
                resource_tracker.unregister(self.shm._name, "shared_memory")
        self.axes = tuple(axes)
        self._view = self.shm.buf.cast("d")

    @property
    def name(self) -> str:
        return self.shm.name

    def write(self, ax: str, pos: float, vel: float) -> None:
        k = 2 * AXES.index(ax)
        self._view[k + 1] = vel
        self._view[k] = pos

    def read(self) -> dict[str, tuple[float, float]]:
        out = {}
        for ax in self.axes:
            k = 2 * AXES.index(ax)
            out[ax] = (self._view[k], self._view[k + 1])
        return out

    def close(self) -> None:
        self._view.release()
        self.shm.close()
        if self.owner:
            with contextlib.suppress(FileNotFoundError):
                self.shm.unlink()


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in env.get(
        "PYTHONPATH", "").split(os.pathsep) if p])
    return env


class _Child:
    def __init__(self, args: list[str]) -> None:
        self.proc = subprocess.Popen([sys.executable, *args], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, env=_env(), cwd=ROOT)
        self._lock = threading.Lock()

    def line(self, timeout: float) -> dict:
        result: list[str] = []
        t = threading.Thread(target=lambda: result.append(self.proc.stdout.readline()),
                             daemon=True)
        t.start()
        t.join(timeout)
        if not result or not result[0]:
            raise RuntimeError(f"{self.proc.args[1:3]}: no answer within {timeout} s "
                               f"(exit code {self.proc.poll()})")
        return json.loads(result[0])

    def ask(self, cmd: str, timeout: float = 5.0, **kw) -> dict:
        with self._lock:
            self.proc.stdin.write(json.dumps({"cmd": cmd, **kw}) + "\n")
            self.proc.stdin.flush()
            return self.line(timeout)

    def end(self) -> None:
        if self.proc.poll() is None:
            try:
                self.ask("stop", timeout=3.0)
            except (RuntimeError, OSError, ValueError):
                pass
            try:
                self.proc.wait(3.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(3.0)
        for f in (self.proc.stdin, self.proc.stdout):
            if f is not None:
                f.close()


class DriveProcesses:
    """One process per drive (and one for the bus relay), coupled to ``world``.

    ``channel`` / ``interface`` name the bus for the drivers once ``start()``
    returned. Settings as ``Cia402Gantry``'s (``cia402.settings_for``)."""

    interface = "udp_relay"

    def __init__(self, world, nodes: dict[str, int] | None = None,
                 scales: dict[str, float] | None = None,
                 settings: DriveSettings | dict[str, DriveSettings] | None = None,
                 home_positions: dict[str, float] | None = None, tick: float = 0.005,
                 start_timeout: float = 30.0) -> None:
        self.world = world
        self.nodes = dict(nodes or DEFAULT_NODES)
        self.scales = {ax: (scales or DEFAULT_SCALES)[ax] for ax in self.nodes}
        self.settings = settings_for(self.nodes, self.scales, settings, home_positions)
        self.tick, self.start_timeout = tick, start_timeout
        self.channel: str | None = None
        self.shared: SharedAxes | None = None
        self._hub: _Child | None = None
        self._drives: dict[str, _Child] = {}

    def start(self) -> DriveProcesses:
        try:
            self._hub = _Child(["-m", "drivers.canopen.udpbus"])
            self.channel = f"127.0.0.1:{self._hub.line(self.start_timeout)['port']}"
            self.shared = SharedAxes(axes=tuple(self.nodes))
            with self.world.lock:
                for ax in self.nodes:
                    self.shared.write(ax, self.world.gantry.position[ax], 0.0)
                self.world.gantry.follow(self.shared.read)
            for ax, nid in self.nodes.items():
                spec = {"axis": ax, "node_id": nid, "scale": self.scales[ax],
                        "settings": dataclasses.asdict(self.settings[ax]),
                        "channel": self.channel, "shm": self.shared.name, "tick": self.tick,
                        "serial": nid}
                self._drives[ax] = _Child(["-m", "drivers.emulators.cia402_process",
                                           json.dumps(spec)])
            for ax, child in self._drives.items():
                got = child.line(self.start_timeout)
                if not got.get("ready"):
                    raise RuntimeError(f"drive {ax} did not start: {got}")
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        for child in self._drives.values():
            child.end()
        self._drives.clear()
        if self._hub is not None:
            with contextlib.suppress(OSError):
                self._hub.proc.stdin.close()          # the hub ends with its stdin
            try:
                self._hub.proc.wait(3.0)
            except subprocess.TimeoutExpired:
                self._hub.proc.kill()
                self._hub.proc.wait(3.0)
            self._hub.proc.stdout.close()
            self._hub = None
        if self.shared is not None:
            with self.world.lock:
                self.world.gantry.follow(None)
            self.shared.close()
            self.shared = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- for tests ---------------------------------------------------------------------
    @property
    def pids(self) -> dict[str, int]:
        return {ax: c.proc.pid for ax, c in self._drives.items()}

    def motion_commands(self, axis: str) -> list[Received]:
        """Every RPDO object and SDO write to 0x6040/0x607A the drive received
        (times from the drive process's monotonic clock = this machine's)."""
        rows = self._drives[axis].ask("motion_commands")["rows"]
        return [Received(*r) for r in rows]

    def silence(self, axis: str, silent: bool = True) -> None:
        self._drives[axis].ask("silence", silent=silent)

    def reboot(self, axis: str) -> None:
        self._drives[axis].ask("reboot")

    def inject_following_error(self, axis: str) -> None:
        self._drives[axis].ask("inject_following_error")

    def value(self, axis: str, index: int, sub: int = 0) -> int:
        return int(self._drives[axis].ask("value", index=index, sub=sub)["value"])


def _serve(spec: dict) -> None:
    """A drive process: one CiA 402 drive, its own axis and clock."""
    from drivers.emulators.cia402 import MOTION_OBJECTS, Cia402Gantry
    from drivers.emulators.standin import KinematicCell

    ax = spec["axis"]
    shared = SharedAxes(spec["shm"])
    cell = KinematicCell()
    cell.gantry.position[ax] = shared.read()[ax][0]
    stop = threading.Event()

    def step_and_publish() -> None:     # the drive's own clock: 1 ms steps
        last = time.monotonic()
        while not stop.wait(0.001):
            now = time.monotonic()
            with cell.lock:
                cell.step(now - last)
                shared.write(ax, cell.gantry.position[ax], cell.gantry.axis_velocity(ax))
            last = now

    stepper = threading.Thread(target=step_and_publish, daemon=True)
    stepper.start()

    settings = DriveSettings(**spec["settings"]).with_(serial=spec["serial"])
    emu = Cia402Gantry(cell, channel=spec["channel"], interface="udp_relay",
                       nodes={ax: spec["node_id"]}, scales={ax: spec["scale"]},
                       settings={ax: settings}, tick=spec["tick"])
    emu.start()
    drive = emu.drives[ax]
    print(json.dumps({"ready": True, "pid": os.getpid()}), flush=True)
    try:
        for line in sys.stdin:
            req = json.loads(line)
            cmd, out = req.get("cmd"), {"ok": True}
            if cmd == "stop":
                print(json.dumps(out), flush=True)
                break
            if cmd == "motion_commands":
                with emu._mutex:
                    out["rows"] = [dataclasses.astuple(r) for r in drive.received
                                   if (r.index, r.sub) in MOTION_OBJECTS]
            elif cmd == "silence":
                emu.silence(ax, bool(req.get("silent", True)))
            elif cmd == "reboot":
                emu.reboot(ax)
            elif cmd == "inject_following_error":
                emu.inject_following_error(ax)
            elif cmd == "value":
                with emu._mutex:
                    out["value"] = drive.value(int(req["index"]), int(req.get("sub", 0)))
            else:
                out = {"ok": False, "error": f"unknown command {cmd!r}"}
            print(json.dumps(out), flush=True)
    finally:
        emu.stop()
        stop.set()
        stepper.join(1)
        shared.close()


if __name__ == "__main__":
    _serve(json.loads(sys.argv[1]))
