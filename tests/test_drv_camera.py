"""Depth frame recording and replay; the OpenNI2 backend against the emulated
bindings in each device setting, and without its library."""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import sys
import threading
import time
import types
from dataclasses import replace

import numpy as np
import pytest
from realtime import aio

from drivers.camera.base import Camera, DepthFrame, Intrinsics
from drivers.camera.openni2 import OpenNI2Camera
from drivers.camera.replay import Recorder, ReplayCamera
from drivers.emulators import openni2 as oni
from drivers.errors import DeviceError, DeviceLost, DeviceRefused, DeviceTimeout
from drivers.health import Health, HealthState

pytestmark = pytest.mark.timeout(30)
INTR = Intrinsics(64, 48, 57.0, 57.5, 31.5, 23.5)


class PatternCamera(Camera):
    """Deterministic frames: seeded noise with invalid pixels, irregular times."""

    name = "pattern"

    def __init__(self) -> None:
        self.rng = np.random.default_rng(7)
        self.k = 0

    async def open(self) -> None:
        pass

    async def capture(self, timeout: float = 2.0) -> DepthFrame:
        d = self.rng.uniform(0.8, 2.5, (48, 64)).astype(np.float32)
        d[self.rng.uniform(size=d.shape) < 0.05] = 0.0
        self.k += 1
        return DepthFrame(d, t=100.0 + 0.033 * self.k + 0.001 * (self.k % 3), seq=10 + self.k,
                          intrinsics=INTR)

    def health(self) -> Health:
        return Health(HealthState.OK)


async def recorded(tmp_path, n=6):
    cam = PatternCamera()
    rec = Recorder(tmp_path / "rec", camera_name=cam.name)
    frames = []
    for _ in range(n):
        f = await cam.capture()
        rec.add(f)
        frames.append(f)
    return tmp_path / "rec", frames


@aio
async def test_replay_is_bit_exact_and_keeps_timestamps(tmp_path):
    path, frames = await recorded(tmp_path)
    cam = ReplayCamera(path, rate=0)
    await cam.open()
    for want in frames:
        got = await cam.capture()
        assert got.depth.dtype == np.float32
        assert np.array_equal(got.depth.view(np.uint32), want.depth.view(np.uint32))
        assert got.t == want.t and got.seq == want.seq and got.intrinsics == INTR
    with pytest.raises(DeviceLost, match=r"^camera: end of recording"):
        await cam.capture()
    assert not list(path.glob(".*.tmp"))          # no half-written files left


@aio
async def test_loop_keeps_time_and_seq_monotonic(tmp_path):
    path, frames = await recorded(tmp_path, n=3)
    cam = ReplayCamera(path, rate=0, loop=True)
    await cam.open()
    got = [await cam.capture() for _ in range(7)]
    assert np.array_equal(got[3].depth, frames[0].depth)
    assert all(b.t > a.t for a, b in itertools.pairwise(got))
    assert [g.seq for g in got] == [11, 12, 13, 14, 15, 16, 17]


@aio
async def test_recorded_pace_is_followed(tmp_path):
    path, frames = await recorded(tmp_path, n=4)
    cam = ReplayCamera(path)                      # recorded pace: ~33 ms apart
    await cam.open()
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    for _ in range(4):
        await cam.capture()
    assert loop.time() - t0 >= frames[-1].t - frames[0].t - 0.005


@aio
async def test_recording_written_by_record_and_meta_versioned(tmp_path):
    rec = Recorder(tmp_path / "r2")
    await rec.record(PatternCamera(), 2)
    meta = json.loads((tmp_path / "r2" / "meta.json").read_text())
    assert meta["format"] == "zenpick-depth" and meta["version"] == 1
    assert [f["seq"] for f in meta["frames"]] == [11, 12]
    with pytest.raises(FileExistsError):
        Recorder(tmp_path / "r2")
    with pytest.raises(ValueError, match=r"\(H, W\) float32"):
        rec.add(DepthFrame(np.zeros((4, 4), np.uint16), 0.0))


@aio
async def test_replay_of_missing_or_foreign_directory(tmp_path):
    with pytest.raises(DeviceError, match=r"^camera: no recording: .*meta.json missing"):
        await ReplayCamera(tmp_path / "nothing").open()
    (tmp_path / "meta.json").write_text(json.dumps({"format": "other", "version": 3}))
    with pytest.raises(DeviceError, match="expected format zenpick-depth v1"):
        await ReplayCamera(tmp_path).open()


@aio
async def test_openni2_without_package_says_what_is_missing(monkeypatch):
    monkeypatch.setitem(sys.modules, "openni", None)   # import fails as if not installed
    cam = OpenNI2Camera()
    with pytest.raises(DeviceError, match=r"^camera: .*'openni' package is missing"):
        await cam.open()
    assert cam.health().state is HealthState.FAULT


@aio
async def test_openni2_without_native_library(tmp_path):
    pytest.importorskip("openni")
    cam = OpenNI2Camera(library_path=str(tmp_path))
    with pytest.raises(DeviceError, match=r"libOpenNI2.so not loadable"):
        await cam.open()


# -- the OpenNI2 emulator itself (the device model the driver is tested on) ---------

def test_emulated_ps1080_modes_and_default():
    ni = oni.OpenNI2Emulator(oni.XTION)
    ni.initialize()
    dev = ni.Device.open_any()
    listed = [oni._key(m) for m in dev.get_sensor_info(ni.SENSOR_DEPTH).videoModes]
    mm, um = ni.PIXEL_FORMAT_DEPTH_1_MM, ni.PIXEL_FORMAT_DEPTH_100_UM
    assert set(listed) == {(f, x, y, r) for f in (mm, um)
                           for (x, y, r) in ((320, 240, 30), (320, 240, 60), (640, 480, 30))}
    s = dev.create_depth_stream()
    assert oni._key(s.get_video_mode()) == (mm, 320, 240, 30)      # QVGA by default
    for bad in ((mm, 640, 480, 60), (ni.PIXEL_FORMAT_RGB888, 640, 480, 30)):
        with pytest.raises(ni.OpenNIError) as err:
            s.set_video_mode(oni._mode(bad))
        assert err.value.code == oni.STATUS_NOT_SUPPORTED
    assert oni._key(s.get_video_mode()) == (mm, 320, 240, 30)      # unchanged
    s.set_video_mode(ni.VideoMode(pixelFormat=um, resolutionX=640, resolutionY=480, fps=30))
    assert oni._key(s.get_video_mode()) == (um, 640, 480, 30)
    assert 58.0 < math.degrees(s.get_horizontal_fov()) < 58.3
    assert 45.1 < math.degrees(s.get_vertical_fov()) < 45.4
    assert dev.get_sensor_info(ni.SENSOR_COLOR) is None
    ni.unload()


def test_emulated_stream_paces_frames_and_read_blocks_until_one_comes():
    ni = oni.OpenNI2Emulator(oni.XTION, depth=oni.flat(1.5))
    ni.initialize()
    s = ni.Device.open_any().create_depth_stream()
    s.start()
    t0 = time.monotonic()
    frames = [s.read_frame() for _ in range(7)]
    wall = time.monotonic() - t0
    assert 5 / 30 < wall < 1.0                       # frames come at the mode's pace
    stamps = [f.timestamp for f in frames]
    gaps = [b - a for a, b in itertools.pairwise(stamps)]
    assert min(gaps) > 25_000                        # device microseconds: never faster
    assert 30_000 < sorted(gaps)[len(gaps) // 2] < 40_000   # than 30 fps, 33 ms typical
    assert [f.frameIndex for f in frames] == sorted(f.frameIndex for f in frames)
    f = frames[-1]
    assert (f.width, f.height) == (320, 240)
    counts = np.frombuffer(f.get_buffer_as_uint16(), np.uint16)
    assert counts.size == 320 * 240 and set(counts.tolist()) == {1500}   # mm
    ni.stall()
    time.sleep(0.05)
    if ni.wait_for_any_stream([s], 0) is s:           # made before the stall: take it
        s.read_frame()
    assert ni.wait_for_any_stream([s], 0.1) is None   # ONI_STATUS_TIME_OUT -> None
    got = []
    reader = threading.Thread(target=lambda: got.append(s.read_frame()), daemon=True)
    reader.start()
    time.sleep(0.15)
    assert ni.blocked_reads == 1 and not got          # read_frame has no timeout
    ni.resume()
    reader.join(1.0)
    assert got and ni.blocked_reads == 0
    ni.unload()


def test_emulated_recording_keeps_its_mode_and_is_no_device():
    ni = oni.OpenNI2Emulator(oni.recording((oni.PIXEL_FORMAT_DEPTH_1_MM, 320, 240, 30)))
    ni.initialize()
    with pytest.raises(ni.OpenNIError, match="no devices found"):
        ni.Device.open_any()
    s = ni.Device.open_file(b"cell.oni").create_depth_stream()
    with pytest.raises(ni.OpenNIError) as err:
        s.set_video_mode(oni._mode((oni.PIXEL_FORMAT_DEPTH_1_MM, 640, 480, 30)))
    assert err.value.code == oni.STATUS_ERROR
    assert oni._key(s.get_video_mode())[1:] == (320, 240, 30)
    ni.unload()


# -- the OpenNI2 driver against it --------------------------------------------------

def camera(profile=oni.XTION, depth=None, **kw):
    ni = oni.OpenNI2Emulator(profile, depth=depth or oni.flat(1.0))
    return ni, OpenNI2Camera(bindings=ni, **kw)


@aio
async def test_openni2_sets_vga_in_mm_and_takes_intrinsics_from_the_frame():
    ni, cam = camera()
    await cam.open()
    assert ni.mode_requests[-1] == (oni.PIXEL_FORMAT_DEPTH_1_MM, 640, 480, 30)
    assert cam.mode == (640, 480, 30, "DEPTH_1_MM") and cam.health().ok
    f = await cam.capture(timeout=1.0)
    assert f.depth.shape == (480, 640) and f.depth.dtype == np.float32
    assert np.all(f.depth == np.float32(1.0))
    hfov, vfov = oni.XTION.hfov, oni.XTION.vfov
    assert f.intrinsics == Intrinsics(640, 480, 320 / math.tan(hfov / 2),
                                      240 / math.tan(vfov / 2), 320.0, 240.0)
    assert f.meta["pixel_format"] == "DEPTH_1_MM" and f.meta["frame_index"] >= 1
    g = await cam.capture(timeout=1.0)
    assert g.seq == f.seq + 1 and g.t > f.t
    assert g.meta["device_timestamp_us"] > f.meta["device_timestamp_us"]
    await cam.close()
    assert not ni.initialized                    # unloaded


@pytest.mark.parametrize("profile", [oni.XTION, oni.XTION_100UM_ONLY], ids=["mm", "100um"])
@aio
async def test_openni2_a_1m_surface_reads_1m_in_both_formats(profile):
    ni, cam = camera(profile, depth=oni.flat(1.0))
    await cam.open()
    f = await cam.capture(timeout=1.0)
    assert float(np.abs(f.depth - 1.0).max()) <= 1e-6              # not 10 m
    want = "DEPTH_1_MM" if profile is oni.XTION else "DEPTH_100_UM"
    assert f.meta["pixel_format"] == want and cam.mode[3] == want
    ni.depth = oni.flat(1.2346)                  # and the format's own resolution
    for _ in range(3):
        f = await cam.capture(timeout=1.0)
    step = 1e-3 if profile is oni.XTION else 1e-4
    assert abs(float(f.depth[0, 0]) - 1.2346) <= step / 2 + 1e-6
    await cam.close()


@aio
async def test_openni2_refuses_a_device_without_vga_and_runs_qvga_when_asked():
    ni, cam = camera(oni.XTION_NO_VGA)
    with pytest.raises(DeviceRefused, match=r"^camera: depth mode 640x480@30 DEPTH_1_MM or "
                                            r"DEPTH_100_UM not offered by the device; it "
                                            r"offers: 320x240@30 DEPTH_1_MM, "):
        await cam.open()
    assert cam.health().state is HealthState.FAULT and not ni.initialized
    ni, cam = camera(replace(oni.XTION_NO_VGA, hfov=1.2, vfov=0.9), width=320, height=240)
    await cam.open()
    f = await cam.capture(timeout=1.0)
    assert f.depth.shape == (240, 320)
    assert f.intrinsics.fx == pytest.approx(160 / math.tan(0.6))     # the stream's FOVs
    assert f.intrinsics.fy == pytest.approx(120 / math.tan(0.45))
    await cam.close()


@aio
async def test_openni2_checks_the_mode_it_got():
    mm, um = oni.PIXEL_FORMAT_DEPTH_1_MM, oni.PIXEL_FORMAT_DEPTH_100_UM
    # the sensor's depth stream is already started by another user: the set is
    # refused (OUT_OF_FLOW) and the stream stays in QVGA
    ni, cam = camera()
    ni.initialize()
    other = ni.Device.open_any().create_depth_stream()
    other.start()
    with pytest.raises(DeviceRefused, match=r"^camera: depth mode is 320x240@30 DEPTH_1_MM, "
                                            r"wanted 640x480@30 DEPTH_1_MM or DEPTH_100_UM "
                                            r"\(set_video_mode: OpenNIError\(5"):
        await cam.open()
    other.stop()
    # a recording refuses every set (ONI_STATUS_ERROR) but plays what it lists
    ni, cam = camera(oni.recording((mm, 320, 240, 30)), uri="cell.oni")
    with pytest.raises(DeviceRefused, match=r"^camera: depth mode 640x480@30 .* not offered "
                                            r"by the device; it offers: 320x240@30 DEPTH_1_MM$"):
        await cam.open()
    ni, cam = camera(oni.recording((um, 640, 480, 30)), uri="cell.oni")
    await cam.open()
    f = await cam.capture(timeout=1.0)
    assert cam.mode == (640, 480, 30, "DEPTH_100_UM")
    assert float(np.abs(f.depth - 1.0).max()) <= 1e-6
    await cam.close()


async def timeouts_after_stall(cam, timeout: float) -> int:
    """Capture until the first DeviceTimeout (a frame made before the stall
    may still be pending: a stream holds its newest frame); frames got."""
    for got in range(5):
        try:
            await cam.capture(timeout=timeout)
        except DeviceTimeout:
            return got
    raise AssertionError("no DeviceTimeout from a stalled stream")


@aio
async def test_openni2_stalled_stream_times_out_then_recovers_without_a_queued_read():
    ni, cam = camera()
    await cam.open()
    await cam.capture(timeout=1.0)
    ni.stall()
    assert await timeouts_after_stall(cam, 0.2) <= 1
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    with pytest.raises(DeviceTimeout, match=r"^camera: no depth frame within 0.2 s "
                                            r"\(2 in a row\)"):
        await cam.capture(timeout=0.2)
    assert 0.19 <= loop.time() - t0 < 0.2 + 0.5
    assert cam.health().state is HealthState.DEGRADED
    assert "no depth frame" in cam.health().detail
    assert ni.blocked_reads == 0                  # nothing left waiting in read_frame
    reads = ni.reads
    ni.resume()
    t0 = loop.time()
    f = await cam.capture(timeout=1.0)            # the next frame, not a queued one
    assert loop.time() - t0 < 0.5 and ni.reads == reads + 1
    assert f.depth.shape == (480, 640) and cam.health().ok
    await cam.close()


@aio
async def test_openni2_stream_that_stalls_by_itself():
    ni, cam = camera(oni.stalling(oni.XTION, after=3))
    await cam.open()
    got = await timeouts_after_stall(cam, 0.3)
    assert 1 <= got <= 3                          # the newest of 3 frames at least
    assert ni.blocked_reads == 0 and cam.health().state is HealthState.DEGRADED
    await cam.close()


@aio
async def test_openni2_missing_device_library_or_bindings(monkeypatch):
    ni = oni.OpenNI2Emulator(present=False)
    cam = OpenNI2Camera(bindings=ni)
    with pytest.raises(DeviceLost, match=r"^camera: no OpenNI2 depth device \(any\): .*no "
                                         r"devices found"):
        await cam.open()
    assert cam.health().state is HealthState.FAULT
    cam = OpenNI2Camera(bindings=oni.OpenNI2Emulator(library_ok=False), library_path="/opt/x")
    with pytest.raises(DeviceError, match=r"^camera: libOpenNI2.so not loadable from /opt/x"):
        await cam.open()
    with pytest.raises(DeviceError, match=r"bindings 'no_such_bindings' not importable"):
        await OpenNI2Camera(bindings="no_such_bindings").open()
    module = types.ModuleType("cell_openni")
    module.xtion = oni.OpenNI2Emulator()
    monkeypatch.setitem(sys.modules, "cell_openni", module)
    cam = OpenNI2Camera(bindings="cell_openni:xtion")      # as a config names it
    await cam.open()
    assert (await cam.capture(timeout=1.0)).depth.shape == (480, 640)
    await cam.close()


class _HungBindings(oni.OpenNI2Emulator):
    """Bindings whose wait ignores its timeout until ``unhang`` is set."""

    def __init__(self) -> None:
        super().__init__()
        self.hung, self.unhang = False, threading.Event()

    def wait_for_any_stream(self, streams, timeout=None):
        if self.hung:
            self.unhang.wait(5.0)
        return super().wait_for_any_stream(streams, timeout)


@aio
async def test_openni2_hung_bindings_never_queue_the_next_capture():
    ni = _HungBindings()
    cam = OpenNI2Camera(bindings=ni)
    await cam.open()
    ni.hung = True
    with pytest.raises(DeviceTimeout, match=r"^camera: depth read blocked past 1.1 s"):
        await cam.capture(timeout=0.1)
    assert cam.health().state is HealthState.FAULT
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    with pytest.raises(DeviceTimeout, match=r"previous depth read is still blocked"):
        await cam.capture(timeout=0.1)
    assert loop.time() - t0 < 0.05                # refused at once, not queued
    ni.hung = False
    ni.unhang.set()
    for _ in range(50):                           # the blocked read ends by itself
        try:
            f = await cam.capture(timeout=0.5)
            break
        except DeviceTimeout:
            await asyncio.sleep(0.02)
    assert f.depth.shape == (480, 640) and cam.health().ok
    await cam.close()
