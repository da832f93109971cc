"""An OpenCV capture in a background thread that keeps only the newest frame.

The source is a device index (``0`` → ``/dev/video0``) or a path: a video file, a V4L2
device path, or a named pipe that a capture pipeline writes a stream into (``mkfifo``, then
e.g. ffmpeg or GStreamer writing y4m / MJPEG to it). Frames are converted to RGB and resized
to the configured resolution when the source delivers another. A file source is paced at
``fps`` so that it behaves like a camera; when it ends (and ``loop`` is off) the last frame
simply grows old, which the loop's staleness check turns into a hold. A device or pipe paces
itself: when it stalls its last frame grows old the same way, and frames count again once it
delivers.
"""

from __future__ import annotations

import stat
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from reconvla_ur5.camera.base import Frame


class OpenCVCamera:
    """Satisfies :class:`reconvla_ur5.camera.base.Camera`; stamps on ``time.monotonic()``."""

    def __init__(self, name: str, source: int | str, width: int, height: int, fps: float,
                 loop: bool = False):
        if width <= 0 or height <= 0 or not fps > 0:
            raise ValueError(f"camera {name!r}: expected positive width, height and fps, "
                             f"got {width}x{height} at {fps}")
        self.name, self.source, self.width, self.height, self.fps, self.loop = (
            name, source, int(width), int(height), float(fps), loop)
        self._is_file = isinstance(source, str) and Path(source).is_file()
        self._is_pipe = isinstance(source, str) and _is_fifo(source)
        self._cap: cv2.VideoCapture | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._frame: Frame | None = None
        self.error: str | None = None

    def now_s(self) -> float:
        return time.monotonic()

    def start(self) -> None:
        if (isinstance(self.source, str) and not (self._is_file or self._is_pipe)
                and not self.source.startswith("/dev/")):
            raise FileNotFoundError(f"camera {self.name!r}: {self.source}: no such video file, device or pipe")
        # Opening a named pipe waits for its writer: that is done on the capture thread, so a
        # writer that never comes is the first frame's timeout to report, not a hang here.
        self._cap = None if self._is_pipe else self._open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"camera-{self.name}", daemon=True)
        self._thread.start()

    def _open(self) -> cv2.VideoCapture:
        cap = cv2.VideoCapture(self.source)
        if not cap.isOpened():
            raise RuntimeError(f"camera {self.name!r}: OpenCV could not open {self.source!r}")
        if not (self._is_file or self._is_pipe):
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
            cap.set(cv2.CAP_PROP_FPS, self.fps)
        return cap

    def _run(self) -> None:
        # The thread owns the capture and releases it: a stalled source blocks read(), and
        # releasing it from another thread under that read would crash OpenCV.
        try:
            if self._cap is None:
                self._cap = self._open()
            self._capture()
        except RuntimeError as err:
            self.error = str(err)
        finally:
            if self._cap is not None:
                self._cap.release()
                self._cap = None

    def _capture(self) -> None:
        period = 1.0 / self.fps
        seq = 0
        next_t = time.monotonic()
        while not self._stop.is_set():
            ok, bgr = self._cap.read()
            if not ok:
                if self._is_file and self.loop:
                    self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    continue
                self.error = f"camera {self.name!r}: no more frames from {self.source!r}"
                return
            stamp = time.monotonic()
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            if rgb.shape[:2] != (self.height, self.width):
                rgb = cv2.resize(rgb, (self.width, self.height), interpolation=cv2.INTER_AREA)
            with self._lock:
                self._frame = Frame(np.ascontiguousarray(rgb), stamp, seq)
            seq += 1
            if self._is_file:  # a device paces itself; a file is read as fast as the disk allows
                next_t += period
                self._stop.wait(max(0.0, next_t - time.monotonic()))

    def latest(self) -> Frame | None:
        with self._lock:
            return self._frame

    def stop(self) -> None:
        """Ends the capture thread, which releases the source; a thread blocked on a stalled
        source (a daemon) ends once it delivers or the process exits."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None


def _is_fifo(path: str) -> bool:
    try:
        return stat.S_ISFIFO(Path(path).stat().st_mode)
    except OSError:
        return False
