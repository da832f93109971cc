"""The server's view of the twin: every call the register protocol makes, in one place.

The twin (``reconvla_ur5.twin.twin.Twin``) exposes ur_rtde-shaped ``control`` / ``receive`` /
``dashboard`` objects in-process (``reconvla_ur5.robot.interface``). This adapter maps the
control script's commands onto them (kinematics and the TCP are the twin's own) and
emulates the few the in-process interface lacks: servoJ (servoL to the joint target's
pose), speedJ (speedL of J(q)·qd), joint-limit checks. Synchronous commands are started
asynchronously and polled, since the tick that runs the script must never block.
"""

from __future__ import annotations

import math
import time

import numpy as np

from reconvla_ur5.robot.interface import RUNTIME_STATE_PLAYING
from reconvla_ur5.rotations import rotvec_delta

ZERO6 = [0.0] * 6
# A synchronous move is "done" once the trajectory has ended and the arm has settled, or
# this long after the trajectory ended (the real movel returns when the target is reached).
SETTLE_TIMEOUT_S = 1.0
FD_STEP_RAD = 1e-6  # finite-difference step of the Jacobian behind the speedJ emulation


def _finite6(values) -> list[float] | None:
    out = [float(v) for v in values]
    return out if len(out) == 6 and all(math.isfinite(v) for v in out) else None


class TwinPort:
    """Adapter from the register protocol to one twin instance."""

    def __init__(self, twin):
        self.twin = twin
        self.control = twin.control
        self.receive = twin.receive
        self.dashboard = twin.dashboard

    # --- state ----------------------------------------------------------------------------

    def actual_q(self) -> list[float]:
        return list(self.receive.getActualQ())

    def actual_qd(self) -> list[float]:
        return list(self.receive.getActualQd())

    def target_q(self) -> list[float]:
        return list(self.receive.getTargetQ())

    def target_qd(self) -> list[float]:
        return list(self.receive.getTargetQd())

    def actual_tcp_pose(self) -> list[float]:
        return list(self.receive.getActualTCPPose())

    def actual_tcp_speed(self) -> list[float]:
        return list(self.receive.getActualTCPSpeed())

    def target_tcp_pose(self) -> list[float]:
        return list(self.receive.getTargetTCPPose())

    def actual_tcp_force(self) -> list[float]:
        return list(self.receive.getActualTCPForce())

    def robot_mode(self) -> int:
        return int(self.receive.getRobotMode())

    def safety_mode(self) -> int:
        return int(self.receive.getSafetyMode())

    def protective_stopped(self) -> bool:
        return bool(self.receive.isProtectiveStopped())

    def emergency_stopped(self) -> bool:
        return bool(self.receive.isEmergencyStopped())

    def protective_stop_reason(self) -> str:
        """The cause of the last protective stop, as the twin's controller named it."""
        with self.twin.lock:
            return self.twin.controller.protective_stop_reason

    def is_steady(self) -> bool:
        return bool(self.control.isSteady())

    def speed_scaling(self) -> float:
        return float(self.receive.getSpeedScaling())

    # --- motion ---------------------------------------------------------------------------

    def move(self, kind: str, target, velocity: float, acceleration: float) -> bool:
        """Start a moveJ / moveL (``movel_q``: moveL to the pose of joint target ``target``)
        without waiting; False when the controller refuses it. Invalid arguments raise
        ``ValueError`` (the twin's checks), which stops the script."""
        if kind == "movej":
            return bool(self.control.moveJ(list(target), velocity, acceleration, True))
        if kind == "movel_q":
            target = self.forward_kinematics(list(target), None)
        return bool(self.control.moveL(list(target), velocity, acceleration, True))

    def motion_done_check(self):
        """A predicate for "the move or stop just started has ended": the trajectory is over
        (ur_rtde's async progress is negative) and the arm is steady, or it ended
        ``SETTLE_TIMEOUT_S`` ago."""
        ended_at: list[float] = []

        def done() -> bool:
            if int(self.control.getAsyncOperationProgress()) >= 0:
                return False
            if not ended_at:
                ended_at.append(time.monotonic())
            return self.is_steady() or time.monotonic() - ended_at[0] > SETTLE_TIMEOUT_S

        return done

    def async_progress_check(self):
        """A predicate for "the async move has ended" (no settling wait: ur_rtde's async
        progress turns negative when the trajectory ends)."""
        return lambda: int(self.control.getAsyncOperationProgress()) < 0

    def servo(self, kind: str, target, velocity, acceleration, time_s, lookahead_s, gain) -> bool:
        """servoL, or servoJ emulated as servoL to the TCP pose of the joint target."""
        if kind == "servoj":
            target = self.forward_kinematics(list(target), None)
        return bool(self.control.servoL(list(target), velocity, acceleration, time_s, lookahead_s, gain))

    def speed(self, kind: str, target, acceleration: float, time_s: float) -> bool:
        """speedL, or speedJ emulated as speedL of the TCP twist J(q)·qd at the actual joints
        (re-evaluated every cycle, so the joint velocities hold approximately)."""
        if kind == "speedj":
            target = list(self._jacobian(self.actual_q()) @ np.asarray(target, float))
        return bool(self.control.speedL(list(target), acceleration, time_s))

    def _jacobian(self, q) -> np.ndarray:
        """(6, 6) TCP Jacobian in the base frame by finite differences of the twin's FK."""
        q = np.asarray(q, float)
        p0 = np.asarray(self.forward_kinematics(list(q), None))
        jac = np.zeros((6, 6))
        for j in range(6):
            dq = q.copy()
            dq[j] += FD_STEP_RAD
            p1 = np.asarray(self.forward_kinematics(list(dq), None))
            jac[:3, j] = (p1[:3] - p0[:3]) / FD_STEP_RAD
            jac[3:, j] = rotvec_delta(p1[3:], p0[3:]) / FD_STEP_RAD
        return jac

    def stop(self, kind: str, deceleration: float) -> bool:
        """stopL / stopJ without waiting."""
        if kind == "stopj":
            return bool(self.control.stopJ(deceleration, True))
        return bool(self.control.stopL(deceleration, True))

    def teach_mode(self) -> bool:
        """Freedrive until ``end_teach_mode`` or the program's end; False when the arm may not move.
        The twin refuses motion commands meanwhile."""
        return bool(self.control.teachMode())

    def end_teach_mode(self) -> bool:
        """The arm holds where it is (True when not in teach mode too)."""
        return bool(self.control.endTeachMode())

    def protective_stop(self) -> None:
        self.control.triggerProtectiveStop()

    def program_started(self) -> bool:
        """A program starts: the twin's controller accepts motion again (False when it may not:
        a safety stop or power-off persists)."""
        return bool(self.control.reuploadScript())

    def program_stopped(self) -> None:
        """The program ended: the twin's controller stops accepting motion, the arm decelerates."""
        self.control.stopScript()

    def program_running(self) -> bool:
        """Whether the twin's controller still runs the program (its own stops end it)."""
        return int(self.receive.getRuntimeState()) == RUNTIME_STATE_PLAYING

    # --- dashboard ------------------------------------------------------------------------

    def power_on(self) -> None:
        self.dashboard.powerOn()

    def power_off(self) -> None:
        self.dashboard.powerOff()

    def brake_release(self) -> None:
        self.dashboard.brakeRelease()

    def unlock_protective_stop(self) -> None:
        self.dashboard.unlockProtectiveStop()

    def close_safety_popup(self) -> None:
        self.dashboard.closeSafetyPopup()

    # --- kinematics and TCP (the twin's own MuJoCo kinematics, with its active TCP) -----

    def set_tcp(self, pose) -> bool:
        pose = _finite6(pose)
        return pose is not None and bool(self.control.setTcp(pose))

    def tcp_offset(self) -> list[float]:
        return list(self.control.getTCPOffset())

    def forward_kinematics(self, q, tcp_offset) -> list[float]:
        """TCP pose at joints ``q`` (None: the actual joints) with ``tcp_offset`` (None: the
        active TCP)."""
        return list(self.control.getForwardKinematics(q, tcp_offset))

    def inverse_kinematics(self, pose, qnear) -> list[float] | None:
        """Joints reaching TCP ``pose`` nearest ``qnear`` (None: the actual joints), or None."""
        pose = _finite6(pose)
        if pose is None:
            return None
        q = self.control.getInverseKinematics(pose, qnear)
        return list(q) if len(q) == 6 else None

    def flange_pose(self) -> list[float]:
        return self.forward_kinematics(None, ZERO6)

    def target_waypoint(self) -> list[float]:
        return self.target_tcp_pose()

    def joints_within_limits(self, q) -> bool:
        """Inside the joint limits the twin's controller enforces (its safety configuration)."""
        q = _finite6(q)
        return q is not None and self.twin.controller.limits.joint_violation_rad(np.asarray(q)) == 0.0

    def pose_within_limits(self, pose) -> bool:
        """Reachable within the joint limits, with the TCP inside the safety boundary."""
        q = self.inverse_kinematics(pose, None)
        limits = self.twin.controller.limits
        return (q is not None and self.joints_within_limits(q)
                and limits.boundary_violation_m(np.asarray(pose[:3], float)) == 0.0)
