"""An emulator of the ``openni`` 2.3 Python bindings (``openni.openni2``) over
a PS1080 depth sensor (Asus Xtion), serving depth from a callable.

Written from (read, not copied):

- the bindings' ``openni/openni2.py`` and ``openni/utils.py`` (PyPI
  ``openni`` 2.3; the same files in github severin-lemaignan/openni-python):
  the module surface used here - ``initialize`` / ``unload``,
  ``Device.open_any`` / ``open_file``, ``get_sensor_info(...).videoModes``,
  ``create_depth_stream`` (None without a depth sensor), ``VideoStream``
  ``get_video_mode`` / ``set_video_mode`` / ``start`` / ``stop`` /
  ``read_frame`` / ``get_horizontal_fov`` / ``get_vertical_fov``,
  ``VideoMode(pixelFormat, resolutionX, resolutionY, fps)``, the
  ``PIXEL_FORMAT_*`` and ``SENSOR_*`` constants, ``wait_for_any_stream``
  (timeout in s, None when it times out) and frames with the ``OniFrame``
  fields and ``get_buffer_as_uint16``. A failing C call raises
  ``OpenNIError(code, message, logfile)`` with the ``OniStatus`` code;
  ``initialize`` raises ``InitializationError`` when no library loads.
- OpenNI2 (github OpenNI/OpenNI2): ``Include/OniCEnums.h`` (status, sensor
  and pixel-format numbers), ``Include/OniCTypes.h`` (OniVideoMode,
  OniFrame); ``Source/Core/OniContext.cpp`` (``readFrame`` waits for a frame
  without a timeout; ``waitForStreams`` returns ONI_STATUS_TIME_OUT after
  its timeout; "DeviceOpen using default: no devices found");
  ``Source/Core/OniStreamFrameHolder.cpp`` (a stream holds only its newest
  frame, a read takes it; start and stop clear it);
  ``Source/Drivers/PS1080/DriverImpl/XnOniDevice.cpp`` FillSupportedVideoModes
  (each firmware resolution/fps listed in DEPTH_1_MM and DEPTH_100_UM);
  ``XnOniMapStream.cpp`` SetVideoMode (the mode is the sensor's, shared by
  its streams; the current mode again is a no-op; a resolution/fps the
  firmware lacks is refused) with ``XnOniStream.cpp`` setProperty (that
  refusal is ONI_STATUS_NOT_SUPPORTED; a set while another stream on the
  sensor is started is ONI_STATUS_OUT_OF_FLOW);
  ``Source/Drivers/PS1080/Sensor/XnSensorDepthStream.h/.cpp`` (default
  mode QVGA 320x240, 30 fps, DEPTH_1_MM; maximum depth 10000 counts in
  1 mm, 65534 in 100 um; the FOVs come from the zero-plane pixel size and
  distance, the same in every mode); ``Source/Drivers/OniFile/
  PlayerStream.cpp`` (a recording's stream refuses every property set with
  ONI_STATUS_ERROR: its mode is the recorded one).

The device is a ``DeviceProfile``: ``XTION`` (the PS1080 above: VGA 30,
QVGA 30 and 60 fps, each in both depth formats), ``XTION_100UM_ONLY``,
``XTION_NO_VGA``, or ``recording(...)`` for an ``.oni`` file;
``stall_after`` frames (None = never) models a stream whose frames stop.
Depth comes from ``depth(width, height, t) -> (H, W)`` metres along the
optical axis (0 or non-finite = no depth); it is quantised to the stream's
pixel format, values beyond the format's maximum read 0.

Use: ``ni = OpenNI2Emulator(XTION, depth=flat(1.0))``, then hand ``ni`` to
code that expects the ``openni2`` module. Fault hooks: ``stall()`` /
``resume()``. Records: ``blocked_reads`` (``read_frame`` calls waiting now),
``reads`` (frames handed out), ``mode_requests`` (every ``set_video_mode``
argument, as (pixelFormat, x, y, fps)).
"""

from __future__ import annotations

import ctypes
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

# OniCEnums.h
STATUS_OK = 0
STATUS_ERROR = 1
STATUS_NOT_IMPLEMENTED = 2
STATUS_NOT_SUPPORTED = 3
STATUS_BAD_PARAMETER = 4
STATUS_OUT_OF_FLOW = 5
STATUS_NO_DEVICE = 6
STATUS_TIME_OUT = 102

SENSOR_IR = 1
SENSOR_COLOR = 2
SENSOR_DEPTH = 3

PIXEL_FORMAT_DEPTH_1_MM = 100
PIXEL_FORMAT_DEPTH_100_UM = 101
PIXEL_FORMAT_SHIFT_9_2 = 102
PIXEL_FORMAT_SHIFT_9_3 = 103
PIXEL_FORMAT_RGB888 = 200
PIXEL_FORMAT_YUV422 = 201
PIXEL_FORMAT_GRAY8 = 202
PIXEL_FORMAT_GRAY16 = 203
PIXEL_FORMAT_JPEG = 204
PIXEL_FORMAT_YUYV = 205

# metres per count, and the largest count, of the depth formats (XnSensorDepthStream)
DEPTH_UNITS = {PIXEL_FORMAT_DEPTH_1_MM: (1e-3, 10000), PIXEL_FORMAT_DEPTH_100_UM: (1e-4, 65534)}

Mode = tuple[int, int, int, int]
"""(pixelFormat, resolutionX, resolutionY, fps)"""

DepthSource = Callable[[int, int, float], np.ndarray]


class OpenNIError(Exception):
    """A failed OpenNI2 call: ``code`` is the OniStatus (as the bindings')."""

    def __init__(self, code: int, message: str, logfile: str | None = None) -> None:
        self.code, self.logfile = code, logfile
        super().__init__(code, message, logfile)


class InitializationError(Exception):
    """No OpenNI2 library could be loaded (as the bindings')."""


class VideoMode(ctypes.Structure):
    """OniVideoMode (OniCTypes.h); keyword construction as in the bindings."""

    _fields_ = [("pixelFormat", ctypes.c_int), ("resolutionX", ctypes.c_int),
                ("resolutionY", ctypes.c_int), ("fps", ctypes.c_int)]

    def __repr__(self) -> str:
        return (f"VideoMode(pixelFormat={self.pixelFormat}, resolutionX={self.resolutionX}, "
                f"resolutionY={self.resolutionY}, fps={self.fps})")


def _key(mode) -> Mode:
    return (int(mode.pixelFormat), int(mode.resolutionX), int(mode.resolutionY), int(mode.fps))


def _mode(key: Mode) -> VideoMode:
    return VideoMode(pixelFormat=key[0], resolutionX=key[1], resolutionY=key[2], fps=key[3])


def _fov(pixel_size_mm: float, pixels: int, distance_mm: float) -> float:
    return 2.0 * float(np.arctan(pixel_size_mm * pixels / 2.0 / distance_mm))


@dataclass(frozen=True)
class DeviceProfile:
    """One OpenNI2 depth device as the bindings see it.

    modes: the depth sensor's video modes, in listing order; default: the
    depth stream's mode after ``create_depth_stream``; hfov/vfov: rad;
    playback: an ``.oni`` recording (``open_file`` only; modes cannot be
    set); stall_after: frames delivered before the stream stalls.
    """

    name: str
    modes: tuple[Mode, ...]
    default: Mode
    hfov: float
    vfov: float
    uri: str = "1d27/0600@1/2"
    playback: bool = False
    stall_after: int | None = None
    has_depth: bool = True

    def __post_init__(self) -> None:
        if self.default not in self.modes:
            raise ValueError(f"{self.name}: default mode {self.default} is not in its modes")


_BOTH = (PIXEL_FORMAT_DEPTH_1_MM, PIXEL_FORMAT_DEPTH_100_UM)
# a PS1080's fixed parameters: zero-plane pixel size 0.1042 mm at 120 mm; the
# horizontal FOV spans SXGA's 1280 columns, the vertical twice VGA's 480 rows
_HFOV = _fov(0.1042, 1280, 120.0)     # 1.014 rad, 58.1 degrees
_VFOV = _fov(0.1042, 2 * 480, 120.0)  # 0.790 rad, 45.3 degrees


def _listing(resolutions: tuple[tuple[int, int, int], ...],
             formats: tuple[int, ...]) -> tuple[Mode, ...]:
    return tuple((f, x, y, fps) for (x, y, fps) in resolutions for f in formats)


_PS1080_RES = ((320, 240, 30), (320, 240, 60), (640, 480, 30))
XTION = DeviceProfile("PS1080 (Asus Xtion)", _listing(_PS1080_RES, _BOTH),
                      (PIXEL_FORMAT_DEPTH_1_MM, 320, 240, 30), _HFOV, _VFOV)
XTION_100UM_ONLY = DeviceProfile("PS1080, 100 um only",
                                 _listing(_PS1080_RES, (PIXEL_FORMAT_DEPTH_100_UM,)),
                                 (PIXEL_FORMAT_DEPTH_100_UM, 320, 240, 30), _HFOV, _VFOV)
XTION_NO_VGA = DeviceProfile("PS1080 without VGA", _listing(_PS1080_RES[:2], _BOTH),
                             (PIXEL_FORMAT_DEPTH_1_MM, 320, 240, 30), _HFOV, _VFOV)


def recording(mode: Mode, hfov: float = _HFOV, vfov: float = _VFOV) -> DeviceProfile:
    """An ``.oni`` recording made in ``mode``: it lists and plays that mode only."""
    return DeviceProfile("recording", (mode,), mode, hfov, vfov, uri="", playback=True)


def stalling(profile: DeviceProfile, after: int) -> DeviceProfile:
    """``profile`` whose depth stream delivers ``after`` frames, then none."""
    return replace(profile, stall_after=after)


def flat(distance: float) -> DepthSource:
    """A flat surface ``distance`` m away, square to the optical axis."""
    def depth(width: int, height: int, t: float) -> np.ndarray:
        return np.full((height, width), distance, np.float32)
    return depth


@dataclass
class SensorInfo:
    sensorType: int
    videoModes: list[VideoMode] = field(default_factory=list)


@dataclass
class DeviceInfo:
    uri: bytes
    vendor: bytes = b"PrimeSense"
    name: bytes = b"PS1080"
    usbVendorId: int = 0x1D27
    usbProductId: int = 0x0600


class VideoFrame:
    """An OniFrame: ``timestamp`` in device microseconds, ``frameIndex`` from 1."""

    def __init__(self, counts: np.ndarray, mode: Mode, timestamp: int, index: int) -> None:
        self._data = bytearray(np.ascontiguousarray(counts, np.uint16).tobytes())
        self.height, self.width = counts.shape
        self.videoMode = _mode(mode)
        self.timestamp, self.frameIndex = timestamp, index
        self.sensorType = SENSOR_DEPTH
        self.dataSize = len(self._data)
        self.stride = self.width * 2
        self.croppingEnabled, self.cropOriginX, self.cropOriginY = False, 0, 0

    def get_buffer_as(self, ctype):
        return (ctype * (self.dataSize // ctypes.sizeof(ctype))).from_buffer(self._data)

    def get_buffer_as_uint8(self):
        return self.get_buffer_as(ctypes.c_uint8)

    def get_buffer_as_uint16(self):
        return self.get_buffer_as(ctypes.c_uint16)

    def close(self) -> None:
        pass


class VideoStream:
    """A depth stream; frames are produced by a thread at the mode's fps."""

    def __init__(self, device: Device) -> None:
        self.device, self.ni = device, device.ni
        self.sensor_type = SENSOR_DEPTH
        self._pending: VideoFrame | None = None
        self._started = False
        self._producer: threading.Thread | None = None
        self._halt = threading.Event()
        self._index = 0

    # -- properties ------------------------------------------------------
    def get_sensor_info(self) -> SensorInfo:
        return self.device.get_sensor_info(SENSOR_DEPTH)

    def get_video_mode(self) -> VideoMode:
        """The depth sensor's mode (one sensor: every stream on it shares it)."""
        with self.ni._cv:
            return _mode(self.ni._mode)

    def set_video_mode(self, video_mode) -> None:
        want = _key(video_mode)
        prof, ni = self.device.profile, self.ni
        with ni._cv:
            ni.mode_requests.append(want)
            if prof.playback:          # PlayerStream::setProperty
                raise OpenNIError(STATUS_ERROR, "", None)
            others = [s for s in ni._streams if s._started and s is not self]
            if others:                 # XnOniStream::setProperty: open by another stream
                raise OpenNIError(STATUS_OUT_OF_FLOW, "", None)
            if want == ni._mode:       # XnOniMapStream::SetVideoMode: nothing to do
                return
            if want[1:] not in {m[1:] for m in prof.modes}:
                raise OpenNIError(STATUS_NOT_SUPPORTED,
                                  f"Mode {want[1]}x{want[2]}@{want[3]} is not supported!", None)
            if want[0] not in {m[0] for m in prof.modes}:
                raise OpenNIError(STATUS_NOT_SUPPORTED,
                                  f"Unsupported depth output format: {want[0]}", None)
            ni._mode = want
            self._pending = None

    video_mode = property(get_video_mode, set_video_mode)

    def get_horizontal_fov(self) -> float:
        return float(self.device.profile.hfov)

    def get_vertical_fov(self) -> float:
        return float(self.device.profile.vfov)

    # -- streaming -------------------------------------------------------
    def start(self) -> None:
        with self.ni._cv:
            if self._started:
                return
            self._started, self._pending = True, None
            self._halt.clear()
            self._producer = threading.Thread(target=self._produce, name="openni2-emu-depth",
                                              daemon=True)
            self._producer.start()

    def stop(self) -> None:
        with self.ni._cv:
            if not self._started:
                return
            self._started, self._pending = False, None
            self._halt.set()
            producer = self._producer
        if producer is not None and producer is not threading.current_thread():
            producer.join(2.0)

    def close(self) -> None:
        self.stop()

    def _produce(self) -> None:
        t0 = time.monotonic()
        next_t = t0
        while True:
            with self.ni._cv:
                fps = self.ni._mode[3]
            next_t += 1.0 / fps
            if self._halt.wait(max(0.0, next_t - time.monotonic())):
                return
            limit = self.device.profile.stall_after
            if self.ni.stalled or (limit is not None and self._index >= limit):
                continue
            now = time.monotonic()
            with self.ni._cv:
                mode = self.ni._mode
            unit, top = DEPTH_UNITS.get(mode[0], (1e-3, 10000))
            depth = np.asarray(self.ni.depth(mode[1], mode[2], now), np.float64)
            if depth.shape != (mode[2], mode[1]):
                raise ValueError(f"depth source gave {depth.shape}, mode is "
                                 f"{mode[1]}x{mode[2]}")
            ok = np.isfinite(depth) & (depth > 0)
            counts = np.where(ok, np.rint(np.where(ok, depth, 0.0) / unit), 0)
            counts[counts > top] = 0
            with self.ni._cv:
                if not self._started or mode != self.ni._mode:
                    continue
                self._index += 1
                self._pending = VideoFrame(counts.astype(np.uint16), mode,
                                           int((now - t0) * 1e6), self._index)
                self.ni._cv.notify_all()

    def read_frame(self) -> VideoFrame:
        """The next frame: waits, without a timeout, until one is there."""
        with self.ni._cv:
            self.ni.blocked_reads += 1
            try:
                while self._pending is None:
                    self.ni._cv.wait()
            finally:
                self.ni.blocked_reads -= 1
            frame, self._pending = self._pending, None
            self.ni.reads += 1
            return frame


class Device:
    """An opened device (``OpenNI2Emulator.Device.open_any()`` / ``open_file``)."""

    def __init__(self, ni: OpenNI2Emulator, uri: bytes) -> None:
        self.ni, self.profile, self.uri = ni, ni.profile, uri
        self._streams: list[VideoStream] = []

    def get_device_info(self) -> DeviceInfo:
        return DeviceInfo(self.uri)

    device_info = property(get_device_info)

    def get_sensor_info(self, sensor_type: int) -> SensorInfo | None:
        if int(sensor_type) != SENSOR_DEPTH or not self.profile.has_depth:
            return None
        return SensorInfo(SENSOR_DEPTH, [_mode(m) for m in self.profile.modes])

    def has_sensor(self, sensor_type: int) -> bool:
        return self.get_sensor_info(sensor_type) is not None

    def create_depth_stream(self) -> VideoStream | None:
        if not self.has_sensor(SENSOR_DEPTH):
            return None
        s = VideoStream(self)
        self._streams.append(s)
        self.ni._streams.append(s)
        return s

    def is_file(self) -> bool:
        return self.profile.playback

    def close(self) -> None:
        for s in self._streams:
            s.close()
            if s in self.ni._streams:
                self.ni._streams.remove(s)
        self._streams.clear()
        if self in self.ni._devices:
            self.ni._devices.remove(self)


class _DeviceOpener:
    def __init__(self, ni: OpenNI2Emulator) -> None:
        self.ni = ni

    def _open(self, uri: bytes | None) -> Device:
        ni = self.ni
        if not ni.initialized:
            raise OpenNIError(STATUS_ERROR, "OpenNI2 is not initialized", None)
        prof = ni.profile
        if not ni._devices:          # the sensor opens with its defaults
            ni._mode = prof.default
        if uri is None:
            if not ni.present or prof.playback:
                raise OpenNIError(STATUS_ERROR, "DeviceOpen using default: no devices found",
                                  None)
            dev = Device(ni, prof.uri.encode())
        else:
            if not prof.playback:
                text = uri.decode() if isinstance(uri, bytes) else str(uri)
                raise OpenNIError(STATUS_NO_DEVICE, f"DeviceOpen: Couldn't open device '{text}'",
                                  None)
            dev = Device(ni, uri if isinstance(uri, bytes) else str(uri).encode())
        ni._devices.append(dev)
        return dev

    def open_any(self) -> Device:
        return self._open(None)

    def open_file(self, filename: bytes | str) -> Device:
        return self._open(filename)


class OpenNI2Emulator:
    """Stands in for the ``openni.openni2`` module over one ``profile``.

    present: a device is plugged in; library_ok: ``initialize`` finds a
    loadable libOpenNI2; depth: the depth source.
    """

    SENSOR_IR, SENSOR_COLOR, SENSOR_DEPTH = SENSOR_IR, SENSOR_COLOR, SENSOR_DEPTH
    PIXEL_FORMAT_DEPTH_1_MM = PIXEL_FORMAT_DEPTH_1_MM
    PIXEL_FORMAT_DEPTH_100_UM = PIXEL_FORMAT_DEPTH_100_UM
    PIXEL_FORMAT_SHIFT_9_2 = PIXEL_FORMAT_SHIFT_9_2
    PIXEL_FORMAT_SHIFT_9_3 = PIXEL_FORMAT_SHIFT_9_3
    PIXEL_FORMAT_RGB888 = PIXEL_FORMAT_RGB888
    PIXEL_FORMAT_YUV422 = PIXEL_FORMAT_YUV422
    PIXEL_FORMAT_GRAY8 = PIXEL_FORMAT_GRAY8
    PIXEL_FORMAT_GRAY16 = PIXEL_FORMAT_GRAY16
    PIXEL_FORMAT_JPEG = PIXEL_FORMAT_JPEG
    PIXEL_FORMAT_YUYV = PIXEL_FORMAT_YUYV
    VideoMode = VideoMode
    OpenNIError = OpenNIError
    InitializationError = InitializationError

    def __init__(self, profile: DeviceProfile = XTION, depth: DepthSource | None = None,
                 present: bool = True, library_ok: bool = True) -> None:
        self.profile, self.present, self.library_ok = profile, present, library_ok
        self.depth: DepthSource = depth or flat(1.0)
        self.initialized = False
        self.stalled = False
        self.blocked_reads = 0
        self.reads = 0
        self.mode_requests: list[Mode] = []
        self.Device = _DeviceOpener(self)
        self._devices: list[Device] = []
        self._streams: list[VideoStream] = []
        self._mode: Mode = profile.default      # the depth sensor's current mode
        self._cv = threading.Condition()

    def initialize(self, dll_directories=(".",)) -> None:
        if self.initialized:
            return
        if not self.library_ok:
            dirs = [dll_directories] if isinstance(dll_directories, str) else dll_directories
            raise InitializationError("OpenNI2 could not be loaded:\n    " + "\n    ".join(
                f"{d}/libOpenNI2.so: file does not exist" for d in dirs))
        self.initialized = True

    def is_initialized(self) -> bool:
        return self.initialized

    def unload(self) -> None:
        if not self.initialized:
            return
        for d in list(self._devices):
            d.close()
        self._devices.clear()
        self.initialized = False

    def wait_for_any_stream(self, streams, timeout: float | None = None):
        """The stream (of ``streams``) with the oldest pending frame, or None
        after ``timeout`` s (None = wait forever)."""
        ms = None if timeout is None else int(timeout * 1000)   # the bindings' unit
        deadline = None if ms is None else time.monotonic() + ms / 1000.0
        with self._cv:
            while True:
                ready = [s for s in streams if s is not None and s._pending is not None]
                if ready:
                    return min(ready, key=lambda s: s._pending.timestamp)
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._cv.wait(left)

    # -- fault hooks -------------------------------------------------------
    def stall(self) -> None:
        """Frames stop coming (a stream whose USB transfers stall)."""
        self.stalled = True

    def resume(self) -> None:
        self.stalled = False
