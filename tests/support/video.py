"""Small video files the OpenCV camera tests and the ur_rtde end-to-end run read as cameras."""

import cv2
import numpy as np


def write_video(path, n_frames=10, size=(64, 48), fps=20.0):
    """Frames whose red channel encodes the index (BGR on disk, so red is channel 2)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert writer.isOpened()
    for i in range(n_frames):
        bgr = np.zeros((size[1], size[0], 3), np.uint8)
        bgr[..., 2] = (20 * i + 10) % 256  # the index is decodable for the first 12 frames
        writer.write(bgr)
    writer.release()


class PipeCamera:
    """A capture pipeline writing a y4m stream into a named pipe, as ffmpeg or GStreamer would:
    frames at ``fps``, each brighter than the last (luma 40 + 2·(index mod 100)), a :meth:`stall` of a given length
    (nothing written, the pipe kept open), :meth:`close` to end it. The writer thread starts
    at once; opening the pipe waits for its reader."""

    def __init__(self, path, size=(64, 64), fps=30.0):
        import os
        import threading

        os.mkfifo(path)
        self.path, self.size, self.fps = path, size, fps
        self.frames_written = 0
        self._stall_until = 0.0
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._write, daemon=True)
        self._thread.start()

    def stall(self, seconds: float) -> None:
        import time

        self._stall_until = time.monotonic() + seconds

    def close(self) -> None:
        self._closed.set()
        self._thread.join(5.0)

    def _write(self) -> None:
        import time

        w, h = self.size
        chroma = np.full(w * h // 2, 128, np.uint8).tobytes()
        try:
            with open(self.path, "wb", buffering=0) as pipe:
                pipe.write(f"YUV4MPEG2 W{w} H{h} F{round(self.fps)}:1 Ip A1:1 C420jpeg\n".encode())
                while not self._closed.is_set():
                    if time.monotonic() < self._stall_until:
                        self._closed.wait(0.005)
                        continue
                    luma = np.full(w * h, 40 + 2 * (self.frames_written % 100), np.uint8).tobytes()
                    pipe.write(b"FRAME\n" + luma + chroma)
                    self.frames_written += 1
                    self._closed.wait(1.0 / self.fps)
        except (BrokenPipeError, OSError):
            pass  # the reader went away
