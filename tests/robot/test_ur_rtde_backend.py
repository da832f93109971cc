"""The ur_rtde backend against the twin-server: a missing gripper socket is a clear error that
leaves no connection behind (the happy path runs in tests/control/test_rtde_e2e.py)."""

import pytest
import rtde_receive

from reconvla_ur5.robot.ur_rtde_backend import URRTDEBackend
from support.twin_server import start_twin_server


def test_missing_urcap_socket_is_named_and_rtde_is_released():
    with start_twin_server("127.0.0.3", series="cb") as server:  # no --gripper: nothing on 63352
        with pytest.raises(ConnectionError, match=r"127\.0\.0\.3:63352"):
            URRTDEBackend(server.host)
        # the RTDE connections were closed: a fresh client connects and reads the home pose
        receive = rtde_receive.RTDEReceiveInterface(server.host)
        try:
            assert receive.isConnected() and len(receive.getActualTCPPose()) == 6
        finally:
            receive.disconnect()


def test_a_still_state_stream_counts_as_a_lost_connection(monkeypatch):
    """On a stalled link or a frozen controller ur_rtde stays connected and repeats the last
    state: a timestamp that does not advance for STALE_AFTER_S is a lost connection (latched)."""
    from reconvla_ur5.robot import ur_rtde_backend as backend

    class Receive:
        stamp = 0.0

        def isConnected(self):
            return True

        def getTimestamp(self):
            return self.stamp

    clock = [100.0]
    monkeypatch.setattr(backend.time, "monotonic", lambda: clock[0])
    receive = Receive()
    fresh = backend.FreshReceive(receive, stale_after_s=1.0)
    for _ in range(5):  # an advancing stream, however slowly it is polled
        receive.stamp += 0.008
        clock[0] += 2.0
        assert fresh.isConnected()
    clock[0] += 0.9
    assert fresh.isConnected()  # still within the limit
    clock[0] += 0.2
    assert not fresh.isConnected()
    receive.stamp += 0.008  # the stream comes back: the episode that saw it ended already
    assert not fresh.isConnected() and fresh.getTimestamp() == receive.stamp
