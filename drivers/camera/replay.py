"""Replay of recorded depth frames, and the recorder that makes them.

A recording is a directory:

    meta.json        {"format": "zenpick-depth", "version": 1, "camera": name,
                      "intrinsics": {...} | null, "frames": [{"file", "seq", "t"}, ...]}
    000000.npz       depth (H, W) float32 metres (0 = invalid), exact
    ...

``Recorder`` writes each frame to a temporary name, fsyncs and renames it,
then rewrites ``meta.json`` the same way, so a crash leaves a recording
that plays up to its last complete frame. ``ReplayCamera`` plays the
frames at the recorded pace (``rate=None``), a fixed rate in Hz, or as fast
as asked (``rate=0``), optionally looping; frame ``t`` and ``seq`` are kept
as recorded (a loop adds the recording's span to ``t`` and its length to
``seq`` each lap, so both stay monotonic).
"""

from __future__ import annotations

import asyncio
import json
import os
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from drivers.camera.base import Camera, DepthFrame, Intrinsics
from drivers.errors import DeviceError, DeviceLost, DeviceTimeout
from drivers.health import Health, HealthState

FORMAT, VERSION = "zenpick-depth", 1


def _atomic_write(path: Path, write) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class Recorder:
    """Write frames from any Camera into ``directory`` (created if missing)."""

    def __init__(self, directory: str | os.PathLike, camera_name: str = "camera") -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        if (self.dir / "meta.json").exists():
            raise FileExistsError(f"{self.dir} already holds a recording")
        self.meta: dict = {"format": FORMAT, "version": VERSION, "camera": camera_name,
                           "intrinsics": None, "frames": []}

    def add(self, frame: DepthFrame) -> None:
        depth = np.asarray(frame.depth)
        if depth.ndim != 2 or depth.dtype != np.float32:
            raise ValueError(f"depth must be (H, W) float32, got {depth.shape} {depth.dtype}")
        name = f"{len(self.meta['frames']):06d}.npz"
        _atomic_write(self.dir / name, lambda f: np.savez(f, depth=depth))
        if frame.intrinsics is not None and self.meta["intrinsics"] is None:
            self.meta["intrinsics"] = asdict(frame.intrinsics)
        self.meta["frames"].append({"file": name, "seq": int(frame.seq), "t": float(frame.t)})
        text = json.dumps(self.meta, indent=1).encode()
        _atomic_write(self.dir / "meta.json", lambda f: f.write(text))

    async def record(self, camera: Camera, n: int, timeout: float = 2.0) -> None:
        """Capture ``n`` frames from an open ``camera`` and add them."""
        for _ in range(n):
            self.add(await camera.capture(timeout))


def load_meta(directory: str | os.PathLike) -> dict:
    path = Path(directory) / "meta.json"
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"no recording: {path} missing") from None
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise ValueError(f"{path}: expected format {FORMAT} v{VERSION}, got "
                         f"{meta.get('format')} v{meta.get('version')}")
    return meta


class ReplayCamera(Camera):
    """A Camera that plays a recording directory."""

    def __init__(self, directory: str | os.PathLike, rate: float | None = None,
                 loop: bool = False, name: str = "camera") -> None:
        if rate is not None and rate < 0:
            raise ValueError(f"rate must be None (recorded pace), 0 (free) or > 0 Hz, got {rate}")
        self.name, self.dir, self.rate, self.loop = name, Path(directory), rate, loop
        self._frames: list[dict] = []
        self._intr: Intrinsics | None = None
        self._i = 0
        self._start: float | None = None
        self._state, self._detail = HealthState.OFFLINE, "not opened"

    async def open(self) -> None:
        try:
            meta = load_meta(self.dir)
        except (OSError, ValueError) as e:
            self._state, self._detail = HealthState.FAULT, str(e)
            raise DeviceError(self.name, str(e)) from e
        self._frames = meta["frames"]
        if not self._frames:
            raise DeviceError(self.name, f"recording {self.dir} has no frames")
        self._intr = Intrinsics(**meta["intrinsics"]) if meta["intrinsics"] else None
        self._i, self._start = 0, None
        self._state, self._detail = HealthState.OK, f"replay {self.dir} ({len(self._frames)})"

    def _span(self) -> float:
        """Recorded duration of one lap: first to last frame plus one frame gap."""
        t = [f["t"] for f in self._frames]
        return t[-1] - t[0] + (t[-1] - t[-2] if len(t) > 1 else 0.0)

    def _due(self, k: int) -> float:
        """Seconds after the first frame that frame number ``k`` is due."""
        if self.rate:
            return k / self.rate
        lap, i = divmod(k, len(self._frames))
        return lap * self._span() + self._frames[i]["t"] - self._frames[0]["t"]

    async def capture(self, timeout: float = 2.0) -> DepthFrame:
        if not self._frames:
            raise DeviceLost(self.name, "not opened")
        n = len(self._frames)
        if self._i >= n and not self.loop:
            self._state, self._detail = HealthState.OFFLINE, "end of recording"
            raise DeviceLost(self.name, f"end of recording {self.dir} after {n} frames")
        now = time.monotonic()
        if self._start is None:
            self._start = now
        wait = 0.0 if self.rate == 0 else self._start + self._due(self._i) - now
        if wait > timeout:
            await asyncio.sleep(timeout)
            raise DeviceTimeout(self.name, f"next frame due in {wait:.3f} s > {timeout} s")
        if wait > 0:
            await asyncio.sleep(wait)
        lap, i = divmod(self._i, n)
        rec = self._frames[i]
        try:
            with np.load(self.dir / rec["file"]) as z:
                depth = z["depth"]
        except (OSError, KeyError, ValueError) as e:
            self._state, self._detail = HealthState.FAULT, f"{rec['file']}: {e}"
            raise DeviceError(self.name, f"bad frame file {rec['file']}: {e}") from e
        self._i += 1
        t = rec["t"] + lap * self._span()
        seq = rec["seq"] + lap * (self._frames[-1]["seq"] + 1 - self._frames[0]["seq"])
        return DepthFrame(depth=depth, t=t, seq=seq, intrinsics=self._intr,
                          meta={"source": "replay", "file": rec["file"]})

    def health(self) -> Health:
        return Health(self._state, self._detail)
