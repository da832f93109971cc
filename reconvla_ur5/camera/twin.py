"""The twin's renderers behind the :class:`~reconvla_ur5.camera.base.Camera` interface.

A frame is rendered when asked for and stamped with the twin's clock (its RTDE timestamp),
so in sim-clock mode frames are never older than the decision that reads them.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from reconvla_ur5.camera.base import Frame
from reconvla_ur5.conventions import CAMERAS


class RenderedCamera:
    """A camera whose frames come from ``render(name) -> (H, W, 3) uint8`` at ``clock()``."""

    def __init__(self, name: str, render: Callable[[str], np.ndarray], clock: Callable[[], float]):
        self.name = name
        self._render, self._clock = render, clock
        self._seq = 0

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def now_s(self) -> float:
        return float(self._clock())

    def latest(self) -> Frame:
        image = np.asarray(self._render(self.name))
        frame = Frame(image, self.now_s(), self._seq)
        self._seq += 1
        return frame


def twin_cameras(twin, names=CAMERAS) -> dict[str, RenderedCamera]:
    """The twin's named cameras, stamped on its receive-interface timestamp."""
    return {n: RenderedCamera(n, twin.render, twin.receive.getTimestamp) for n in names}
