"""The arm as the control loop and the operator panel see it: read the state, send an action,
halt, close; the controller's status and the protective-stop unlock.

Wraps any backend with ur_rtde's shape (``.control``, ``.receive``, ``.dashboard``,
``.gripper``: the MuJoCo twin or :mod:`reconvla_ur5.robot.ur_rtde_backend`). LeRobot-style,
the safety clamps live here and :meth:`Arm.send_action` returns what was actually sent.

Every ur_rtde return value is checked: a ``False`` raises :class:`RobotFault` with the reason
and the controller's safety/runtime state, and the caller ends the episode through
:meth:`Arm.close` (``servoStop()`` then ``stopScript()``, ur_rtde's fixed-rate loop idiom).
A lost connection to the controller is a :class:`RobotFault` at the next :meth:`Arm.read` (or
:meth:`Arm.keepalive`, while an operator decides), and :meth:`Arm.close` then sends nothing
(ur_rtde would wait for an answer that cannot come).
After :meth:`Arm.halt` no motion command is sent until :meth:`Arm.resume`. In teach mode
(:meth:`Arm.teach_mode`, freedrive: an operator moves the arm by hand) none is sent either,
until :meth:`Arm.end_teach_mode`; :meth:`Arm.halt` and :meth:`Arm.close` end it. Every backend
call but :meth:`Arm.status`'s goes through one lock, so a watchdog thread may halt the arm
while the loop is deciding and a panel may unlock it between episodes.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from reconvla_ur5.conventions import ACTION_DIM, target_from_action
from reconvla_ur5.robot import ur5
from reconvla_ur5.robot.interface import SAFETY_MODE_NAMES, Backend
from reconvla_ur5.robot.robotiq import GripperError
from reconvla_ur5.robot.safety import SafetyLayer, SafetyVerdict, UnsafeCommand, check_sendable
from reconvla_ur5.rotations import slerp_rotvec

GRIP_COUNTS = 255  # Robotiq positions 0..255 (0 open); grip in [0, 1] maps to round(255·grip)
CONTROLLER_LOST = "lost the connection to the controller"
GRIPPER_ERRORS = (GripperError, OSError)  # OSError: the URCap socket itself failed
# After a stop that returns no status (ur_rtde's stopL) the TCP counts as at rest below these
# speeds (m/s, rad/s). REPORT_LAG_S: how long the state ur_rtde reports may take to show what
# just happened (a stop, a lost connection): a few RTDE packages.
AT_REST_M_S, AT_REST_RAD_S = 1e-3, 1e-2
REPORT_LAG_S = 0.1


class RobotFault(RuntimeError):
    """The robot refused a command or reported a state that ends the episode."""

    def __init__(self, reason: str, protective_stop: bool = False):
        super().__init__(reason)
        self.reason = reason
        self.protective_stop = protective_stop


@dataclass(frozen=True)
class ServoConfig:
    """The servo stream between decisions.

    ``rate_hz``: 125 on CB-series controllers, 500 on e-series (``ur5.CONTROL_RATE_HZ``).
    ``lookahead_s`` and ``gain`` are servoL's; ``speed``/``acceleration`` are passed as
    ur_rtde requires (servoL ignores them). ``stop_deceleration`` (m/s²) is used by
    servoStop/stopL. ``controller_watchdog_hz`` > 0 arms ur_rtde's ``setWatchdog`` (the
    controller stops the arm when kicks stop arriving). ``grip_deadband`` is the change of the
    grip command (in [0, 1]) below which the gripper is not re-commanded.
    """

    rate_hz: float = ur5.CONTROL_RATE_HZ["cb"]
    lookahead_s: float = 0.1
    gain: float = 300.0
    speed: float = 0.5
    acceleration: float = 0.5
    stop_deceleration: float = 10.0
    controller_watchdog_hz: float = 0.0
    grip_deadband: float = 0.02
    grip_speed: int = 255
    grip_force: int = 100

    def __post_init__(self):
        if not (self.rate_hz > 0 and math.isfinite(self.rate_hz)):
            raise ValueError(f"servo.rate_hz: expected a positive rate (125 CB, 500 e-series), got {self.rate_hz!r}")
        check_sendable([0.3, 0, 0.3, 0, 0, 0], servo=(self.speed, self.acceleration, 1.0 / self.rate_hz,
                                                      self.lookahead_s, self.gain))
        if not 0 < self.stop_deceleration <= 40.0:
            raise ValueError(f"servo.stop_deceleration: expected (0, 40] m/s², got {self.stop_deceleration!r}")
        for name in ("grip_speed", "grip_force"):
            if not (isinstance(getattr(self, name), int) and 0 <= getattr(self, name) <= 255):
                raise ValueError(f"servo.{name}: expected an integer in 0..255, got {getattr(self, name)!r}")
        if not 0 <= self.controller_watchdog_hz <= 1000:
            raise ValueError(f"servo.controller_watchdog_hz: expected 0 (off) .. 1000, got {self.controller_watchdog_hz!r}")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


def ticks_for_step(step: int, decision_dt_s: float, rate_hz: float) -> int:
    """Servo periods of executed action ``step``: the running count is ``floor(n·dt·rate)``,
    so a 10 Hz decision at 125 Hz alternates 12 and 13 ticks and keeps 0.1 s on average."""
    per = decision_dt_s * rate_hz
    return max(1, math.floor((step + 1) * per + 1e-9) - math.floor(step * per + 1e-9))


@dataclass(frozen=True)
class RobotState:
    """One reading of the controller: TCP pose (base frame, m / rotation vector rad), joints
    (rad), gripper position in [0, 1] (0 open, 1 closed), the controller timestamp (s) and its
    status."""

    tcp_pose_base: np.ndarray
    q: np.ndarray
    grip: float
    timestamp_s: float
    safety_mode: int
    runtime_state: int
    protective_stopped: bool
    emergency_stopped: bool

    def to_json(self) -> dict:
        return {"tcp_pose_base": self.tcp_pose_base.tolist(), "q": self.q.tolist(), "grip": self.grip,
                "timestamp_s": self.timestamp_s, "safety_mode": self.safety_mode,
                "runtime_state": self.runtime_state, "protective_stopped": self.protective_stopped,
                "emergency_stopped": self.emergency_stopped}


@dataclass(frozen=True)
class ArmStatus:
    """The controller's modes as an operator reads them: robot mode and safety mode (ur_rtde's
    codes, :mod:`reconvla_ur5.robot.interface`) and whether it is protective-stopped."""

    robot_mode: int
    safety_mode: int
    protective_stopped: bool


@dataclass(frozen=True)
class Sent:
    """What :meth:`Arm.send_action` / :meth:`Arm.hold` actually did.

    ``target_pose`` is the last servoL pose sent (``None`` when nothing was sent),
    ``grip_command`` the gripper count sent this call (``None`` when unchanged), ``ticks`` the
    servo periods streamed and ``tick_periods_s`` their wall-clock lengths (for jitter).
    """

    verdict: SafetyVerdict | None
    target_pose: np.ndarray | None
    grip_command: int | None
    ticks: int
    tick_periods_s: np.ndarray
    safety_s: float = 0.0

    def to_json(self) -> dict:
        p = self.tick_periods_s
        return {"target_pose": None if self.target_pose is None else self.target_pose.tolist(),
                "grip_command": self.grip_command, "ticks": self.ticks,
                "tick_period_max_ms": float(p.max() * 1e3) if p.size else None}


class Arm:
    """A backend plus the safety layer, driven at the servo rate."""

    def __init__(self, backend: Backend, safety: SafetyLayer, servo: ServoConfig):
        self.backend = backend
        self.control, self.receive, self.gripper = backend.control, backend.receive, backend.gripper
        self.safety, self.servo = safety, servo
        self.lock = threading.RLock()
        self.halted = False
        # Set from another thread (an operator's halt): the stream stops at its next tick.
        self._interrupt = threading.Event()
        self._last_target: np.ndarray | None = None
        self._last_grip: int | None = None
        self._watchdog_armed = False
        self.teaching = False   # teach mode (freedrive) is on, as far as this arm commanded it

    # -- checks ----------------------------------------------------------------------------
    def _diagnostics(self) -> str:
        if not self._connected():
            return CONTROLLER_LOST
        try:
            mode = self.receive.getSafetyMode()
            return (f"safety_mode={mode} ({SAFETY_MODE_NAMES.get(mode, 'unknown')}) "
                    f"runtime_state={self.receive.getRuntimeState()} protective_stopped={self.receive.isProtectiveStopped()}")
        except Exception as err:  # the status is diagnostic only; the fault is already known
            return f"status unavailable ({err})"

    def _connected(self) -> bool:
        return bool(self.control.isConnected() and self.receive.isConnected())

    def _gripper_fault(self, err: Exception) -> RobotFault:
        """A failed gripper call. Its socket is the controller's: when the controller is gone,
        ur_rtde reports the lost connection too, soon after."""
        deadline = time.monotonic() + REPORT_LAG_S
        while self._connected() and time.monotonic() < deadline:
            time.sleep(0.005)
        return RobotFault(f"gripper: {err}" + ("" if self._connected() else f" ({CONTROLLER_LOST})"))

    def _check(self, ok, call: str) -> None:
        if ok is not True:
            stopped = bool(self.receive.isProtectiveStopped())
            raise RobotFault(f"{call} returned {ok!r} ({self._diagnostics()})", protective_stop=stopped)

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> None:
        """Make sure the controller runs our program and the gripper is active (the controller
        watchdog, when configured, is armed with the first motion)."""
        with self.lock:
            if self.receive.isProtectiveStopped():
                raise RobotFault("the robot is protective-stopped; clear it on the pendant first",
                                 protective_stop=True)
            if not self.control.isProgramRunning():
                self._check(self.control.reuploadScript(), "reuploadScript()")
            try:
                if not self.gripper.is_active():
                    self.gripper.activate()
            except GRIPPER_ERRORS as err:
                raise self._gripper_fault(err) from err
            self._watchdog_armed = False
            self.halted = False
            self._interrupt.clear()
            self._last_target = None
            self._last_grip = None

    def close(self) -> str | None:
        """ur_rtde's ending: ``servoStop()`` then ``stopScript()`` (in teach mode ``endTeachMode()``
        first: a session that ends or crashes never leaves the arm limp); returns the problems, if any."""
        with self.lock:
            teaching, self.teaching = self.teaching, False
            if not self._connected():
                return "servoStop()/stopScript() not sent: no connection to the controller"
            problems = []
            try:
                if teaching and self.control.endTeachMode() is not True:
                    problems.append(f"endTeachMode() refused at close ({self._diagnostics()})")
                if self.control.servoStop(self.servo.stop_deceleration) is not True:
                    problems.append(f"servoStop() refused at close ({self._diagnostics()})")
            finally:
                self.control.stopScript()
            return "; ".join(problems) or None

    # -- teach mode (freedrive) ---------------------------------------------------------
    def teach_mode(self) -> None:
        """Freedrive: the controller lets an operator move the arm by hand (gravity compensated,
        damped) until :meth:`end_teach_mode`, :meth:`halt`, :meth:`close`, a protective stop or the
        program's end. Motion commands are refused meanwhile; the gripper still obeys. With
        ``servo.controller_watchdog_hz`` the controller watchdog is armed here: call
        :meth:`keepalive` at that rate, so that a recorder that dies ends teach mode (the program
        stops). :class:`RobotFault` when the controller refuses (e.g. its program is not running:
        :meth:`start` first)."""
        with self.lock:
            self._arm_watchdog()
            self._check(self.control.teachMode(), "teachMode()")
            self.teaching = True

    def end_teach_mode(self) -> None:
        """Leave freedrive: the arm holds where the hand left it, and the next servo stream starts
        from there. :class:`RobotFault` when the controller refuses (teach mode is over then too:
        its program has stopped)."""
        with self.lock:
            self.teaching = False
            self._last_target = None
            self._check(self.control.endTeachMode(), "endTeachMode()")

    def _arm_watchdog(self) -> None:
        """Arm the controller watchdog when configured, once per start (with the first motion or
        teach mode, not at start: the first decision, model warm-up, may take longer)."""
        if self.servo.controller_watchdog_hz > 0 and not self._watchdog_armed:
            self._check(self.control.setWatchdog(self.servo.controller_watchdog_hz), "setWatchdog()")
            self._watchdog_armed = True

    # -- reading ---------------------------------------------------------------------------
    def read(self) -> RobotState:
        """The controller's current state; :class:`RobotFault` if it is not finite or the
        connection to the controller is lost (the getters would repeat the last state)."""
        with self.lock:
            if not self._connected():
                raise RobotFault(CONTROLLER_LOST)
            tcp = np.asarray(self.receive.getActualTCPPose(), dtype=float)
            q = np.asarray(self.receive.getActualQ(), dtype=float)
            try:
                grip = self.gripper.get_current_position() / GRIP_COUNTS
            except GRIPPER_ERRORS as err:
                raise self._gripper_fault(err) from err
            state = RobotState(tcp, q, float(grip), float(self.receive.getTimestamp()),
                               int(self.receive.getSafetyMode()), int(self.receive.getRuntimeState()),
                               bool(self.receive.isProtectiveStopped()), bool(self.receive.isEmergencyStopped()))
        if tcp.shape != (6,) or q.shape != (6,) or not (np.all(np.isfinite(tcp)) and np.all(np.isfinite(q))):
            raise RobotFault(f"receive interface reported a non-finite state: tcp={tcp.tolist()} q={q.tolist()}")
        return state

    def status(self) -> ArmStatus:
        """The controller's robot mode, safety mode and protective stop. Callable from any
        thread without the lock: the receive getters read ur_rtde's state stream (the twin
        locks itself), so a panel polling this never delays a servo period."""
        return ArmStatus(int(self.receive.getRobotMode()), int(self.receive.getSafetyMode()),
                         bool(self.receive.isProtectiveStopped()))

    # -- commanding ------------------------------------------------------------------------
    def _stream(self, start_pose: np.ndarray, target_pose: np.ndarray, ticks: int) -> tuple[np.ndarray, np.ndarray]:
        """servoL from ``start_pose`` to ``target_pose`` over ``ticks`` periods (linear in
        position, slerp in rotation). Each pose passes :func:`check_sendable` first. After
        :meth:`interrupt` the stream ends at its next period with ``servoStop``."""
        cfg = self.servo
        alphas = np.arange(1, ticks + 1) / ticks
        rots = slerp_rotvec(start_pose[3:], target_pose[3:], alphas)
        poses = np.concatenate([start_pose[:3] + alphas[:, None] * (target_pose[:3] - start_pose[:3]), rots], axis=1)
        params = (cfg.speed, cfg.acceleration, cfg.period_s, cfg.lookahead_s, cfg.gain)
        periods = []
        last = time.perf_counter()
        sent = None
        for pose in poses:
            pose = check_sendable(pose, servo=params, envelope=self.safety.config.envelope)
            with self.lock:
                if self.halted:
                    raise RobotFault("motion requested while halted")
                if self.teaching:
                    raise RobotFault("motion requested in teach mode (end_teach_mode first)")
                if self._interrupt.is_set():
                    self._check(self.control.servoStop(self.servo.stop_deceleration), "servoStop() on interrupt")
                    break
                self._arm_watchdog()
                t_cycle = self.control.initPeriod()
                self._check(self.control.servoL(pose.tolist(), *params), "servoL()")
                sent = pose
                if self._watchdog_armed:
                    self._check(self.control.kickWatchdog(), "kickWatchdog()")
                self.control.waitPeriod(t_cycle)
            now = time.perf_counter()
            periods.append(now - last)
            last = now
        self._last_target = sent
        return sent, np.asarray(periods)

    def command_grip(self, grip: float) -> int | None:
        """Move the gripper to ``grip`` in [0, 1] (0 open) unless within the deadband of the
        last command; returns the position count sent, or ``None``."""
        if not (math.isfinite(grip) and 0.0 <= grip <= 1.0):
            raise UnsafeCommand(f"grip: expected a finite command in [0, 1], got {grip!r}")
        count = int(round(GRIP_COUNTS * grip))
        if self._last_grip is not None and abs(count - self._last_grip) <= self.servo.grip_deadband * GRIP_COUNTS:
            return None
        with self.lock:
            if self.halted:
                raise RobotFault("gripper motion requested while halted")
            try:
                ok = self.gripper.move(count, self.servo.grip_speed, self.servo.grip_force)
            except GRIPPER_ERRORS as err:
                raise self._gripper_fault(err) from err
            self._check(ok, "gripper.move()")
        self._last_grip = count
        return count

    def send_action(self, action, state: RobotState, ticks: int) -> Sent:
        """Take a 7-D action at ``state``: safety verdict, gripper, then ``ticks`` servo periods
        toward the (possibly clamped) target. A refused target holds instead."""
        a = np.asarray(action, dtype=float).reshape(-1)
        if a.shape != (ACTION_DIM,) or not np.all(np.isfinite(a)):
            raise UnsafeCommand(f"action: expected {ACTION_DIM} finite numbers, got {a.tolist()}")
        t0 = time.perf_counter()
        target, grip = target_from_action(state.tcp_pose_base, a)
        verdict = self.safety.assess(state.q, state.tcp_pose_base, target)
        safety_s = time.perf_counter() - t0
        if verdict.refused:
            held = self.hold(state, ticks)
            return Sent(verdict, held.target_pose, None, held.ticks, held.tick_periods_s, safety_s)
        check_sendable(verdict.target_pose, grip, envelope=self.safety.config.envelope)
        grip_count = self.command_grip(grip)
        start = self._last_target if self._last_target is not None else state.tcp_pose_base
        sent, periods = self._stream(np.asarray(start, float), verdict.target_pose, ticks)
        return Sent(verdict, sent, grip_count, len(periods), periods, safety_s)

    def hold(self, state: RobotState, ticks: int) -> Sent:
        """Keep the arm where it was last sent (or where it is) for ``ticks`` servo periods."""
        pose = self._last_target if self._last_target is not None else state.tcp_pose_base
        pose = np.asarray(pose, dtype=float)
        sent, periods = self._stream(pose, pose, ticks)
        return Sent(None, sent, None, len(periods), periods)

    def halt(self) -> None:
        """Stop motion and block further motion commands: in teach mode ``endTeachMode`` (the arm
        holds where the hand left it), then ``servoStop``, else ``stopL``. Never a protective
        stop — the controller stays active and waits for the operator."""
        with self.lock:
            self.halted = True
            if self.teaching:
                self.end_teach_mode()
            if self.control.servoStop(self.servo.stop_deceleration) is True:
                return
            ok = self.control.stopL(self.servo.stop_deceleration)
            if ok is None:  # ur_rtde 1.6.5's stopL returns no status: the controller says whether it stopped
                if not self._at_rest():
                    raise RobotFault(f"stopL() after servoStop() refused: the TCP is not reported at rest "
                                     f"({self._diagnostics()})")
                return
            self._check(ok, "stopL() after servoStop() refused")

    def _at_rest(self) -> bool:
        """Whether the controller reports the TCP at rest within :data:`REPORT_LAG_S`."""
        deadline = time.monotonic() + REPORT_LAG_S
        while self._connected():
            v = np.asarray(self.receive.getActualTCPSpeed(), dtype=float)
            if np.linalg.norm(v[:3]) < AT_REST_M_S and np.linalg.norm(v[3:]) < AT_REST_RAD_S:
                return True
            if time.monotonic() > deadline:
                return False
            time.sleep(self.servo.period_s)
        return False

    def interrupt(self) -> None:
        """Stop the servo stream within one period, from any thread (an operator's halt;
        the loop then halts formally at its next step). Cleared by :meth:`resume`."""
        self._interrupt.set()

    def keepalive(self) -> None:
        """Kick the controller watchdog without moving (while the operator decides, or moves the
        arm in teach mode); a lost connection ends the wait as a :class:`RobotFault`."""
        with self.lock:
            if not self._connected():
                raise RobotFault(CONTROLLER_LOST)
            if self._watchdog_armed:
                self._check(self.control.kickWatchdog(), "kickWatchdog()")

    def resume(self) -> None:
        """Allow motion again after :meth:`halt` (the operator's decision)."""
        with self.lock:
            self.halted = False
            self._interrupt.clear()
            self._last_target = None

    def unlock_protective_stop(self) -> None:
        """Clear a protective stop with the dashboard's ``unlockProtectiveStop`` (reconnecting
        the dashboard when its connection dropped). The dashboard returns nothing, so the
        controller is asked afterwards: :class:`RobotFault` if it is still protective-stopped.
        UR refuses an unlock within 5 s of the stop; the caller waits that out."""
        with self.lock:
            dashboard = self.backend.dashboard
            if not dashboard.isConnected():
                dashboard.connect()
            dashboard.unlockProtectiveStop()
            still = bool(self.receive.isProtectiveStopped())
        if still:
            raise RobotFault("the controller is still protective-stopped after unlockProtectiveStop",
                             protective_stop=True)


def make_arm(cfg, backend: Backend) -> Arm:
    """``backend`` behind the kinematics, safety layer and servo stream of ``cfg`` (any
    configuration with ``kinematics``, ``safety`` and ``servo`` sections: a
    ``control.config.LoopConfig``). The one place an arm is put together."""
    from reconvla_ur5.robot.kinematics import Kinematics

    return Arm(backend, SafetyLayer(cfg.safety, Kinematics.from_config(cfg.kinematics)), cfg.servo)
