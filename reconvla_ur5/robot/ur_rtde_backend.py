"""The real UR5 through ur_rtde 1.6.5, plus the Robotiq gripper on the URCap socket.

ur_rtde's constructors take no port arguments: they connect to 29999 (dashboard), 30004
(RTDE) and 30003 (script) on ``host``; the gripper is on 63352. The twin's RTDE server binds
the same ports on a 127.x address, so ``--robot ur5 --host 127.0.0.2`` drives it through
this very module, unchanged.

The objects are ur_rtde's own; :class:`reconvla_ur5.robot.arm.Arm` checks every return
value (ur_rtde returns ``False`` on a protective stop, a stopped script or a timeout).
"""

from __future__ import annotations

from reconvla_ur5.robot.robotiq import PORT as GRIPPER_PORT
from reconvla_ur5.robot.robotiq import RobotiqGripper


class URRTDEBackend:
    """``.control`` / ``.receive`` / ``.dashboard`` / ``.gripper`` on a real controller.

    ``frequency_hz`` is the RTDE rate (−1: ur_rtde picks 500 Hz on e-series, 125 Hz on CB).
    ``rt_priority`` is passed to both RTDE interfaces. On a real-time kernel ur_rtde's own
    default (0) makes the *constructing* thread SCHED_FIFO at the highest priority, and every
    thread started after it inherits that: the policy's, the panel's, the camera readers'.
    Real-time Python threads contending for one interpreter lock starve each other (a test
    run hung that way after SVT-AV1 did the same, see ``policy/dataset.py``), so the default
    here (−1) leaves scheduling to the OS.
    """

    def __init__(self, host: str, frequency_hz: float = -1.0, gripper_port: int = GRIPPER_PORT,
                 connect_timeout_ms: int = 2000, rt_priority: int = -1):
        # Imported here so that the twin-only paths never load the native extension.
        import dashboard_client
        import rtde_control
        import rtde_receive

        self.host = host
        self.dashboard = dashboard_client.DashboardClient(host)
        self.dashboard.connect(connect_timeout_ms)
        try:
            self.receive = rtde_receive.RTDEReceiveInterface(host, frequency_hz, rt_priority=rt_priority)
            self.control = rtde_control.RTDEControlInterface(host, frequency_hz, rt_priority=rt_priority)
        except RuntimeError as err:
            self.dashboard.disconnect()
            raise ConnectionError(f"ur_rtde could not connect to {host}: {err}") from err
        self.gripper = RobotiqGripper(host, gripper_port)
        try:
            self.gripper.connect()
        except OSError as err:
            self.control.disconnect()
            self.receive.disconnect()
            self.dashboard.disconnect()
            raise ConnectionError(f"Robotiq URCap socket {host}:{gripper_port}: {err} (is the URCap installed "
                                  f"and the gripper powered?)") from err

    def disconnect(self) -> None:
        """Close every connection; each step runs even when an earlier one fails."""
        try:
            self.gripper.disconnect()
        finally:
            try:
                self.control.disconnect()
            finally:
                try:
                    self.receive.disconnect()
                finally:
                    self.dashboard.disconnect()
