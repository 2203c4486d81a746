"""Cameras from a video file: frames at their timestamps, resized, looped; clear errors naming the source."""

import time

import numpy as np
import pytest

from jaxact.hw.camera import Camera, CameraConfig, CameraError, open_cameras, source_kind
from loop_cases import read_level, write_video


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    return write_video(tmp_path_factory.mktemp("camera") / "clip.mp4", num_frames=8, fps=20)


def test_file_camera_delivers_every_frame_at_its_time_resized(video):
    config = CameraConfig(str(video), size_hw=(24, 32), loop=False)
    with Camera(config, name="top") as camera:
        frames = [camera.wait_frame(-1, timeout_s=2.0)]
        while frames[-1].index < 7:
            frames.append(camera.wait_frame(frames[-1].index, timeout_s=2.0))
    assert [f.index for f in frames] == list(range(8))  # none skipped: the reader paces itself, we kept up
    assert all(f.image.shape == (24, 32, 3) and f.image.dtype == np.uint8 for f in frames)
    assert [read_level(f.image) for f in frames] == list(range(8))
    np.testing.assert_allclose([f.pts_s for f in frames], np.arange(8) / 20, atol=1e-6)
    arrival = np.array([f.timestamp_s for f in frames])
    np.testing.assert_allclose(arrival - arrival[0], np.arange(8) / 20, atol=0.08)  # paced as a live camera


def test_a_looped_file_runs_on_with_a_continuing_clock(video):
    with Camera(CameraConfig(str(video), realtime=False, loop=True), name="top") as camera:
        frame = camera.wait_frame(after_index=9, timeout_s=5.0)
    assert frame.image.shape == (48, 64, 3)  # size_hw=None keeps the source's size
    assert read_level(frame.image) == frame.index % 8
    assert frame.pts_s == pytest.approx(frame.index / 20, abs=1e-6)


def test_latest_never_waits_and_raises_once_the_file_ended(video):
    with Camera(CameraConfig(str(video), realtime=False, loop=False), name="wrist") as camera:
        with pytest.raises(CameraError, match=r"camera 'wrist' \(.*clip.mp4\): the stream ended after 8 frames"):
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline:
                camera.latest()


def test_a_stalled_camera_raises_with_the_frame_age(video):
    config = CameraConfig(str(video), fps=1.0, max_frame_age_s=0.1)  # one frame a second
    with Camera(config, name="top") as camera:
        assert camera.latest().index == 0
        time.sleep(0.2)
        with pytest.raises(CameraError, match=r"camera 'top' .* the newest frame is 0\.\d+ s old .* stalled"):
            camera.latest()


def test_sources_that_cannot_open_name_themselves(tmp_path):
    with pytest.raises(CameraError, match=r"camera 'top' \(.*missing.mp4\): no such video file"):
        Camera(CameraConfig(str(tmp_path / "missing.mp4")), name="top").start()
    (tmp_path / "notes.txt").write_text("not a video")
    with pytest.raises(CameraError, match=r"notes.txt\): cannot open"):
        Camera(CameraConfig(str(tmp_path / "notes.txt")), name="top").start()
    with pytest.raises(CameraError, match=r"camera 'side' \(/dev/video99\): cannot open"):
        Camera(CameraConfig("99"), name="side").start()
    with pytest.raises(CameraError, match="size_hw"):
        CameraConfig("0", size_hw=(0, 640))


def test_open_cameras_closes_the_started_ones_when_one_fails(video, tmp_path):
    with pytest.raises(CameraError, match="missing.mp4"):
        open_cameras({"top": CameraConfig(str(video)), "wrist": CameraConfig(str(tmp_path / "missing.mp4"))})
    cameras = open_cameras({"top": CameraConfig(str(video), size_hw=(12, 16))})
    try:
        assert cameras["top"].latest().image.shape == (12, 16, 3)
    finally:
        cameras["top"].close()
    with pytest.raises(CameraError, match="not started"):
        cameras["top"].latest()


def test_source_kinds():
    assert [source_kind(s) for s in ("/dev/video0", "2", "rtsp://cam/stream", "clip.mp4")] == [
        "v4l2", "v4l2", "url", "file"]
