"""Operator input devices: what the operator's hands say, polled once per decision.

Every device reports a :class:`DeviceState`: six axes in [-1, 1] (fractions of the
``[teleop]`` speeds; base frame, ``[vx, vy, vz, wx, wy, wz]``), whether motion is allowed
(the deadman: a held key, a deflected SpaceMouse) and the discrete presses since the last
poll (:data:`EVENTS`). The rule is release-to-stop: a device that stops reporting — a key no
longer auto-repeating, a SpaceMouse back at rest, a silent device — releases the deadman.

- :class:`KeyboardDevice`: keys from a terminal (raw mode) or any byte stream (a pipe);
- :class:`SpaceMouseDevice`: a 3Dconnexion SpaceMouse through ``pyspacemouse``;
- :class:`ScriptedDevice`: states at given times, for tests and scripted recordings.
"""

from __future__ import annotations

import os
import select
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from reconvla_ur5.teleop.config import TeleopConfig

GRIP, RECORD, DISCARD, NEXT_TASK, FASTER, SLOWER, QUIT = (
    "grip", "record", "discard", "next_task", "faster", "slower", "quit")
EVENTS = (GRIP, RECORD, DISCARD, NEXT_TASK, FASTER, SLOWER, QUIT)
AXES = ("vx", "vy", "vz", "wx", "wy", "wz")


@dataclass(frozen=True)
class DeviceState:
    """``axes`` (6,) in [-1, 1]; ``deadman``: motion allowed; ``events``: presses since the last poll."""

    axes: np.ndarray = field(default_factory=lambda: np.zeros(6))
    deadman: bool = False
    events: tuple[str, ...] = ()

    def __post_init__(self):
        axes = np.asarray(self.axes, dtype=float)
        if axes.shape != (6,) or not np.all(np.isfinite(axes)):
            raise ValueError(f"device axes: expected 6 finite numbers {list(AXES)}, got {axes.tolist()}")
        unknown = sorted(set(self.events) - set(EVENTS))
        if unknown:
            raise ValueError(f"device events: unknown {unknown}; expected some of {list(EVENTS)}")
        object.__setattr__(self, "axes", np.clip(axes, -1.0, 1.0))


RELEASED = DeviceState()


class InputDevice(Protocol):
    name: str

    def poll(self) -> DeviceState: ...
    def close(self) -> None: ...


# -- keyboard ---------------------------------------------------------------------------------

# Motion keys: (axis index, sign). Layout for an operator facing the robot's base along -x.
MOTION_KEYS = {"w": (0, 1), "s": (0, -1), "a": (1, 1), "d": (1, -1), "r": (2, 1), "f": (2, -1),
               "u": (3, 1), "j": (3, -1), "i": (4, 1), "k": (4, -1), "q": (5, 1), "e": (5, -1)}
EVENT_KEYS = {" ": GRIP, "\r": RECORD, "\n": RECORD, "x": DISCARD, "t": NEXT_TASK, "+": FASTER, "=": FASTER,
              "-": SLOWER, "\x1b": QUIT, "\x03": QUIT, "\x04": QUIT}
KEY_HELP = ("w/s ±x, a/d ±y, r/f ±z, u/j ±roll, i/k ±pitch, q/e ±yaw (hold the key: release stops); "
            "space: gripper open/close; Enter: start/stop (save) an episode; x: discard the episode; "
            "t: next task; +/-: speed; Esc or Ctrl-C: quit")


class KeyboardDevice:
    """Keys from ``stream`` (default stdin), read on a thread. A motion key moves the TCP for
    ``release_timeout_s`` after its last press — a held key keeps it going through the
    terminal's auto-repeat — so releasing the key stops the arm. A terminal is put in raw
    mode (no echo, no line buffering) and restored by :meth:`close`; a pipe is read as is."""

    name = "keyboard"

    def __init__(self, config: TeleopConfig, stream=None, clock: Callable[[], float] = time.monotonic):
        self.config, self.clock = config, clock
        self._fd = (stream or sys.stdin).fileno()
        self._lock = threading.Lock()
        self._pressed: dict[str, float] = {}   # motion key -> time of its last press
        self._events: list[str] = []
        self._stop = threading.Event()
        self._saved_tty = None
        if os.isatty(self._fd):
            import termios
            import tty

            self._saved_tty = termios.tcgetattr(self._fd)
            tty.setraw(self._fd)
        self._thread = threading.Thread(target=self._read, name="keyboard", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self._fd], [], [], 0.05)
            if not ready:
                continue
            data = os.read(self._fd, 64)
            if not data:   # end of the stream: nothing is held any more
                with self._lock:
                    self._pressed.clear()
                    self._events.append(QUIT)
                return
            now = self.clock()
            with self._lock:
                for key in data.decode("latin-1").lower():
                    if key in MOTION_KEYS:
                        self._pressed[key] = now
                    elif key in EVENT_KEYS:
                        self._events.append(EVENT_KEYS[key])

    def poll(self) -> DeviceState:
        now = self.clock()
        axes = np.zeros(6)
        with self._lock:
            held = [k for k, t in self._pressed.items() if now - t <= self.config.release_timeout_s]
            self._pressed = {k: self._pressed[k] for k in held}
            events, self._events = tuple(self._events), []
        for key in held:
            axis, sign = MOTION_KEYS[key]
            axes[axis] += sign
        return DeviceState(axes, bool(held), events)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)   # before the caller closes the stream under it
        if self._saved_tty is not None:
            import termios

            termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved_tty)
            self._saved_tty = None


# -- SpaceMouse -------------------------------------------------------------------------------

class SpaceMouseDevice:
    """A 3Dconnexion SpaceMouse (``pyspacemouse``, HID_Z_UP axes: x right, y forward, z up,
    mounted aligned with the robot's base frame). Deflections within the deadzone are zero;
    the cap springs back to rest when let go, which releases the deadman; a device silent for
    ``release_timeout_s`` is released too. Left button: gripper; right button: start/stop an
    episode. ``device`` is an opened ``pyspacemouse`` device (default: the first one found)."""

    name = "spacemouse"

    def __init__(self, config: TeleopConfig, device=None, clock: Callable[[], float] = time.monotonic):
        self.config, self.clock = config, clock
        if device is None:
            try:
                import pyspacemouse
                from pyspacemouse.types import AxisConvention

                device = pyspacemouse.open(axis_convention=AxisConvention.HID_Z_UP)
            except (ImportError, OSError, RuntimeError, ValueError) as err:
                raise ConnectionError(f"--teleop spacemouse: no SpaceMouse opened ({type(err).__name__}: {err}); "
                                      "is it plugged in, readable (udev rule for hidraw) and libhidapi installed "
                                      "(Debian: libhidapi-hidraw0)?") from None
        self.device = device
        self._buttons: list[int] = []
        self._last_t: float | None = None
        self._last_change = clock()

    def poll(self) -> DeviceState:
        s = self.device.read()
        now = self.clock()
        if s.t != self._last_t:
            self._last_t, self._last_change = s.t, now
        buttons = list(s.buttons)
        pressed = [i for i, b in enumerate(buttons) if b and not (i < len(self._buttons) and self._buttons[i])]
        self._buttons = buttons
        events = tuple(e for i, e in ((0, GRIP), (1, RECORD)) if i in pressed)
        axes = np.array([s.x, s.y, s.z, s.roll, s.pitch, s.yaw], dtype=float)
        axes[np.abs(axes) < self.config.deadzone] = 0.0
        fresh = now - self._last_change <= self.config.release_timeout_s
        held = bool(fresh and np.any(axes != 0.0))
        return DeviceState(axes if held else np.zeros(6), held, events)

    def close(self) -> None:
        self.device.close()


# -- scripted ---------------------------------------------------------------------------------

class ScriptedDevice:
    """``script``: ``(t_s, DeviceState)`` pairs in time order, ``t_s`` from the first poll.
    Each poll reports the latest state due (held until the next one) with the events of every
    state that came due since the last poll, once each; a script ends the session with a
    :data:`QUIT` event."""

    name = "scripted"

    def __init__(self, script: list[tuple[float, DeviceState]], clock: Callable[[], float] = time.monotonic):
        times = [t for t, _ in script]
        if times != sorted(times):
            raise ValueError("scripted device: the script's times must not decrease")
        self.script, self.clock = list(script), clock
        self._t0: float | None = None
        self._next = 0
        self._current = RELEASED

    def poll(self) -> DeviceState:
        now = self.clock()
        if self._t0 is None:
            self._t0 = now
        events: list[str] = []
        while self._next < len(self.script) and self.script[self._next][0] <= now - self._t0:
            self._current = self.script[self._next][1]
            events.extend(self._current.events)
            self._next += 1
        return DeviceState(self._current.axes, self._current.deadman, tuple(events))

    def close(self) -> None:
        pass
