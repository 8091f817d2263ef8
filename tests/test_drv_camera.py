"""Depth frame recording and replay; the OpenNI2 backend without its library."""

from __future__ import annotations

import asyncio
import itertools
import json
import sys

import numpy as np
import pytest
from realtime import aio

from drivers.camera.base import Camera, DepthFrame, Intrinsics
from drivers.camera.openni2 import OpenNI2Camera
from drivers.camera.replay import Recorder, ReplayCamera
from drivers.errors import DeviceError, DeviceLost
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
