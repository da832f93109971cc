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
