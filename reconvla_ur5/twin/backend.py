"""In-process ur_rtde-shaped interfaces onto a ``Twin``: control, receive, dashboard, gripper.

They satisfy the Protocols of ``reconvla_ur5.robot.interface`` with ur_rtde's names,
arguments and return semantics: motion commands return ``False`` (never raise) when the
controller refuses them — protective or emergency stop, program not running (after a
stop, ``stopScript``, a watchdog timeout or ``disconnect``), a motion interrupted by a
stop. Malformed arguments (wrong length, NaN/inf, speeds outside ur_rtde's ranges) raise
``ValueError`` as ur_rtde's range checks do. Blocking calls let the twin's clock run
(``Twin`` docstring): in the sim clock a blocking ``moveL`` steps physics until done.

Recovery after a protective stop, as on the arm::

    twin.dashboard.unlockProtectiveStop(); twin.control.reuploadScript()

after an emergency stop: ``twin.release_emergency_stop()``, ``dashboard.closeSafetyPopup()``,
``powerOn()``, ``brakeRelease()``, ``control.reuploadScript()``.

``getAsyncOperationProgress()`` is ur_rtde's: < 0 when no asynchronous move runs, else 0;
``Twin`` users may read ``control.motion_progress()`` (fraction in [0, 1]) as well.
The dashboard and both RTDE interfaces start connected (their constructors connect).

Control: moveJ, moveL, servoL, servoJ, speedL, speedJ, stopL, stopJ, servoStop, speedStop,
initPeriod, waitPeriod, isProgramRunning, isConnected, disconnect, reconnect,
triggerProtectiveStop, setWatchdog, kickWatchdog, stopScript, reuploadScript, teachMode,
endTeachMode (motion commands return False in teach mode), setTcp,
getTCPOffset, getForwardKinematics, getInverseKinematics(HasSolution),
getAsyncOperationProgress, isSteady. Receive: getActual/Target TCPPose, Q, Qd, getActualTCPSpeed,
getActualTCPForce, getTimestamp, isProtectiveStopped, isEmergencyStopped, getSafetyMode,
getRobotMode, getRuntimeState, getSafetyStatusBits, getRobotStatus, getSpeedScaling.
Dashboard: connect, powerOn/Off, brakeRelease, unlockProtectiveStop, closeSafetyPopup,
safetystatus, robotmode, play, stop, polyscopeVersion, isInRemoteControl. Gripper:
activate, is_active, move, get_current_position, object_detected, move_and_wait_for_pos,
opening_m, is_moving. A moveJ/moveL commanded while the arm moves first decelerates (at the
new move's acceleration), then runs from rest: no blending. Not modelled: the dashboard's
5 s wait before a protective stop may be unlocked (``twin.server``'s dashboard adds it).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Sequence

import numpy as np

from reconvla_ur5.robot import interface as ur
from reconvla_ur5.robot import ur5
from reconvla_ur5.twin import constants as C
from reconvla_ur5.twin.controller import (JointMove, JointSpeed, LinearMove, Servo, Speed, mat_to_pose, pose_to_mat,
                                         rotvec_to_quat, validate_range, validate_vector)

if TYPE_CHECKING:
    from reconvla_ur5.twin.twin import Twin

# ur_rtde's argument ranges (rtde_control_interface.h).
JOINT_VELOCITY_MAX = 3.14
JOINT_ACCELERATION_MAX = 40.0
TOOL_VELOCITY_MAX = 3.0
TOOL_ACCELERATION_MAX = 150.0

_MOVE_TIMEOUT_S = 300.0  # ur_rtde's wait for a non-realtime command
_SETTLE_TIMEOUT_S = 1.0


class TwinRTDEControl:
    """ur_rtde ``RTDEControlInterface`` on the twin. ``frequency`` = the twin's control rate."""

    def __init__(self, twin: "Twin"):
        self._twin = twin
        self._ctl = twin.controller
        self._connected = True
        self.frequency = twin.control_rate_hz

    # --- helpers ---------------------------------------------------------------------
    def _ready(self) -> bool:
        return self._connected and self._ctl.can_move()

    def _may_move(self) -> bool:
        """Motion commands: ready, and not in teach mode (URScript's teach_mode: the robot then
        follows no trajectory; the twin refuses them)."""
        return self._ready() and not self._ctl.teaching

    def _wait_motion(self, timeout_s: float = _MOVE_TIMEOUT_S) -> bool:
        """Block until the motion ends and the arm settles; True when nothing stopped it."""
        ctl = self._ctl
        self._twin.wait_for(lambda: not ctl.can_move() or not ctl.motion_active(), timeout_s)
        self._twin.wait_for(lambda: not ctl.can_move() or ctl.settled(), _SETTLE_TIMEOUT_S)
        return self._ready() and not ctl.motion_active()

    def _start_move(self, make_move, kind: str, stop_duration_s: float, asynchronous: bool) -> bool:
        self._ctl.start_move(make_move, kind, stop_duration_s)
        return True if asynchronous else self._wait_motion()

    # --- motion ------------------------------------------------------------------------
    def moveJ(self, q: Sequence[float], speed: float = 1.05, acceleration: float = 1.4,
              asynchronous: bool = False) -> bool:
        """Joint-space move with a trapezoidal profile (rad/s, rad/s²)."""
        q = validate_vector(q, 6, "moveJ q")
        validate_range(speed, 1e-6, JOINT_VELOCITY_MAX, "moveJ speed")
        validate_range(acceleration, 1e-6, JOINT_ACCELERATION_MAX, "moveJ acceleration")
        with self._twin.lock:
            if not self._may_move():
                return False
            return self._start_move(lambda ctl, q0: JointMove(q0, q, speed, acceleration), "moveJ",
                                    self._ctl.stop_duration_joint(acceleration), asynchronous)

    def moveL(self, pose: Sequence[float], speed: float = 0.25, acceleration: float = 1.2,
              asynchronous: bool = False) -> bool:
        """Straight TCP line to ``pose`` (base frame) with a trapezoidal profile (m/s, m/s²).
        An unreachable target is a protective stop (returns False)."""
        pose = validate_vector(pose, 6, "moveL pose")
        validate_range(speed, 1e-6, TOOL_VELOCITY_MAX, "moveL speed")
        validate_range(acceleration, 1e-6, TOOL_ACCELERATION_MAX, "moveL acceleration")
        with self._twin.lock:
            if not self._may_move():
                return False
            ctl = self._ctl
            p1, r1 = pose_to_mat(pose)
            _, reachable = ctl.kin.ik(p1, r1, ctl.q_ref, max_iter=300)
            if not reachable:
                ctl.protective_stop("moveL: target pose out of reach")
                return False

            def plan(ctl, q0):
                return LinearMove(*ctl.kin.tcp(q0), p1, r1, speed, acceleration)

            return self._start_move(plan, "moveL", ctl.stop_duration_tcp(acceleration), asynchronous)

    def servoL(self, pose: Sequence[float], speed: float, acceleration: float, time: float,
               lookahead_time: float, gain: float) -> bool:
        """Stream a TCP target (call once per period). ``time``: horizon over which the step
        to this target is interpolated (normally the period); ``lookahead_time`` and ``gain``
        set the follow filter (controller docstring). Returns at once, as ur_rtde's does;
        ``speed``/``acceleration`` are unused, as in UR's servoj."""
        pose = validate_vector(pose, 6, "servoL pose")
        validate_range(time, 0.0, 10.0, "servoL time")
        validate_range(lookahead_time, *ur.SERVO_LOOKAHEAD_RANGE, "servoL lookahead_time")
        validate_range(gain, *ur.SERVO_GAIN_RANGE, "servoL gain")
        with self._twin.lock:
            if not self._may_move():
                return False
            ctl = self._ctl
            servo = ctl.motion if isinstance(ctl.motion, Servo) else Servo(ctl.q_ref)
            values = pose.tolist()
            key = (ctl.kin.tcp_version, *values)
            if ctl.precise:
                p1, r1 = pose_to_mat(pose)
                q_goal, reachable = ctl.kin.ik(p1, r1, servo.q_goal, max_iter=100, tol_scale=10.0)  # 1 µm
            elif key == servo.pose_goal:
                # The same target again (a held pose): the IK seeded with its own solution
                # stops at the first check and returns that solution.
                q_goal, reachable = servo.q_goal, True
            else:
                # One IK per target, seeded by extrapolating the last goals (Servo.ik_seed).
                q_goal, reachable = ctl.kin.ik_quat(values[:3], rotvec_to_quat(values[3:]), servo.ik_seed(),
                                                    max_iter=100, tol_scale=10.0, jac_cache=servo.jac_cache)  # 1 µm
            if not reachable:
                ctl.protective_stop("servoL: target pose out of reach")
                return False
            servo.retarget(q_goal, time, lookahead_time, gain)
            servo.pose_goal = key
            ctl.start(servo)
            return True

    def servoJ(self, q: Sequence[float], speed: float, acceleration: float, time: float,
               lookahead_time: float, gain: float) -> bool:
        """servoL's joint-space twin: stream joint targets (rad), same filter and timing."""
        q = validate_vector(q, 6, "servoJ q")
        validate_range(time, 0.0, 10.0, "servoJ time")
        validate_range(lookahead_time, *ur.SERVO_LOOKAHEAD_RANGE, "servoJ lookahead_time")
        validate_range(gain, *ur.SERVO_GAIN_RANGE, "servoJ gain")
        with self._twin.lock:
            if not self._may_move():
                return False
            ctl = self._ctl
            servo = ctl.motion if isinstance(ctl.motion, Servo) else Servo(ctl.q_ref)
            servo.retarget(q, time, lookahead_time, gain)
            ctl.start(servo)
            return True

    def speedJ(self, qd: Sequence[float], acceleration: float = 0.5, time: float = 0.0) -> bool:
        """Joint velocities (rad/s); ``time`` as for speedL."""
        qd = validate_vector(qd, 6, "speedJ qd")
        validate_range(float(np.abs(qd).max()), 0.0, JOINT_VELOCITY_MAX, "speedJ |qd|")
        validate_range(acceleration, 1e-6, JOINT_ACCELERATION_MAX, "speedJ acceleration")
        validate_range(time, 0.0, 1e6, "speedJ time")
        with self._twin.lock:
            if not self._may_move():
                return False
            ctl = self._ctl
            speed = ctl.motion if isinstance(ctl.motion, JointSpeed) else JointSpeed(ctl.qd_ref)
            speed.retarget(qd, acceleration, time)
            ctl.start(speed)
            return True

    def speedL(self, xd: Sequence[float], acceleration: float = 0.25, time: float = 0.0) -> bool:
        """TCP twist ``[vx, vy, vz, wx, wy, wz]`` (base frame, m/s and rad/s). ``time`` > 0:
        ramp down after that long; 0: keep going until a stop or a new command."""
        xd = validate_vector(xd, 6, "speedL xd")
        validate_range(float(np.linalg.norm(xd[:3])), 0.0, TOOL_VELOCITY_MAX, "speedL |v|")
        validate_range(acceleration, 1e-6, TOOL_ACCELERATION_MAX, "speedL acceleration")
        validate_range(time, 0.0, 1e6, "speedL time")
        with self._twin.lock:
            if not self._may_move():
                return False
            ctl = self._ctl
            speed = ctl.motion if isinstance(ctl.motion, Speed) else Speed(self._target_twist())
            speed.retarget(xd, acceleration, time)
            ctl.start(speed)
            return True

    def _target_twist(self) -> np.ndarray:
        _, _, jac = self._ctl.kin.jacobian(self._ctl.q_ref)
        return jac @ self._ctl.qd_ref

    def _stop(self, duration_s: float, asynchronous: bool) -> bool:
        if not (self._connected and self._ctl.program_running):
            return False
        self._ctl.stop(duration_s)
        if not asynchronous:
            self._twin.wait_for(lambda: not self._ctl.motion_active(), duration_s + 1.0)
        return True

    def stopL(self, a: float = 10.0, asynchronous: bool = False) -> bool:
        """Decelerate the TCP at ``a`` m/s² to a stop."""
        validate_range(a, 1e-6, TOOL_ACCELERATION_MAX, "stopL a")
        with self._twin.lock:
            return self._stop(self._ctl.stop_duration_tcp(a), asynchronous)

    def stopJ(self, a: float = 2.0, asynchronous: bool = False) -> bool:
        """Decelerate the joints at ``a`` rad/s² (the fastest joint) to a stop."""
        validate_range(a, 1e-6, JOINT_ACCELERATION_MAX, "stopJ a")
        with self._twin.lock:
            return self._stop(self._ctl.stop_duration_joint(a), asynchronous)

    def servoStop(self, a: float = 10.0) -> bool:
        return self.stopL(a)

    def speedStop(self, a: float = 10.0) -> bool:
        return self.stopL(a)

    # --- teach mode (freedrive) -----------------------------------------------------------
    def teachMode(self) -> bool:
        """Freedrive: any motion ends and the arm yields to what pushes it
        (``Twin.apply_external_wrench``, contacts), gravity compensated and damped, until
        ``endTeachMode``, a protective or emergency stop or the program's end. Motion commands
        return False meanwhile; the safety checks still apply."""
        with self._twin.lock:
            if not self._ready():
                return False
            self._ctl.start_teach()
            return True

    def endTeachMode(self) -> bool:
        """Leave freedrive: the arm holds where it is. True when not in teach mode too (URScript's
        end_teach_mode is harmless then); False when the program does not run."""
        with self._twin.lock:
            if not (self._connected and self._ctl.program_running):
                return False
            self._ctl.end_teach()
            return True

    # --- periods, status, program --------------------------------------------------------
    def initPeriod(self) -> float:
        """The start of a control period: the twin's clock reading (s)."""
        return self._twin.sim_time_s

    def waitPeriod(self, t_cycle_start: float) -> None:
        """Let the twin's clock run to ``t_cycle_start + 1/frequency``."""
        self._twin.wait_until(float(t_cycle_start) + 1.0 / self.frequency)

    def isProgramRunning(self) -> bool:
        with self._twin.lock:
            return self._connected and self._ctl.program_running

    def isConnected(self) -> bool:
        return self._connected

    def disconnect(self) -> None:
        """Close the connection; the control script stops (the arm decelerates)."""
        with self._twin.lock:
            self._connected = False
            self._ctl.halt_program("control interface disconnected", self._ctl.stop_duration_joint(4.0))

    def reconnect(self) -> bool:
        """Reconnect and upload the control script again."""
        with self._twin.lock:
            self._connected = True
            return self.reuploadScript()

    def triggerProtectiveStop(self) -> bool:
        with self._twin.lock:
            if not self._connected:
                return False
            self._ctl.protective_stop("triggerProtectiveStop")
            return True

    def setWatchdog(self, min_frequency: float = 10.0) -> bool:
        """Stop the program when ``kickWatchdog`` is not called within ``1/min_frequency`` s."""
        validate_range(min_frequency, 1e-3, 1e4, "setWatchdog min_frequency")
        with self._twin.lock:
            if not self._ready():
                return False
            self._ctl.watchdog_period_s = 1.0 / min_frequency
            self._ctl.watchdog_last_kick_s = self._twin.sim_time_s
            return True

    def kickWatchdog(self) -> bool:
        with self._twin.lock:
            if not self._ready():
                return False
            self._ctl.watchdog_last_kick_s = self._twin.sim_time_s
            return True

    def stopScript(self) -> None:
        with self._twin.lock:
            self._ctl.halt_program("stopScript", self._ctl.stop_duration_joint(4.0))

    def reuploadScript(self) -> bool:
        """Start the control script again; False while a safety stop or power-off persists."""
        with self._twin.lock:
            ctl = self._ctl
            if not (self._connected and ctl.safety_mode == ur.SAFETY_MODE_NORMAL
                    and ctl.robot_mode == ur.ROBOT_MODE_RUNNING):
                return False
            ctl.hold_here()   # a fresh script: no motion, not in teach mode
            ctl.watchdog_period_s = 0.0
            ctl.program_running = True
            ctl.stop_reason = ""
            return True

    # --- TCP and kinematics ------------------------------------------------------------
    def setTcp(self, tcp_offset: Sequence[float]) -> bool:
        """The TCP as ``[x, y, z, rx, ry, rz]`` in the flange (tool0) frame."""
        pos, rot = pose_to_mat(validate_vector(tcp_offset, 6, "setTcp tcp_offset"))
        with self._twin.lock:
            if not self._connected:
                return False
            self._ctl.kin.set_tcp(pos, rot)
            return True

    def getTCPOffset(self) -> list[float]:
        with self._twin.lock:
            return mat_to_pose(self._ctl.kin.tcp_pos_tool0, self._ctl.kin.tcp_rot_tool0)

    def getForwardKinematics(self, q: Sequence[float] | None = None,
                             tcp_offset: Sequence[float] | None = None) -> list[float]:
        """TCP pose (base frame) at ``q`` (default: the actual joints) with the active or given TCP."""
        with self._twin.lock:
            kin = self._ctl.kin
            q = self._ctl.q_actual() if q is None or len(q) == 0 else validate_vector(q, 6, "getForwardKinematics q")
            p0, r0 = kin.tool0(q)
            if tcp_offset is None or len(tcp_offset) == 0:
                tp, tr = kin.tcp_pos_tool0, kin.tcp_rot_tool0
            else:
                tp, tr = pose_to_mat(validate_vector(tcp_offset, 6, "getForwardKinematics tcp_offset"))
            return mat_to_pose(p0 + r0 @ tp, r0 @ tr)

    def getInverseKinematics(self, x: Sequence[float], qnear: Sequence[float] | None = None,
                             max_position_error: float = 1e-10, max_orientation_error: float = 1e-10) -> list[float]:
        """Joints reaching TCP pose ``x`` nearest ``qnear`` (default: actual); [] when unreachable."""
        p, r = pose_to_mat(validate_vector(x, 6, "getInverseKinematics x"))
        with self._twin.lock:
            seed = self._ctl.q_actual() if qnear is None or len(qnear) == 0 else validate_vector(qnear, 6, "qnear")
            q, ok = self._ctl.kin.ik(p, r, seed, max_iter=300)
            return [float(v) for v in q] if ok else []

    def getInverseKinematicsHasSolution(self, x: Sequence[float], qnear: Sequence[float] | None = None,
                                        max_position_error: float = 1e-10,
                                        max_orientation_error: float = 1e-10) -> bool:
        return len(self.getInverseKinematics(x, qnear, max_position_error, max_orientation_error)) == 6

    def getAsyncOperationProgress(self) -> int:
        with self._twin.lock:
            return 0 if self._ctl.motion_active() else -1

    def motion_progress(self) -> float | None:
        """Fraction of the current moveJ/moveL done (None when no such move runs). Twin only."""
        with self._twin.lock:
            motion = self._ctl.motion
            return motion.progress if motion is not None and motion.kind in ("moveJ", "moveL") else None

    def isSteady(self) -> bool:
        """No motion commanded and the joints at rest."""
        with self._twin.lock:
            return self._ctl.settled()


class TwinRTDEReceive:
    """ur_rtde ``RTDEReceiveInterface`` on the twin (state read at the instant of the call)."""

    def __init__(self, twin: "Twin"):
        self._twin = twin
        self._ctl = twin.controller
        self._connected = True

    def _tcp_pose(self, q) -> list[float]:
        return mat_to_pose(*self._ctl.kin.tcp(q))

    def getActualTCPPose(self) -> list[float]:
        """TCP pose ``[x, y, z, rx, ry, rz]`` in the base frame (m, rad)."""
        with self._twin.lock:
            return self._tcp_pose(self._ctl.q_actual())

    def getTargetTCPPose(self) -> list[float]:
        with self._twin.lock:
            return self._tcp_pose(self._ctl.q_ref)

    def getActualQ(self) -> list[float]:
        with self._twin.lock:
            return [float(v) for v in self._ctl.q_actual()]

    def getTargetQ(self) -> list[float]:
        with self._twin.lock:
            return [float(v) for v in self._ctl.q_ref]

    def getActualQd(self) -> list[float]:
        with self._twin.lock:
            return [float(v) for v in self._ctl.qd_actual()]

    def getTargetQd(self) -> list[float]:
        with self._twin.lock:
            return [float(v) for v in self._ctl.qd_ref]

    def getActualTCPSpeed(self) -> list[float]:
        """TCP twist ``[vx, vy, vz, wx, wy, wz]`` in the base frame (m/s, rad/s)."""
        with self._twin.lock:
            _, _, jac = self._ctl.kin.jacobian(self._ctl.q_actual())
            return [float(v) for v in jac @ self._ctl.qd_actual()]

    def getActualTCPForce(self) -> list[float]:
        """The contact wrench on the gripper ``[fx, fy, fz, tx, ty, tz]`` (N, N·m; base frame,
        torque about the TCP), low-pass filtered as the force limit sees it."""
        with self._twin.lock:
            p_tcp, _ = self._ctl.kin.tcp(self._ctl.q_actual())
            return [float(v) for v in self._ctl.gripper_wrench(p_tcp)]

    def getTimestamp(self) -> float:
        return self._twin.sim_time_s

    def isProtectiveStopped(self) -> bool:
        return self._ctl.safety_mode == ur.SAFETY_MODE_PROTECTIVE_STOP

    def isEmergencyStopped(self) -> bool:
        return self._ctl.safety_mode == ur.SAFETY_MODE_ROBOT_EMERGENCY_STOP

    def getSafetyMode(self) -> int:
        return int(self._ctl.safety_mode)

    def getRobotMode(self) -> int:
        return int(self._ctl.robot_mode)

    def getRuntimeState(self) -> int:
        return ur.RUNTIME_STATE_PLAYING if self._ctl.program_running else ur.RUNTIME_STATE_STOPPED

    def getSafetyStatusBits(self) -> int:
        """UR's safety_status_bits: 0 normal, 2 protective stop, 6/7 robot emergency stop, 10 stopped by safety."""
        mode = self._ctl.safety_mode
        if mode == ur.SAFETY_MODE_PROTECTIVE_STOP:
            return (1 << 2) | (1 << 10)
        if mode == ur.SAFETY_MODE_ROBOT_EMERGENCY_STOP:
            return (1 << 6) | (1 << 7) | (1 << 10)
        return 1

    def getRobotStatus(self) -> int:
        """UR's robot_status_bits: 0 power on, 1 program running."""
        powered = self._ctl.robot_mode != ur.ROBOT_MODE_POWER_OFF
        return int(powered) | (int(self._ctl.program_running) << 1)

    def getSpeedScaling(self) -> float:
        return 1.0

    def isConnected(self) -> bool:
        return self._connected

    def disconnect(self) -> None:
        self._connected = False

    def reconnect(self) -> bool:
        self._connected = True
        return True


class TwinDashboard:
    """ur_rtde ``DashboardClient`` on the twin. Replies are the controller's strings."""

    def __init__(self, twin: "Twin"):
        self._twin = twin
        self._ctl = twin.controller
        self._connected = True

    def _check(self) -> None:
        if not self._connected:
            raise RuntimeError("DashboardClient: not connected (call connect())")

    def connect(self, timeout_ms: int = 2000) -> None:
        self._connected = True

    def isConnected(self) -> bool:
        return self._connected

    def disconnect(self) -> None:
        self._connected = False

    def powerOn(self) -> None:
        """POWER_OFF → IDLE (not while the emergency stop is pressed)."""
        self._check()
        with self._twin.lock:
            if self._ctl.robot_mode == ur.ROBOT_MODE_POWER_OFF and not self._ctl.estop_pressed:
                self._ctl.robot_mode = ur.ROBOT_MODE_IDLE

    def powerOff(self) -> None:
        self._check()
        with self._twin.lock:
            self._ctl.halt_program("powerOff")
            self._ctl.motion = None
            self._ctl.robot_mode = ur.ROBOT_MODE_POWER_OFF

    def brakeRelease(self) -> None:
        """IDLE → RUNNING."""
        self._check()
        with self._twin.lock:
            if self._ctl.robot_mode == ur.ROBOT_MODE_IDLE:
                self._ctl.robot_mode = ur.ROBOT_MODE_RUNNING

    def unlockProtectiveStop(self) -> None:
        self._check()
        with self._twin.lock:
            if self._ctl.safety_mode == ur.SAFETY_MODE_PROTECTIVE_STOP:
                self._ctl.safety_mode = ur.SAFETY_MODE_NORMAL
                self._ctl.clear_force_filter()

    def closeSafetyPopup(self) -> None:
        """Acknowledge: after a released emergency stop the safety mode returns to NORMAL."""
        self._check()
        with self._twin.lock:
            if self._ctl.safety_mode == ur.SAFETY_MODE_ROBOT_EMERGENCY_STOP and not self._ctl.estop_pressed:
                self._ctl.safety_mode = ur.SAFETY_MODE_NORMAL

    def safetystatus(self) -> str:
        self._check()
        return "Safetystatus: " + ur.SAFETY_MODE_NAMES.get(self._ctl.safety_mode, str(self._ctl.safety_mode))

    def robotmode(self) -> str:
        self._check()
        return "Robotmode: " + ur.ROBOT_MODE_NAMES.get(self._ctl.robot_mode, str(self._ctl.robot_mode))

    def play(self) -> None:
        """Start the program again (like ``reuploadScript``) when the arm may move; a running
        program is left alone."""
        self._check()
        with self._twin.lock:
            if not self._ctl.program_running:
                self._twin.control.reuploadScript()

    def stop(self) -> None:
        self._check()
        with self._twin.lock:
            self._ctl.halt_program("dashboard stop", self._ctl.stop_duration_joint(4.0))

    def polyscopeVersion(self) -> str:
        self._check()
        return C.POLYSCOPE_VERSION_TEXT["cb" if self._twin.control_rate_hz == ur5.CONTROL_RATE_HZ["cb"] else "e"]

    def isInRemoteControl(self) -> bool:
        self._check()
        return True


class TwinGripper:
    """A Robotiq 2F-85 as its URCap socket driver exposes it: positions 0 (open, 85 mm) .. 255
    (closed), speed and force 0..255 (``constants.GRIPPER_SPEED_MPS`` / ``GRIPPER_FORCE_N``).
    ``move`` returns at once; the fingers travel on the twin's clock."""

    def __init__(self, twin: "Twin"):
        self._twin = twin
        self._ctl = twin.controller
        self._active = False

    def activate(self) -> None:
        self._active = True

    def is_active(self) -> bool:
        return self._active

    def move(self, position: int, speed: int = 255, force: int = 100) -> bool:
        """Command a position; False before ``activate``. Values are clipped to 0..255."""
        values = validate_vector([position, speed, force], 3, "gripper move (position, speed, force)")
        if not self._active:
            return False
        pos, spd, frc = (float(np.clip(round(v), 0, 255)) for v in values)
        lo_v, hi_v = C.GRIPPER_SPEED_MPS
        lo_f, hi_f = C.GRIPPER_FORCE_N
        with self._twin.lock:
            self._ctl.grip_goal_m = C.GRIPPER_STROKE_M * (1.0 - pos / 255.0)
            self._ctl.grip_speed_mps = lo_v + (hi_v - lo_v) * spd / 255.0
            self._ctl.grip_force_n = lo_f + (hi_f - lo_f) * frc / 255.0
        return True

    def get_current_position(self) -> int:
        with self._twin.lock:
            opening = self._ctl.grip_opening_m()
        return int(np.clip(round(255.0 * (1.0 - opening / C.GRIPPER_STROKE_M)), 0, 255))

    def opening_m(self) -> float:
        """Distance between the finger pads (m). Twin only."""
        with self._twin.lock:
            return self._ctl.grip_opening_m()

    def _at_rest(self) -> bool:
        ctl = self._ctl
        return abs(ctl.grip_ref_m - ctl.grip_goal_m) < 1e-9 and ctl.grip_speed_now() < 2e-3

    def is_moving(self) -> bool:
        with self._twin.lock:
            return not self._at_rest()

    def object_detected(self) -> bool:
        """The fingers stopped short of the commanded position (Robotiq gOBJ 1 or 2)."""
        with self._twin.lock:
            return self._at_rest() and abs(self._ctl.grip_opening_m() - self._ctl.grip_goal_m) > 0.004

    def move_and_wait_for_pos(self, position: int, speed: int = 255, force: int = 100,
                              timeout_s: float = 5.0) -> tuple[int, bool]:
        """Move and let the twin's clock run until the fingers stop; (position, object detected)."""
        if not self.move(position, speed, force):
            return self.get_current_position(), False
        self._twin.sleep(0.02)  # the fingers need a few steps to start moving
        self._twin.wait_for(self._at_rest, timeout_s)
        return self.get_current_position(), self.object_detected()
