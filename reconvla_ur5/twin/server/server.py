"""One twin served on one loopback address: the control box and its three ports."""

from __future__ import annotations

import logging

from reconvla_ur5.robot import ur5
from reconvla_ur5.robot.robotiq import PORT as GRIPPER_PORT
from reconvla_ur5.robot.robotiq import URCapServer
from reconvla_ur5.twin.server import dashboard
from reconvla_ur5.twin.server import rtde
from reconvla_ur5.twin.server import script
from reconvla_ur5.twin.server.control_box import ControlBox
from reconvla_ur5.twin.server.net import Listener, loopback_host
from reconvla_ur5.twin.server.twin_port import TwinPort

log = logging.getLogger(__name__)

RTDE_PORT = 30004
DASHBOARD_PORT = 29999
SCRIPT_PORT = 30003


class TwinServer:
    """Serves ``twin`` on ``host`` (a 127.x address): RTDE 30004, dashboard 29999, script 30003,
    and with ``gripper=True`` the twin's gripper as the Robotiq URCap socket on 63352 (as a
    UR5 with a 2F-85 does; the ur5 backend connects to it).

    ``series`` picks the controller generation the server claims: ``"e"`` (PolyScope 5.11,
    500 Hz) or ``"cb"`` (3.15, 125 Hz). ``unlock_delay_s`` is how long after a protective
    stop the dashboard refuses to unlock it (``ur5.UNLOCK_DELAY_S`` on a real controller).
    """

    def __init__(self, twin, host: str = "127.0.0.1", series: str = "e", unlock_delay_s: float = ur5.UNLOCK_DELAY_S,
                 serial_number: str = "20235500001", remote_control: bool = True, gripper: bool = False):
        self.host = loopback_host(host)
        self.port = TwinPort(twin)
        self.box = ControlBox(self.port, series=series, unlock_delay_s=unlock_delay_s)
        self.dashboard = dashboard.DashboardServer(self.box, serial_number=serial_number,
                                                   remote_control=remote_control)
        self._listeners: list[Listener] = []
        handlers = [(DASHBOARD_PORT, lambda c: dashboard.handle(self.dashboard, c), "dashboard"),
                    (SCRIPT_PORT, lambda c: script.handle(self.box, c), "script"),
                    (RTDE_PORT, lambda c: rtde.handle(self.box, c), "rtde")]
        try:
            for port, handler, name in handlers:
                self._listeners.append(Listener(host, port, handler, name))
            self._gripper = URCapServer(twin.gripper, host, GRIPPER_PORT) if gripper else None
        except OSError:
            for listener in self._listeners:
                listener.close()
            raise

    def start(self) -> "TwinServer":
        self.box.start()
        for listener in self._listeners:
            listener.start()
        log.info("twin-server on %s: RTDE %d, dashboard %d, script %d%s (%s-series, %.0f Hz)", self.host, RTDE_PORT,
                 DASHBOARD_PORT, SCRIPT_PORT, f", gripper {GRIPPER_PORT}" if self._gripper else "",
                 self.box.series, self.box.rate_hz)
        return self

    def close(self) -> None:
        for listener in self._listeners:
            listener.close()
        if self._gripper is not None:
            self._gripper.close()
        self.box.close()

    def __enter__(self) -> "TwinServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
