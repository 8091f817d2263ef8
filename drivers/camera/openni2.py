"""Depth camera through OpenNI2 (Asus Xtion and alike), optional extra.

Needs ``pip install .[openni]`` (the ``openni`` package) and the native
``libOpenNI2.so`` (``library_path``: a directory holding it, or None for
the package's default search). Nothing is imported at module import time:
``open()`` raises a DeviceError naming what is missing (the package, the
library, or a device). Frames: 16-bit depth in millimetres -> float32
metres, 0 = invalid; ``t`` is the host's monotonic time at arrival.
"""

from __future__ import annotations

import asyncio
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from drivers.camera.base import Camera, DepthFrame, Intrinsics
from drivers.errors import DeviceError, DeviceLost, DeviceTimeout
from drivers.health import Health, HealthState


class OpenNI2Camera(Camera):
    def __init__(self, uri: str | None = None, library_path: str | None = None,
                 width: int = 640, height: int = 480, fps: int = 30,
                 hfov: float | None = None, name: str = "camera") -> None:
        self.name, self.uri, self.library_path = name, uri, library_path
        self.width, self.height, self.fps, self.hfov = width, height, fps, hfov
        self._dev = self._stream = None
        self._openni2 = None
        self._seq = 0
        self._intr: Intrinsics | None = None
        self._exec = ThreadPoolExecutor(1, thread_name_prefix="openni2")
        self._state, self._detail = HealthState.OFFLINE, "not opened"

    def _fail(self, msg: str, cls=DeviceError):
        self._state, self._detail = HealthState.FAULT, msg
        return cls(self.name, msg)

    async def open(self) -> None:
        try:
            from openni import openni2  # optional extra
        except ImportError as e:
            raise self._fail("OpenNI2 support not installed: the 'openni' package is missing "
                             "(pip install 'zenpick[openni]')") from e
        self._openni2 = openni2
        loop = asyncio.get_running_loop()
        try:
            await loop.run_in_executor(self._exec, lambda: openni2.initialize(self.library_path)
                                       if self.library_path else openni2.initialize())
        except Exception as e:
            where = self.library_path or "the default library path"
            raise self._fail(f"libOpenNI2.so not loadable from {where}: {e}") from e
        try:
            self._dev = await loop.run_in_executor(
                self._exec, lambda: openni2.Device.open_any() if self.uri is None
                else openni2.Device.open_file(self.uri.encode()))
            self._stream = self._dev.create_depth_stream()
            self._stream.start()
        except Exception as e:
            raise self._fail(f"no OpenNI2 depth device ({self.uri or 'any'}): {e}",
                             DeviceLost) from e
        try:
            fov = float(self._stream.get_horizontal_fov())
        except Exception:
            fov = self.hfov or 1.0226   # Xtion: 58.6 degrees
        fx = 0.5 * self.width / np.tan(0.5 * fov)
        self._intr = Intrinsics(self.width, self.height, fx, fx, self.width / 2, self.height / 2)
        self._state, self._detail = HealthState.OK, f"OpenNI2 {self.uri or 'any'}"

    def _read(self) -> np.ndarray:
        frame = self._stream.read_frame()
        buf = np.frombuffer(frame.get_buffer_as_uint16(), dtype=np.uint16)
        return buf.reshape(frame.height, frame.width).astype(np.float32) * 1e-3

    async def capture(self, timeout: float = 2.0) -> DepthFrame:
        if self._stream is None:
            raise DeviceLost(self.name, "not opened")
        loop = asyncio.get_running_loop()
        try:
            depth = await asyncio.wait_for(loop.run_in_executor(self._exec, self._read), timeout)
        except TimeoutError:
            raise self._fail(f"no depth frame within {timeout} s", DeviceTimeout) from None
        except Exception as e:
            raise self._fail(f"depth read failed: {e}", DeviceLost) from e
        self._seq += 1
        return DepthFrame(depth, time.monotonic(), self._seq, self._intr, {"source": "openni2"})

    async def close(self) -> None:
        if self._stream is not None:
            self._stream.stop()
            self._stream = None
        if self._openni2 is not None:
            self._openni2.unload()
            self._openni2 = None
        self._exec.shutdown(wait=False)
        self._state, self._detail = HealthState.OFFLINE, "closed"

    def health(self) -> Health:
        return Health(self._state, self._detail)
