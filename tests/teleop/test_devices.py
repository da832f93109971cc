"""Operator devices: the keyboard read from a real pipe, the SpaceMouse through pyspacemouse's own
report parser fed raw HID reports (the USB device is the only part replaced), the scripted source."""

import os
import time

import numpy as np
import pytest
from pyspacemouse.config_helpers import apply_axis_convention
from pyspacemouse.device import SpaceMouseDevice as HIDSpaceMouse
from pyspacemouse.loader import get_device_specs
from pyspacemouse.types import AxisConvention

from reconvla_ur5.teleop import devices as ev
from reconvla_ur5.teleop.config import TeleopConfig
from reconvla_ur5.teleop.devices import (
    DeviceState,
    KeyboardDevice,
    ScriptedDevice,
    SpaceMouseDevice,
)


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def _wait_for(predicate, timeout_s=2.0):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "the keyboard thread did not deliver the key"
        time.sleep(0.005)


@pytest.fixture
def keyboard():
    r, w = os.pipe()
    clock = Clock()
    with os.fdopen(r, "rb", buffering=0) as stream:
        kb = KeyboardDevice(TeleopConfig(release_timeout_s=0.5), stream=stream, clock=clock)
        yield kb, w, clock
        kb.close()
    os.close(w)


def test_a_held_key_moves_until_it_stops_repeating(keyboard):
    kb, w, clock = keyboard
    assert not kb.poll().deadman
    os.write(w, b"w")
    _wait_for(lambda: kb._pressed)
    s = kb.poll()
    assert s.deadman and s.axes.tolist() == [1, 0, 0, 0, 0, 0]
    clock.t += 0.4                       # within the release timeout: still held
    assert kb.poll().deadman
    os.write(w, b"d")                    # a second key while the first still counts: a diagonal
    _wait_for(lambda: "d" in kb._pressed)
    assert kb.poll().axes.tolist() == [1, -1, 0, 0, 0, 0]
    clock.t += 0.2                       # w's last press is now 0.6 s old: released; d is not
    assert kb.poll().axes.tolist() == [0, -1, 0, 0, 0, 0]
    clock.t += 0.5
    s = kb.poll()
    assert not s.deadman and not s.axes.any()


def test_keys_give_each_event_once_and_the_stream_end_quits(keyboard):
    kb, w, _ = keyboard
    os.write(w, b" \nxt+-Z")            # Z: not a key of the map, ignored
    _wait_for(lambda: len(kb._events) == 6)
    assert kb.poll().events == (ev.GRIP, ev.RECORD, ev.DISCARD, ev.NEXT_TASK, ev.FASTER, ev.SLOWER)
    assert kb.poll().events == ()
    os.write(w, b"\x1b")
    _wait_for(lambda: kb._events)
    assert kb.poll().events == (ev.QUIT,)


def test_keyboard_stream_closed_releases_and_quits():
    r, w = os.pipe()
    with os.fdopen(r, "rb", buffering=0) as stream:
        kb = KeyboardDevice(TeleopConfig(), stream=stream)
        os.write(w, b"w")
        os.close(w)
        _wait_for(lambda: ev.QUIT in kb._events)
        s = kb.poll()
        kb.close()
    assert s.events == (ev.QUIT,) and not s.deadman


class FakeHID:
    """The USB side of a SpaceMouse Compact: raw HID reports, in order."""

    def __init__(self):
        self.reports: list[bytes] = []
        self.closed = False

    def read(self, n):
        return self.reports.pop(0) if self.reports else b""

    def close(self):
        self.closed = True


def _axes_report(channel, a, b, c):
    raw = [int(v * 350) & 0xFFFF for v in (a, b, c)]
    return bytes([channel, *(x for v in raw for x in (v & 0xFF, v >> 8))])


@pytest.fixture
def spacemouse():
    info = apply_axis_convention(get_device_specs()["SpaceMouseCompact"], AxisConvention.HID_Z_UP)
    hid = FakeHID()
    clock = Clock()
    return SpaceMouseDevice(TeleopConfig(deadzone=0.1, release_timeout_s=0.5), device=HIDSpaceMouse(info, hid),
                            clock=clock), hid, clock


def test_spacemouse_deflection_deadzone_and_buttons(spacemouse):
    dev, hid, _ = spacemouse
    assert not dev.poll().deadman                      # at rest
    # Pushed right and a little up; HID's y and z point down and back, HID_Z_UP flips them.
    hid.reports.append(_axes_report(1, 0.6, 0.05, -0.5))
    s = dev.poll()
    assert s.deadman
    np.testing.assert_allclose(s.axes, [0.6, 0.0, 0.5, 0, 0, 0], atol=0.01)   # y within the deadzone
    hid.reports.append(_axes_report(2, 0.0, 0.0, 0.4))   # yaw
    s = dev.poll()
    assert s.axes[5] == pytest.approx(-0.4, abs=0.01) and s.axes[0] == pytest.approx(0.6, abs=0.01)
    hid.reports.append(bytes([3, 0b01]))                 # left button down
    assert dev.poll().events == (ev.GRIP,)
    assert dev.poll().events == ()                        # held: one press
    hid.reports.append(bytes([3, 0b10]))                 # left up, right down
    assert dev.poll().events == (ev.RECORD,)
    dev.close()
    assert hid.closed


def test_spacemouse_released_at_rest_and_when_silent(spacemouse):
    dev, hid, clock = spacemouse
    hid.reports.append(_axes_report(1, 0.9, 0.0, 0.0))
    assert dev.poll().deadman
    clock.t += 0.3
    assert dev.poll().deadman                 # no new report, still recent: held
    clock.t += 0.3                            # silent for 0.6 s > 0.5: a stuck cap or a dead link
    s = dev.poll()
    assert not s.deadman and not s.axes.any()
    hid.reports.append(_axes_report(1, 0.0, 0.0, 0.0))   # the cap let go
    assert not dev.poll().deadman


def test_spacemouse_absent_is_one_line():
    with pytest.raises(ConnectionError, match="no SpaceMouse opened.*libhidapi"):
        SpaceMouseDevice(TeleopConfig())


def test_scripted_device_holds_states_and_gives_events_once():
    clock = Clock()
    push = DeviceState([0.5, 0, 0, 0, 0, 0], True, (ev.RECORD,))
    dev = ScriptedDevice([(0.0, DeviceState(events=(ev.GRIP,))), (1.0, push), (2.0, DeviceState(events=(ev.QUIT,)))],
                         clock=clock)
    assert dev.poll().events == (ev.GRIP,)
    clock.t += 0.5
    s = dev.poll()
    assert not s.deadman and s.events == ()           # the first state (no motion) still holds
    clock.t += 0.6
    s = dev.poll()
    assert s.deadman and s.axes[0] == 0.5 and s.events == (ev.RECORD,)
    clock.t += 0.5
    assert dev.poll().events == () and dev.poll().deadman
    clock.t += 5.0
    s = dev.poll()
    assert s.events == (ev.QUIT,) and not s.deadman


def test_device_state_checks():
    with pytest.raises(ValueError, match="6 finite"):
        DeviceState([0, 0, float("nan"), 0, 0, 0])
    with pytest.raises(ValueError, match="unknown"):
        DeviceState(events=("jump",))
    assert DeviceState([3, -3, 0, 0, 0, 0]).axes.tolist() == [1, -1, 0, 0, 0, 0]
    with pytest.raises(ValueError, match="must not decrease"):
        ScriptedDevice([(1.0, DeviceState()), (0.5, DeviceState())])
