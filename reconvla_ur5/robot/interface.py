"""The backend contract: the ur_rtde calls the application makes on a robot, with ur_rtde's names.

:class:`Backend` is what :class:`~reconvla_ur5.robot.arm.Arm` wraps: a ``control``, a
``receive``, a ``dashboard`` and a ``gripper``. The real backend is ur_rtde itself
(``rtde_control.RTDEControlInterface``, ``rtde_receive.RTDEReceiveInterface``,
``dashboard_client.DashboardClient`` and the Robotiq URCap socket,
:mod:`reconvla_ur5.robot.ur_rtde_backend`); the MuJoCo twin (``reconvla_ur5.twin``)
implements the same calls in-process and more besides (moveJ, speedL, ... for its own
clients). The protocols list exactly what ``Arm`` and the ur_rtde backend call, so a new
backend knows what it must provide. Return semantics are ur_rtde's: motion commands return
``False`` rather than raise when the controller refuses them (protective stop, stopped
script, timeout), so callers check every return value. A lost connection is
``isConnected() == False`` on the control and receive interfaces (ur_rtde's own state).

Units: poses are ``[x, y, z, rx, ry, rz]`` in the robot base frame (metres, rotation
vector in radians); joint vectors are 6 values in radians.
"""

from __future__ import annotations

from typing import Protocol, Sequence, runtime_checkable

Vector6 = Sequence[float]


@runtime_checkable
class RTDEControl(Protocol):
    """ur_rtde ``RTDEControlInterface``: the servo stream, halting, the script and its watchdog,
    teach mode."""

    def servoL(self, pose: Vector6, speed: float, acceleration: float, time: float,
               lookahead_time: float, gain: float) -> bool: ...
    def servoStop(self, a: float = 10.0) -> bool: ...
    # ur_rtde 1.6.5's stopL returns None (no status; the twin's returns a bool): callers ask the
    # controller whether the arm stopped.
    def stopL(self, a: float = 10.0, asynchronous: bool = False) -> bool | None: ...
    def initPeriod(self): ...
    def waitPeriod(self, t_cycle_start) -> None: ...
    def isProgramRunning(self) -> bool: ...
    def setWatchdog(self, min_frequency: float = 10.0) -> bool: ...
    def kickWatchdog(self) -> bool: ...
    def reuploadScript(self) -> bool: ...
    def stopScript(self) -> None: ...
    # Freedrive: the arm yields to an operator's hand until endTeachMode (or the program's end).
    def teachMode(self) -> bool: ...
    def endTeachMode(self) -> bool: ...
    def isConnected(self) -> bool: ...
    def disconnect(self) -> None: ...


@runtime_checkable
class RTDEReceive(Protocol):
    """ur_rtde ``RTDEReceiveInterface``: the controller's state stream."""

    def getActualTCPPose(self) -> list[float]: ...
    def getActualQ(self) -> list[float]: ...
    def getActualTCPSpeed(self) -> list[float]: ...
    def getTimestamp(self) -> float: ...
    def isProtectiveStopped(self) -> bool: ...
    def isEmergencyStopped(self) -> bool: ...
    def getSafetyMode(self) -> int: ...
    def getRobotMode(self) -> int: ...
    def getRuntimeState(self) -> int: ...
    def isConnected(self) -> bool: ...
    def disconnect(self) -> None: ...


@runtime_checkable
class Dashboard(Protocol):
    """ur_rtde ``DashboardClient``: the operator-level commands on port 29999."""

    def connect(self, timeout_ms: int = 2000) -> None: ...
    def isConnected(self) -> bool: ...
    def disconnect(self) -> None: ...
    def unlockProtectiveStop(self) -> None: ...


@runtime_checkable
class Gripper(Protocol):
    """A Robotiq 2F-85 as its URCap socket (port 63352) exposes it.

    Positions are the Robotiq's 0..255 (0 open, 255 closed); the action convention's
    ``grip`` in [0, 1] maps to ``round(255 * grip)``.
    """

    def activate(self) -> None: ...
    def is_active(self) -> bool: ...
    def move(self, position: int, speed: int = 255, force: int = 100) -> bool: ...
    def get_current_position(self) -> int: ...


@runtime_checkable
class Backend(Protocol):
    """One robot as ``Arm`` drives it: the twin, or ur_rtde's three clients and the gripper."""

    control: RTDEControl
    receive: RTDEReceive
    dashboard: Dashboard
    gripper: Gripper


# ur_rtde's servoL / servoJ argument ranges (rtde_control_interface.h).
SERVO_LOOKAHEAD_RANGE = (0.03, 0.2)  # lookahead_time, s
SERVO_GAIN_RANGE = (100.0, 2000.0)

# ur_rtde's numeric codes, used by both backends and the twin (UR's RTDE guide).
ROBOT_MODE_POWER_OFF = 3
ROBOT_MODE_IDLE = 5
ROBOT_MODE_RUNNING = 7
SAFETY_MODE_NORMAL = 1
SAFETY_MODE_PROTECTIVE_STOP = 3
SAFETY_MODE_ROBOT_EMERGENCY_STOP = 7
RUNTIME_STATE_STOPPED = 1
RUNTIME_STATE_PLAYING = 2
# The codes' names, as the dashboard's robotmode / safetymode replies spell them.
ROBOT_MODE_NAMES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING",
                    3: "POWER_OFF", 4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING",
                    8: "UPDATING_FIRMWARE"}
SAFETY_MODE_NAMES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
                     6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT",
                     10: "VALIDATE_JOINT_ID", 11: "UNDEFINED_SAFETY_MODE",
                     12: "AUTOMATIC_MODE_SAFEGUARD_STOP", 13: "SYSTEM_THREE_POSITION_ENABLING_STOP"}
