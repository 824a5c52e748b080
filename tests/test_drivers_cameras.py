"""Cameras: RealSense through a real librealsense software_device, OpenCV through a video file."""

from __future__ import annotations

import time

import numpy as np
import pyrealsense2 as rs  # installed here and in CI: this test must run, never skip
import pytest

from vertip.core.errors import CommunicationError
from vertip.core.types import Frame
from vertip.drivers.cameras import OpenCVCamera, RealSenseCamera
from vertip.drivers.emulators.realsense import SoftwareRealSense
from vertip.drivers.hwconfig import EndoscopeConfig, RealSenseConfig
from vertip.drivers.interfaces import Camera


def wait_frame(cam, after_seq=0, timeout_s=5.0) -> Frame:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        f = cam.latest()
        if f is not None and f.seq > after_seq:
            return f
        time.sleep(0.01)
    raise AssertionError("no frame in time")


def test_realsense_software_device_gives_aligned_depth_in_mm():
    sources = []

    def factory(rs_module):
        assert rs_module is rs
        sources.append(SoftwareRealSense(rs_module, width_px=64, height_px=48, fx_px=60.0, fy_px=61.0))
        return sources[0]

    cam = RealSenseCamera(RealSenseConfig(width_px=64, height_px=48, frame_timeout_s=0.3), source_factory=factory)
    assert isinstance(cam, Camera)
    assert cam.latest() is None and not sources  # nothing opens at construction
    cam.open()
    try:
        t0 = time.monotonic()
        assert cam.latest() is None or cam.latest().seq >= 1
        assert time.monotonic() - t0 < 0.05  # latest() never waits for the grabber
        f = wait_frame(cam)
        assert f.depth_mm.dtype == np.float32 and f.depth_mm.shape == (48, 64)
        assert f.color_rgb.dtype == np.uint8 and f.color_rgb.shape == (48, 64, 3)
        assert f.depth_mm[24, 32] == pytest.approx(300.0) and f.depth_mm[2, 2] == pytest.approx(400.0)
        assert (f.intrinsics.fx, f.intrinsics.fy, f.intrinsics.cx, f.intrinsics.cy) == (60.0, 61.0, 32.0, 24.0)
        assert cam.intrinsics == f.intrinsics
        assert tuple(f.color_rgb[0, 0]) == (90, 90, 90)
        f2 = wait_frame(cam, after_seq=f.seq)
        assert f2.t_s >= f.t_s

        # a stalled camera: frames stop, latest() stays non-blocking, the error is recorded
        sources[0].pause()
        deadline = time.monotonic() + 3.0
        while cam.error is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert isinstance(cam.error, CommunicationError)
        stale = cam.latest()
        assert stale is not None and cam.stats["timeouts"] >= 1
        sources[0].resume()
        fresh = wait_frame(cam, after_seq=stale.seq)
        assert fresh.seq > stale.seq and cam.error is None
    finally:
        cam.close()
    cam.close()  # idempotent


def test_opencv_camera_from_a_video_file(tmp_path):
    import cv2

    path = tmp_path / "endo.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (80, 60))
    for _ in range(5):
        img = np.zeros((60, 80, 3), np.uint8)
        img[..., 2] = 200  # red in OpenCV's BGR order
        w.write(img)
    w.release()
    cam = OpenCVCamera(EndoscopeConfig(device=str(path), width_px=80, height_px=60, fps_hz=200, frame_timeout_s=0.2))
    assert isinstance(cam, Camera)
    cam.open()
    try:
        f = wait_frame(cam)
        assert f.depth_mm is None and f.color_rgb.shape == (60, 80, 3)
        r, g, b = (int(v) for v in f.color_rgb[30, 40])
        assert r > 150 and g < 50 and b < 50  # delivered as RGB
        assert (f.intrinsics.width, f.intrinsics.height, f.intrinsics.cx) == (80, 60, 40.0)
    finally:
        cam.close()


def test_opencv_missing_device_is_typed(tmp_path):
    cam = OpenCVCamera(EndoscopeConfig(device=str(tmp_path / "nope.avi")))
    with pytest.raises(CommunicationError):
        cam.open()
