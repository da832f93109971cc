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
