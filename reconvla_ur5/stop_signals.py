"""SIGINT and SIGTERM as a request to stop, for the commands that run the arm.

The first signal while a ``with StopSignals(on_first)`` block is open is kept in ``signum``
and handed to ``on_first`` (in the main thread, between two bytecodes of whatever runs there);
later ones are ignored, because the ending that the first one started is bounded and must
finish. The previous handlers come back on exit. Only the main thread may set handlers: opened
in another thread, the block installs nothing and the program's own handling stays.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from typing import Self

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopSignals:
    def __init__(self, on_first: Callable[[int], None]):
        self.on_first = on_first
        self.signum: int | None = None
        self._previous: dict = {}

    def __enter__(self) -> Self:
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in SIGNALS}
        return self

    def __exit__(self, exc_type, exc, tb) -> bool | None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        return None

    @property
    def name(self) -> str:
        """The signal that came, as ``SIGINT`` / ``SIGTERM`` ('' before one came)."""
        return signal.Signals(self.signum).name if self.signum is not None else ""

    def _handle(self, signum: int, frame) -> None:
        if self.signum is None:
            self.signum = signum
            self.on_first(signum)
