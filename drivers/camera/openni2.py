"""Depth camera through OpenNI2 (Asus Xtion and alike), optional extra.

The bindings are a module with the ``openni.openni2`` surface: by default
that package (``pip install .[openni]`` plus the native ``libOpenNI2.so``:
``library_path`` is a directory holding it, or None for the package's
search), or ``bindings`` = another module path (``"pkg.mod"`` or
``"pkg.mod:attr"``) or the object itself (``drivers.emulators.openni2``).
Nothing is imported at module import time: ``open()`` raises a DeviceError
naming what is missing (the package, the library, or a device).

At ``open()`` the depth stream is set to ``width`` x ``height`` at ``fps``
in DEPTH_1_MM, or DEPTH_100_UM where the device lists only that, and the
mode it then reports is checked: another one is ``DeviceRefused`` naming
the mode got and the mode wanted (a PS1080's depth stream starts in QVGA;
a recording keeps its recorded mode). Frames: 16-bit counts -> float32
metres (x 1e-3 or x 1e-4 by the format), 0 = invalid; ``t`` is the host's
monotonic time at arrival. Intrinsics come from each frame's size and the
FOVs the stream reports (OpenNI2's own depth-to-world conversion: ``fx =
W / (2 tan(hfov / 2))``, principal point at ``(W / 2, H / 2)``).

``capture(timeout)`` waits with ``wait_for_any_stream(timeout)`` and only
then reads (a frame is pending, so the read cannot block); no frame in
time is ``DeviceTimeout`` and health DEGRADED, and no read is left blocked
for the next capture to queue behind.
"""

from __future__ import annotations

import asyncio
import importlib
import math
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from drivers.camera.base import Camera, DepthFrame, Intrinsics
from drivers.errors import DeviceError, DeviceLost, DeviceRefused, DeviceTimeout
from drivers.health import Health, HealthState

DEFAULT_BINDINGS = "openni.openni2"
_XTION_HFOV, _XTION_VFOV = 1.0145, 0.7898   # PS1080: 58.1 x 45.3 degrees
# how long past the wait's own timeout the executor may take before the read
# counts as blocked (the bindings hung)
_GRACE = 1.0


def _fmt_name(ni, fmt: int) -> str:
    for name in ("DEPTH_1_MM", "DEPTH_100_UM", "SHIFT_9_2", "SHIFT_9_3"):
        if int(getattr(ni, f"PIXEL_FORMAT_{name}", -1)) == fmt:
            return name
    return f"pixel format {fmt}"


def _mode_key(mode) -> tuple[int, int, int, int]:
    return (int(mode.pixelFormat), int(mode.resolutionX), int(mode.resolutionY), int(mode.fps))


class OpenNI2Camera(Camera):
    """A depth camera through OpenNI2; see the module docstring.

    uri: a device URI or an ``.oni`` file, None = any device; hfov/vfov
    (rad): used only if the stream does not report its FOVs.
    """

    def __init__(self, uri: str | None = None, library_path: str | None = None,
                 width: int = 640, height: int = 480, fps: int = 30,
                 hfov: float | None = None, vfov: float | None = None,
                 bindings: str | Any = DEFAULT_BINDINGS, name: str = "camera") -> None:
        self.name, self.uri, self.library_path = name, uri, library_path
        self.width, self.height, self.fps = width, height, fps
        self.hfov, self.vfov, self.bindings = hfov, vfov, bindings
        self._ni: Any = None
        self._dev = self._stream = None
        self._seq = 0
        self._scale = 1e-3
        self._format = ""
        self._fov = (hfov or _XTION_HFOV, vfov or _XTION_VFOV)
        self._intr: Intrinsics | None = None
        self._timeouts = 0
        self._ok_detail = ""
        self._busy: asyncio.Future | None = None
        self._exec = ThreadPoolExecutor(1, thread_name_prefix="openni2")
        self._state, self._detail = HealthState.OFFLINE, "not opened"

    def _fail(self, msg: str, cls=DeviceError, state: HealthState = HealthState.FAULT):
        self._state, self._detail = state, msg
        return cls(self.name, msg)

    @property
    def intrinsics(self) -> Intrinsics | None:
        """Of the last frame (before the first: of the mode set at open)."""
        return self._intr

    @property
    def mode(self) -> tuple[int, int, int, str] | None:
        """(width, height, fps, pixel format name) after open."""
        return None if self._stream is None else (self.width, self.height, self.fps,
                                                  self._format)

    # -- open ----------------------------------------------------------------
    def _load(self):
        b = self.bindings
        if not isinstance(b, str):
            return b
        mod, _, attr = b.partition(":")
        try:
            m = importlib.import_module(mod)
        except ImportError as e:
            if b == DEFAULT_BINDINGS:
                raise self._fail("OpenNI2 support not installed: the 'openni' package is "
                                 "missing (pip install 'zenpick[openni]')") from e
            raise self._fail(f"OpenNI2 bindings {b!r} not importable: {e}") from e
        try:
            return getattr(m, attr) if attr else m
        except AttributeError as e:
            raise self._fail(f"OpenNI2 bindings {b!r}: no attribute {attr!r}") from e

    async def open(self) -> None:
        ni = self._load()
        self._ni = ni
        loop = asyncio.get_running_loop()
        try:
            await loop.run_in_executor(self._exec, lambda: ni.initialize(self.library_path)
                                       if self.library_path else ni.initialize())
        except Exception as e:
            where = self.library_path or "the default library path"
            raise self._fail(f"libOpenNI2.so not loadable from {where}: {e}") from e
        try:
            await loop.run_in_executor(self._exec, self._open_stream)
        except DeviceError as e:
            self._state, self._detail = HealthState.FAULT, e.message
            await self._release()
            raise
        except Exception as e:
            await self._release()
            raise self._fail(f"no OpenNI2 depth device ({self.uri or 'any'}): {e}",
                             DeviceLost) from e
        self._ok_detail = (f"OpenNI2 {self.uri or 'any'}: {self.width}x{self.height}"
                           f"@{self.fps} {self._format}")
        self._state, self._detail = HealthState.OK, self._ok_detail

    def _open_stream(self) -> None:
        """In the executor: device, depth stream, mode, FOVs, start."""
        ni = self._ni
        dev = (ni.Device.open_any() if self.uri is None
               else ni.Device.open_file(self.uri.encode()))
        self._dev = dev
        stream = dev.create_depth_stream()
        if stream is None:
            raise DeviceError(self.name, f"OpenNI2 device {self.uri or 'any'} has no depth "
                                         "sensor")
        self._stream = stream
        fmt = self._set_mode(ni, dev, stream)
        self._format = _fmt_name(ni, fmt)
        self._scale = 1e-3 if fmt == int(ni.PIXEL_FORMAT_DEPTH_1_MM) else 1e-4
        self._fov = self._read_fovs(stream)
        self._intr = self._intrinsics(self.width, self.height)
        stream.start()

    def _set_mode(self, ni, dev, stream) -> int:
        """Set the wanted mode and check what the stream reports; the format."""
        mm, um = int(ni.PIXEL_FORMAT_DEPTH_1_MM), int(ni.PIXEL_FORMAT_DEPTH_100_UM)
        size = (self.width, self.height, self.fps)
        want = f"{self.width}x{self.height}@{self.fps} DEPTH_1_MM or DEPTH_100_UM"
        info = dev.get_sensor_info(ni.SENSOR_DEPTH)
        listed = [_mode_key(m) for m in (info.videoModes if info is not None else [])]
        offered = {m[0] for m in listed if m[1:] == size}
        if listed and not offered & {mm, um}:
            have = ", ".join(f"{x}x{y}@{f} {_fmt_name(ni, p)}" for p, x, y, f in listed)
            raise DeviceRefused(self.name, f"depth mode {want} not offered by the device; "
                                           f"it offers: {have}")
        fmt = mm if (mm in offered or not listed) else um
        why = ""
        try:
            stream.set_video_mode(ni.VideoMode(pixelFormat=fmt, resolutionX=self.width,
                                               resolutionY=self.height, fps=self.fps))
        except Exception as e:    # a recording refuses every set: its mode is checked below
            why = f" (set_video_mode: {e!r})"
        p, x, y, f = _mode_key(stream.get_video_mode())
        if (x, y, f) != size or p not in (mm, um):
            raise DeviceRefused(self.name, f"depth mode is {x}x{y}@{f} {_fmt_name(ni, p)}, "
                                           f"wanted {want}{why}")
        return p

    def _read_fovs(self, stream) -> tuple[float, float]:
        got = []
        for read, fallback in ((stream.get_horizontal_fov, self.hfov or _XTION_HFOV),
                               (stream.get_vertical_fov, self.vfov or _XTION_VFOV)):
            try:
                v = float(read())
            except Exception:
                v = fallback
            if not (math.isfinite(v) and 0.0 < v < math.pi):
                raise DeviceError(self.name, f"field of view {v} rad reported by the stream "
                                             "is not in (0, pi)")
            got.append(v)
        return got[0], got[1]

    def _intrinsics(self, w: int, h: int) -> Intrinsics:
        fx = 0.5 * w / math.tan(0.5 * self._fov[0])
        fy = 0.5 * h / math.tan(0.5 * self._fov[1])
        return Intrinsics(w, h, fx, fy, 0.5 * w, 0.5 * h)

    # -- capture -------------------------------------------------------------
    def _read(self, timeout: float):
        """In the executor: None if no frame within ``timeout`` s."""
        if self._ni.wait_for_any_stream([self._stream], timeout) is None:
            return None
        frame = self._stream.read_frame()         # pending: returns at once
        w, h = int(frame.width), int(frame.height)
        buf = np.frombuffer(frame.get_buffer_as_uint16(), dtype=np.uint16)
        if buf.size != w * h:
            raise ValueError(f"frame of {buf.size} pixels for {w}x{h}")
        depth = buf.reshape(h, w).astype(np.float32) * np.float32(self._scale)
        return depth, int(frame.timestamp), int(frame.frameIndex)

    async def capture(self, timeout: float = 2.0) -> DepthFrame:
        if self._stream is None:
            raise DeviceLost(self.name, "not opened")
        if self._busy is not None and not self._busy.done():
            raise self._fail("the previous depth read is still blocked", DeviceTimeout)
        loop = asyncio.get_running_loop()
        fut = loop.run_in_executor(self._exec, self._read, timeout)
        self._busy = fut
        try:
            got = await asyncio.wait_for(asyncio.shield(fut), timeout + _GRACE)
        except TimeoutError:
            raise self._fail(f"depth read blocked past {timeout + _GRACE:.1f} s",
                             DeviceTimeout) from None
        except Exception as e:
            raise self._fail(f"depth read failed: {e}", DeviceLost) from e
        if got is None:
            self._timeouts += 1
            raise self._fail(f"no depth frame within {timeout} s ({self._timeouts} in a row)",
                             DeviceTimeout, HealthState.DEGRADED)
        depth, device_us, index = got
        self._timeouts = 0
        self._state, self._detail = HealthState.OK, self._ok_detail
        h, w = depth.shape
        if self._intr is None or (self._intr.width, self._intr.height) != (w, h):
            self._intr = self._intrinsics(w, h)
        self._seq += 1
        return DepthFrame(depth, time.monotonic(), self._seq, self._intr,
                          {"source": "openni2", "pixel_format": self._format,
                           "device_timestamp_us": device_us, "frame_index": index})

    async def _release(self) -> None:
        stream, dev, ni = self._stream, self._dev, self._ni
        self._stream = self._dev = None
        for fn in (getattr(stream, "stop", None), getattr(dev, "close", None),
                   getattr(ni, "unload", None)):
            if fn is not None:
                try:
                    fn()
                except Exception:   # releasing one must not keep the others
                    pass

    async def close(self) -> None:
        await self._release()
        self._ni = None
        self._exec.shutdown(wait=False)
        self._state, self._detail = HealthState.OFFLINE, "closed"

    def health(self) -> Health:
        return Health(self._state, self._detail)
