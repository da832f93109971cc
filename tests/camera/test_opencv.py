"""The OpenCV capture thread against a video file written with cv2.VideoWriter."""

import time

import numpy as np
import pytest
from support.video import write_video

from reconvla_ur5.camera.opencv import OpenCVCamera
from reconvla_ur5.camera.twin import RenderedCamera


def wait_for(predicate, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.005)


def test_latest_frame_is_rgb_resized_stamped_and_goes_stale_at_the_end(tmp_path):
    path = tmp_path / "cam.avi"
    write_video(path)
    cam = OpenCVCamera("scene", str(path), width=32, height=24, fps=100.0)
    cam.start()
    try:
        wait_for(lambda: cam.latest() is not None)
        first = cam.latest()
        assert first.image.shape == (24, 32, 3) and first.image.dtype == np.uint8
        wait_for(lambda: cam.error is not None)
        last = cam.latest()
        assert last.seq == 9 and last.stamp_s >= first.stamp_s and last.seq >= first.seq
        # red channel carries the frame index; blue and green stay dark (RGB order, not BGR)
        assert abs(int(last.image[..., 0].mean()) - 190) < 8
        assert last.image[..., 2].mean() < 8
        age0 = cam.now_s() - last.stamp_s
        time.sleep(0.05)
        assert cam.now_s() - cam.latest().stamp_s >= age0 + 0.04
    finally:
        cam.stop()


def test_file_source_is_paced_at_fps(tmp_path):
    path = tmp_path / "cam.avi"
    write_video(path, n_frames=6)
    cam = OpenCVCamera("wrist", str(path), width=64, height=48, fps=20.0)
    t_start = time.monotonic()
    cam.start()
    try:
        wait_for(lambda: cam.error is not None)
    finally:
        cam.stop()
    # six frames at 20 fps: the last is stamped at least five periods after the start
    last = cam.latest()
    assert last.seq == 5 and last.stamp_s - t_start >= 5 * 0.05 - 0.005


def test_missing_source_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.avi"):
        OpenCVCamera("scene", str(tmp_path / "nope.avi"), 32, 24, 10).start()
    with pytest.raises(ValueError, match="positive"):
        OpenCVCamera("scene", 0, 0, 24, 10)


def test_rendered_camera_stamps_on_the_given_clock():
    t = [1.5]
    cam = RenderedCamera("scene", lambda name: np.full((4, 4, 3), 7, np.uint8), lambda: t[0])
    f = cam.latest()
    assert f.stamp_s == 1.5 and f.seq == 0 and f.image[0, 0, 0] == 7
    t[0] = 2.0
    assert cam.latest().seq == 1 and cam.now_s() - f.stamp_s == 0.5


def test_a_pipe_source_stalls_and_comes_back(tmp_path):
    from support.video import PipeCamera

    feed = PipeCamera(tmp_path / "scene.fifo", size=(32, 32), fps=50.0)
    cam = OpenCVCamera("scene", str(tmp_path / "scene.fifo"), width=32, height=32, fps=50.0)
    try:
        cam.start()
        wait_for(lambda: cam.latest() is not None and cam.latest().seq >= 5)
        feed.stall(0.6)
        time.sleep(0.15)  # frames in flight when the stall began have arrived
        held = cam.latest()
        time.sleep(0.3)
        assert cam.latest().seq == held.seq and cam.now_s() - held.stamp_s >= 0.3  # it grows old
        wait_for(lambda: cam.latest().seq > held.seq + 5)  # and counts again after the stall
        after = cam.latest()
        assert after.stamp_s > held.stamp_s + 0.3 and cam.error is None
        assert after.image.mean() != held.image.mean()  # new frames, not the held one again
    finally:
        cam.stop()
        feed.close()


def test_a_pipe_without_a_writer_starts_and_delivers_nothing(tmp_path):
    import os

    os.mkfifo(tmp_path / "silent.fifo")
    cam = OpenCVCamera("scene", str(tmp_path / "silent.fifo"), width=32, height=32, fps=30.0)
    t0 = time.monotonic()
    cam.start()  # opening a pipe waits for its writer: not here, on the capture thread
    assert time.monotonic() - t0 < 1.0
    time.sleep(0.2)
    assert cam.latest() is None and cam.error is None
    cam.stop()
    with open(tmp_path / "silent.fifo", "wb"):  # the thread's open returns; it sees no stream and ends
        pass
