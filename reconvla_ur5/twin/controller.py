"""The twin's robot controller: motion generation, the gripper loop and protective stops.

It plays the part of the UR control box. Every physics step (``PHYSICS_DT_S``) ``tick``
advances the active motion, writes joint references to the arm's position servos
(with velocity feed-forward) and the gripper motor, and ``after_step`` runs the safety
checks on the new state. Cartesian commands are solved with MuJoCo's own Jacobian
(damped least squares), independent of Pinocchio, as the real controller is.

Motions (each replaces the previous one, as on UR):

* ``JointMove`` / ``LinearMove`` — moveJ / moveL: a trapezoidal speed profile
  (acceleration ``a``, cruise ``v``) along a straight joint-space segment, or a straight
  TCP line with the orientation interpolated on the geodesic; a pure rotation uses ``v``
  and ``a`` as rad/s and rad/s². ``progress`` in [0, 1].
* ``Servo`` — servoL: the target is linearly interpolated over ``time`` from the previous
  one (the target must arrive every period), then followed by a first-order filter with
  time constant ``lookahead_time · 300 / gain`` (more lookahead = smoother, more gain =
  tighter). A target that stops arriving is held.
* ``Speed`` — speedL: the TCP twist ramps to the command at ``acceleration``; after
  ``time`` seconds (when > 0) it ramps back to zero.
* ``JointSpeed`` — speedJ: the same in joint space. servoJ is ``Servo`` with a joint target.
* ``Stop`` — stopL/stopJ/servoStop/speedStop: the current joint velocity is scaled down
  linearly to zero at the given deceleration (m/s² of the TCP, or rad/s² of the fastest joint).

Protective stops (safety mode 3): the reference leaves the joint limits, the TCP leaves
the safety box (both only while moving further out, so one may move back in after an
unlock), the filtered net contact force on one robot part exceeds the limit, an
unreachable Cartesian target, or a singularity (a Cartesian command needing joint speed
above the limit). The arm freezes where it is, the program stops; the dashboard's
``unlockProtectiveStop`` and the control interface's ``reuploadScript`` recover.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from reconvla_ur5.robot import interface as ur
from reconvla_ur5.robot import ur5
from reconvla_ur5.twin import constants as C
from reconvla_ur5.twin import scene

_IK_POS_TOL_M = 1e-7
_IK_ROT_TOL_RAD = 1e-6
_IK_DAMPING = 1e-4
_REACH_TOL_M = 1e-4  # residual above which a Cartesian target counts as unreachable


# --- pose helpers ------------------------------------------------------------------------

def rotvec_to_mat(rotvec) -> np.ndarray:
    """Rotation vector (axis·angle, rad) → 3x3 matrix."""
    quat = np.zeros(4)
    rv = np.asarray(rotvec, float)
    angle = float(np.linalg.norm(rv))
    if angle < 1e-15:
        return np.eye(3)
    mujoco.mju_axisAngle2Quat(quat, rv / angle, angle)
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


def mat_to_rotvec(mat) -> np.ndarray:
    """3x3 rotation matrix → rotation vector with angle in [0, π] (UR's convention)."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(mat, float).ravel())
    rv = np.zeros(3)
    mujoco.mju_quat2Vel(rv, quat, 1.0)
    return rv


def pose_to_mat(pose) -> tuple[np.ndarray, np.ndarray]:
    """``[x, y, z, rx, ry, rz]`` → (position, 3x3 rotation)."""
    pose = np.asarray(pose, float)
    return pose[:3].copy(), rotvec_to_mat(pose[3:])


def mat_to_pose(pos, mat) -> list[float]:
    return [*map(float, pos), *map(float, mat_to_rotvec(mat))]


def rotation_error(mat_target, mat) -> np.ndarray:
    """Rotation vector of ``mat_target · matᵀ`` (world frame), rad."""
    return mat_to_rotvec(np.asarray(mat_target) @ np.asarray(mat).T)


def validate_vector(values, n: int, what: str) -> np.ndarray:
    """``n`` finite floats or a one-line ValueError naming ``what``."""
    try:
        arr = np.asarray(values, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: expected {n} numbers, got {values!r}") from None
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{what}: expected {n} finite numbers, got {values!r}")
    return arr


def validate_range(value: float, lo: float, hi: float, what: str) -> float:
    """ur_rtde's range checks (it raises ``std::range_error`` → ValueError in Python)."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: expected a number, got {value!r}") from None
    if not (math.isfinite(number) and lo <= number <= hi):
        raise ValueError(f"{what} is out of range: {value} not in [{lo}, {hi}]")
    return number


# --- kinematics on MuJoCo's model -------------------------------------------------------

class MjKinematics:
    """TCP forward kinematics, Jacobian and DLS inverse kinematics on a scratch MjData."""

    def __init__(self, model: mujoco.MjModel, arm_qpos_adr: np.ndarray, arm_dof_adr: np.ndarray):
        self.model = model
        self.data = mujoco.MjData(model)
        self.qadr = arm_qpos_adr
        self.dadr = arm_dof_adr
        self.tool0_id = model.body(ur5.TOOL_FRAME).id
        self.tcp_pos_tool0 = np.zeros(3)    # the TCP offset from the flange (setTcp)
        self.tcp_rot_tool0 = np.eye(3)
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def set_tcp(self, pos_tool0, rot_tool0) -> None:
        self.tcp_pos_tool0 = np.asarray(pos_tool0, float).copy()
        self.tcp_rot_tool0 = np.asarray(rot_tool0, float).copy()

    def _load(self, q) -> None:
        self.data.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.model, self.data)

    def tool0(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Flange pose in the base (= world) frame."""
        self._load(q)
        return self.data.xpos[self.tool0_id].copy(), self.data.xmat[self.tool0_id].reshape(3, 3).copy()

    def tcp(self, q) -> tuple[np.ndarray, np.ndarray]:
        """TCP pose (position, rotation) in the base frame at joint positions ``q``."""
        p0, r0 = self.tool0(q)
        return p0 + r0 @ self.tcp_pos_tool0, r0 @ self.tcp_rot_tool0

    def jacobian(self, q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(TCP position, TCP rotation, 6x6 Jacobian [v; ω] of the TCP point w.r.t. the arm joints)."""
        p, r = self.tcp(q)
        return p, r, self._jacobian_loaded(p)

    def _jacobian_loaded(self, p_tcp) -> np.ndarray:
        """The 6x6 TCP Jacobian at the configuration last passed to ``_load``."""
        mujoco.mj_comPos(self.model, self.data)
        mujoco.mj_jac(self.model, self.data, self._jacp, self._jacr, p_tcp, self.tool0_id)
        return np.vstack([self._jacp[:, self.dadr], self._jacr[:, self.dadr]])

    def ik(self, pos, rot, q_seed, max_iter: int = 100, tol_scale: float = 1.0) -> tuple[np.ndarray, bool]:
        """Damped least squares from ``q_seed``; returns (q, converged to within the reach tolerance).
        ``tol_scale`` loosens the convergence tolerance (1e-7 m, 1e-6 rad) for per-step tracking."""
        q = np.array(q_seed, float)
        pos_tol, rot_tol = _IK_POS_TOL_M * tol_scale, _IK_ROT_TOL_RAD * tol_scale
        for _ in range(max_iter):
            p, r = self.tcp(q)
            e = np.concatenate([pos - p, rotation_error(rot, r)])
            if np.linalg.norm(e[:3]) < pos_tol and np.linalg.norm(e[3:]) < rot_tol:
                return q, True
            jac = self._jacobian_loaded(p)
            step = jac.T @ np.linalg.solve(jac @ jac.T + _IK_DAMPING * np.eye(6), e)
            # Cap the step so far targets converge along a path rather than jumping branches.
            scale = min(1.0, 0.5 / max(np.abs(step).max(), 1e-12))
            q = q + scale * step
        p, r = self.tcp(q)
        err = np.linalg.norm(pos - p) + 0.1 * np.linalg.norm(rotation_error(rot, r))
        return q, bool(err < _REACH_TOL_M)


# --- motions -----------------------------------------------------------------------------

@dataclass
class Trapezoid:
    """A trapezoidal (or triangular) speed profile over ``distance`` with cruise ``v``, acceleration ``a``."""

    distance: float
    v: float
    a: float
    t_acc: float = field(init=False)
    duration_s: float = field(init=False)
    v_peak: float = field(init=False)

    def __post_init__(self) -> None:
        if self.distance <= 0:
            self.t_acc = self.duration_s = self.v_peak = 0.0
        elif self.distance < self.v ** 2 / self.a:
            self.t_acc = math.sqrt(self.distance / self.a)
            self.v_peak = self.a * self.t_acc
            self.duration_s = 2 * self.t_acc
        else:
            self.t_acc = self.v / self.a
            self.v_peak = self.v
            self.duration_s = 2 * self.t_acc + (self.distance - self.v ** 2 / self.a) / self.v

    def fraction(self, t: float) -> tuple[float, float]:
        """(s/distance, ds/dt / distance) at time ``t``."""
        if self.duration_s <= 0 or t >= self.duration_s:
            return 1.0, 0.0
        t = max(t, 0.0)
        if t < self.t_acc:
            s, sd = 0.5 * self.a * t * t, self.a * t
        elif t <= self.duration_s - self.t_acc:
            s = 0.5 * self.a * self.t_acc ** 2 + self.v_peak * (t - self.t_acc)
            sd = self.v_peak
        else:
            tr = self.duration_s - t
            s, sd = self.distance - 0.5 * self.a * tr * tr, self.a * tr
        return s / self.distance, sd / self.distance


class Motion:
    """A motion generator: ``step`` returns the next joint reference or raises ``SafetyFault``."""

    kind = "motion"

    def __init__(self):
        self.t = 0.0
        self.done = False

    @property
    def progress(self) -> float:
        return 1.0 if self.done else 0.0


class SafetyFault(Exception):
    """A motion asks for something the controller refuses (unreachable, singular)."""


class JointMove(Motion):
    kind = "moveJ"

    def __init__(self, q0, q1, v, a):
        super().__init__()
        self.q0, self.dq = np.asarray(q0, float), np.asarray(q1, float) - q0
        self.profile = Trapezoid(float(np.abs(self.dq).max()), v, a)

    def step(self, ctl: "Controller", dt: float):
        self.t += dt
        u, _ = self.profile.fraction(self.t)
        self.done = self.t >= self.profile.duration_s
        return self.q0 + u * self.dq

    @property
    def progress(self) -> float:
        return self.profile.fraction(self.t)[0]


class LinearMove(Motion):
    kind = "moveL"

    def __init__(self, p0, r0, p1, r1, v, a):
        super().__init__()
        self.p0, self.dp = p0, p1 - p0
        self.r0 = r0
        self.drot = rotation_error(r1, r0)  # world-frame rotation vector from r0 to r1
        by_pos = Trapezoid(float(np.linalg.norm(self.dp)), v, a)
        by_rot = Trapezoid(float(np.linalg.norm(self.drot)), v, a)
        self.profile = by_pos if by_pos.duration_s >= by_rot.duration_s else by_rot

    def step(self, ctl: "Controller", dt: float):
        self.t += dt
        u, _ = self.profile.fraction(self.t)
        self.done = self.t >= self.profile.duration_s
        p = self.p0 + u * self.dp
        r = rotvec_to_mat(u * self.drot) @ self.r0
        # Along the path 10 µm is plenty (the servo tracks to ~0.1 mm); the end point is exact.
        q, ok = ctl.kin.ik(p, r, ctl.q_ref, max_iter=20, tol_scale=1.0 if self.done else 100.0)
        if not ok:
            raise SafetyFault("moveL: the path passes out of reach")
        return q

    @property
    def progress(self) -> float:
        return self.profile.fraction(self.t)[0]


class Servo(Motion):
    kind = "servoL"

    def __init__(self, q_start):
        super().__init__()
        self.q_from = np.array(q_start, float)
        self.q_goal = self.q_from.copy()
        self.t_cmd = 0.0
        self.horizon_s = C.PHYSICS_DT_S
        self.tau_s = 0.1

    def retarget(self, q_goal, horizon_s, lookahead_s, gain):
        self.q_from = self._interp()
        self.q_goal = np.asarray(q_goal, float)
        self.t_cmd = self.t
        self.horizon_s = max(horizon_s, C.PHYSICS_DT_S)
        self.tau_s = max(lookahead_s * 300.0 / gain, 2 * C.PHYSICS_DT_S)

    def _interp(self):
        u = min(1.0, (self.t - self.t_cmd) / self.horizon_s)
        return self.q_from + u * (self.q_goal - self.q_from)

    def step(self, ctl: "Controller", dt: float):
        self.t += dt
        q_des = self._interp()
        qd = (q_des - ctl.q_ref) / self.tau_s
        return ctl.q_ref + dt * np.clip(qd, -ctl.joint_speed_limit, ctl.joint_speed_limit)


class _VelocityCommand(Motion):
    """A velocity command (speedL / speedJ): ramps ``velocity`` toward ``target`` at ``accel``;
    with ``time_s > 0`` the target drops to zero after that long and the motion ends at rest."""

    default_accel = 0.0

    def __init__(self, velocity_start):
        super().__init__()
        self.velocity = np.asarray(velocity_start, float)
        self.target = self.velocity.copy()
        self.accel = self.default_accel
        self.time_s = 0.0

    def retarget(self, velocity, accel, time_s):
        self.target = np.asarray(velocity, float)
        self.accel = accel
        self.time_s = time_s
        self.t = 0.0

    def _advance(self, dt: float) -> np.ndarray:
        """This period's commanded velocity (before the ramp)."""
        self.t += dt
        return self.target if (self.time_s <= 0 or self.t < self.time_s) else np.zeros(6)

    def _finish(self) -> None:
        self.done = self.time_s > 0 and self.t >= self.time_s and not np.any(self.velocity)


class Speed(_VelocityCommand):
    """speedL: the TCP twist ramps to the command (linear and angular parts at ``accel`` each)."""

    kind = "speedL"
    default_accel = 0.25

    def step(self, ctl: "Controller", dt: float):
        diff = self._advance(dt) - self.velocity
        lin_step = min(1.0, self.accel * dt / max(np.linalg.norm(diff[:3]), 1e-12))
        rot_step = min(1.0, self.accel * dt / max(np.linalg.norm(diff[3:]), 1e-12))
        self.velocity = self.velocity + np.concatenate([diff[:3] * lin_step, diff[3:] * rot_step])
        _, _, jac = ctl.kin.jacobian(ctl.q_ref)
        qd = jac.T @ np.linalg.solve(jac @ jac.T + _IK_DAMPING * np.eye(6), self.velocity)
        if np.any(np.abs(qd) > ctl.joint_speed_limit):
            raise SafetyFault("speedL: singularity (joint speed limit)")
        self._finish()
        return ctl.q_ref + dt * qd


class JointSpeed(_VelocityCommand):
    """speedJ: joint velocities ramp to the command (the fastest-changing joint at ``accel``)."""

    kind = "speedJ"
    default_accel = 0.5

    def step(self, ctl: "Controller", dt: float):
        diff = self._advance(dt) - self.velocity
        self.velocity = self.velocity + diff * min(1.0, self.accel * dt / max(float(np.abs(diff).max()), 1e-12))
        self._finish()
        return ctl.q_ref + dt * self.velocity


class Stop(Motion):
    """Decelerate the current joint velocity linearly to zero."""

    kind = "stop"

    def __init__(self, qd0, duration_s):
        super().__init__()
        self.qd0 = np.asarray(qd0, float)
        self.duration_s = max(duration_s, 0.0)

    def step(self, ctl: "Controller", dt: float):
        t0, self.t = self.t, self.t + dt
        if t0 >= self.duration_s:
            self.done = True
            return ctl.q_ref.copy()
        # Integrate the linearly decaying velocity over this step exactly.
        t1 = min(self.t, self.duration_s)
        frac = ((self.duration_s - t0) ** 2 - (self.duration_s - t1) ** 2) / (2 * self.duration_s)
        self.done = self.t >= self.duration_s
        return ctl.q_ref + self.qd0 * frac


class StopThen(Motion):
    """A move commanded while the arm moves: decelerate first, then plan the move from rest
    (``make_move(ctl, q_start)`` is called once the reference has stopped, at ``q_start``)."""

    def __init__(self, stop: Stop, make_move, kind: str):
        super().__init__()
        self.stop, self.make_move, self.kind = stop, make_move, kind
        self.move: Motion | None = None

    def step(self, ctl: "Controller", dt: float):
        if self.move is None:
            q = self.stop.step(ctl, dt)
            if self.stop.done:
                self.move = self.make_move(ctl, q)
            return q
        q = self.move.step(ctl, dt)
        self.done = self.move.done
        return q

    @property
    def progress(self) -> float:
        return 0.0 if self.move is None else self.move.progress


# --- protective-stop limits --------------------------------------------------------------

@dataclass
class ProtectiveStopLimits:
    """Protective-stop limits. Joint limits default to the URDF's (±2π, elbow ±π).

    ``box_min_m`` / ``box_max_m``: the TCP must stay inside (base frame). ``planes``:
    extra keep-in half-spaces ``(normal, offset)`` meaning ``normal · p_tcp >= offset``.
    """

    joint_lower_rad: tuple[float, ...] = tuple(-v for v in C.URDF_JOINT_LIMIT_RAD)
    joint_upper_rad: tuple[float, ...] = C.URDF_JOINT_LIMIT_RAD
    box_min_m: tuple[float, float, float] = C.SAFETY_BOX_MIN_M
    box_max_m: tuple[float, float, float] = C.SAFETY_BOX_MAX_M
    planes: tuple[tuple[tuple[float, float, float], float], ...] = ()
    force_limit_n: float = C.CONTACT_FORCE_LIMIT_N
    force_filter_s: float = C.CONTACT_FORCE_FILTER_S

    def __post_init__(self) -> None:
        # Arrays once: these checks run every physics step.
        self._box = (np.asarray(self.box_min_m, float), np.asarray(self.box_max_m, float))
        self._joints = (np.asarray(self.joint_lower_rad, float), np.asarray(self.joint_upper_rad, float))
        self._planes = [(np.asarray(n, float) / np.linalg.norm(n), float(o)) for n, o in self.planes]
        if np.any(self._box[0] >= self._box[1]) or np.any(self._joints[0] >= self._joints[1]):
            raise ValueError("ProtectiveStopLimits: each lower bound must be below its upper bound")
        if not (self.force_limit_n > 0 and self.force_filter_s > 0):
            raise ValueError("ProtectiveStopLimits: force_limit_n and force_filter_s must be > 0")

    def boundary_violation_m(self, p) -> float:
        """How far ``p`` is outside the keep-in region (0 inside), metres."""
        lo, hi = self._box
        out = np.maximum(lo - p, 0.0) + np.maximum(p - hi, 0.0)
        worst = math.sqrt(float(out @ out))
        for normal, offset in self._planes:
            worst = max(worst, offset - float(normal @ p))
        return worst

    def joint_violation_rad(self, q) -> float:
        lo, hi = self._joints
        return float(np.maximum(lo - q, 0.0).sum() + np.maximum(q - hi, 0.0).sum())


# --- the controller ----------------------------------------------------------------------

class Controller:
    """Controller state (modes, references, gripper) and the per-step update. Not thread-safe:
    ``Twin`` calls it under its lock."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData,
                 limits: ProtectiveStopLimits | None = None):
        self.model, self.data = model, data
        self.limits = limits or ProtectiveStopLimits()
        joints = [model.joint(n) for n in ur5.JOINT_NAMES]
        self.qadr = np.array([j.qposadr[0] for j in joints])
        self.dadr = np.array([j.dofadr[0] for j in joints])
        self.arm_act = np.array([model.actuator(n).id for n in ur5.JOINT_NAMES])
        self.act_kv_over_kp = np.array([-model.actuator_biasprm[i, 2] / model.actuator_gainprm[i, 0]
                                        for i in self.arm_act])
        self.joint_speed_limit = np.asarray(C.JOINT_SPEED_LIMIT_RADPS)
        self.kin = MjKinematics(model, self.qadr, self.dadr)
        site = model.site(scene.TCP_SITE).id
        tool0 = model.body(ur5.TOOL_FRAME).id
        # The default TCP: the gripper's fingertip centre, expressed in the flange frame.
        self.kin.data.qpos[:] = model.qpos0
        mujoco.mj_kinematics(model, self.kin.data)
        r_t0 = self.kin.data.xmat[tool0].reshape(3, 3)
        self.default_tcp_pos = r_t0.T @ (self.kin.data.site_xpos[site] - self.kin.data.xpos[tool0])
        self.default_tcp_rot = r_t0.T @ self.kin.data.site_xmat[site].reshape(3, 3)
        self.kin.set_tcp(self.default_tcp_pos, self.default_tcp_rot)

        self.finger_qadr = np.array([model.joint(n).qposadr[0] for n in scene.FINGER_JOINTS])
        self.finger_dadr = np.array([model.joint(n).dofadr[0] for n in scene.FINGER_JOINTS])
        self.finger_act = model.actuator(scene.GRIPPER_ACTUATOR).id

        # Robot parts for the contact-force check: each arm link, and the gripper as a whole
        # (its squeeze on an object is internal and cancels; a push on the table does not).
        self.part_of_body = np.full(model.nbody, -1)
        for i, name in enumerate(scene.ARM_BODIES):
            self.part_of_body[model.body(name).id] = i
        gripper_part = len(scene.ARM_BODIES)
        for b in range(model.nbody):
            name = model.body(b).name
            if name.startswith(scene.GRIPPER_PREFIX) or name in ("tool0", "ee_link"):
                self.part_of_body[b] = gripper_part
        self.n_parts = gripper_part + 1
        self.robot_geom = self.part_of_body[model.geom_bodyid] >= 0
        # The contact log (``contact_log``): what a non-robot geom the robot touches is called —
        # its body's name, or for the world's own geoms (table, floor) the geom's name.
        self.part_names = (*scene.ARM_BODIES, "gripper")
        self.touched_name = [(model.geom(g).name or "world") if model.geom_bodyid[g] == 0
                             else model.body(model.geom_bodyid[g]).name for g in range(model.ngeom)]
        self.reset(np.asarray(C.HOME_Q_RAD))

    # --- state ---------------------------------------------------------------------------
    def reset(self, q0) -> None:
        self.q_ref = np.asarray(q0, float).copy()
        self.qd_ref = np.zeros(6)
        self._ref_violation: tuple = (None, 0.0, 0.0)  # (reference it belongs to, joint, boundary)
        self.motion: Motion | None = None
        self.robot_mode = ur.ROBOT_MODE_RUNNING
        self.safety_mode = ur.SAFETY_MODE_NORMAL
        self.program_running = True
        self.stop_reason = ""
        self.protective_stop_reason = ""   # the last protective stop's cause (kept past stopScript)
        # Rows: the net force on each part, then the gripper's torque about the world origin.
        self.force_filtered = np.zeros((self.n_parts + 1, 3))
        self.clear_force_filter()
        # Robot contacts since the reset: touched name → [first sim time (s), peak normal force
        # (N, summed over that body's contact points in one physics step), robot part at the peak].
        self.contact_log: dict[str, list] = {}
        self.watchdog_period_s = 0.0
        self.watchdog_last_kick_s = self.data.time
        self.estop_pressed = False
        # Gripper (Robotiq-like): goal and ramped reference opening, both metres between pads.
        self.grip_goal_m = self.grip_ref_m = self.grip_opening_m()
        self.grip_speed_mps = C.GRIPPER_SPEED_MPS[1]
        self.grip_force_n = C.GRIPPER_FORCE_N[0]
        self._write_arm_ctrl()

    def grip_opening_m(self) -> float:
        return float(2.0 * self.data.qpos[self.finger_qadr[0]])

    def grip_speed_now(self) -> float:
        return float(2.0 * abs(self.data.qvel[self.finger_dadr[0]]))

    def can_move(self) -> bool:
        return (self.program_running and self.safety_mode == ur.SAFETY_MODE_NORMAL
                and self.robot_mode == ur.ROBOT_MODE_RUNNING)

    def q_actual(self) -> np.ndarray:
        return self.data.qpos[self.qadr].copy()

    def qd_actual(self) -> np.ndarray:
        return self.data.qvel[self.dadr].copy()

    # --- commands (callers have checked can_move and validated arguments) -------------
    def start(self, motion: Motion) -> None:
        self.motion = motion

    def start_move(self, make_move, kind: str, stop_duration_s: float) -> None:
        """Start a moveJ/moveL (``make_move(ctl, q_start)`` plans it from joint positions
        ``q_start``); while the arm moves, it first decelerates over ``stop_duration_s``."""
        if self.motion is not None and np.any(self.qd_ref):
            self.motion = StopThen(Stop(self.qd_ref, stop_duration_s), make_move, kind)
        else:
            self.motion = make_move(self, self.q_ref)

    def stop(self, duration_s: float) -> None:
        """Decelerate whatever moves over ``duration_s`` (no-op when nothing moves)."""
        if self.motion is not None and not isinstance(self.motion, Stop):
            self.motion = Stop(self.qd_ref, duration_s)

    def stop_duration_joint(self, a_radps2: float) -> float:
        return float(np.abs(self.qd_ref).max()) / a_radps2

    def stop_duration_tcp(self, a_mps2: float) -> float:
        _, _, jac = self.kin.jacobian(self.q_ref)
        twist = jac @ self.qd_ref
        return max(float(np.linalg.norm(twist[:3])), float(np.linalg.norm(twist[3:]))) / a_mps2

    def protective_stop(self, reason: str) -> None:
        """Freeze the arm where it is and halt the program (safety mode 3)."""
        self._freeze()
        self.safety_mode = ur.SAFETY_MODE_PROTECTIVE_STOP
        self.stop_reason = self.protective_stop_reason = reason

    def emergency_stop(self) -> None:
        self._freeze()
        self.estop_pressed = True
        self.safety_mode = ur.SAFETY_MODE_ROBOT_EMERGENCY_STOP
        self.robot_mode = ur.ROBOT_MODE_POWER_OFF
        self.stop_reason = "emergency stop"

    def halt_program(self, reason: str, decelerate_s: float = 0.0) -> None:
        """The control script stops (watchdog, stopScript, disconnect): motion decelerates."""
        self.program_running = False
        self.stop_reason = reason
        self.stop(decelerate_s)

    def _freeze(self) -> None:
        self.q_ref = self.q_actual()
        self.qd_ref = np.zeros(6)
        self.motion = None
        self.program_running = False
        self._write_arm_ctrl()

    # --- per-step update ---------------------------------------------------------------
    def tick(self, dt: float) -> None:
        """Before ``mj_step``: advance the motion and write the actuator commands."""
        if (self.watchdog_period_s > 0 and self.program_running
                and self.data.time - self.watchdog_last_kick_s > self.watchdog_period_s):
            self.watchdog_period_s = 0.0
            self.halt_program("watchdog: no kick within the period", self.stop_duration_joint(4.0))
        if self.motion is not None:
            try:
                q_new = self.motion.step(self, dt)
            except SafetyFault as fault:
                self.protective_stop(str(fault))
            else:
                qd_new = (q_new - self.q_ref) / dt
                if (self.motion.kind in ("moveL", "speedL")
                        and np.any(np.abs(qd_new) > 1.05 * self.joint_speed_limit)):
                    self.protective_stop(f"{self.motion.kind}: singularity (joint speed limit)")
                else:
                    self._check_reference(q_new)
                    if self.safety_mode == ur.SAFETY_MODE_NORMAL:
                        self.q_ref, self.qd_ref = q_new, qd_new
                        if self.motion.done:  # the final reference is held from here on
                            self.qd_ref = np.zeros(6)
                            self.motion = None
        else:
            self.qd_ref = np.zeros(6)
        self._write_arm_ctrl()
        self._gripper_tick(dt)

    def _check_reference(self, q_new) -> None:
        """Joint limits and the TCP boundary, on the reference, only when moving further out."""
        lim = self.limits
        if self._ref_violation[0] is not self.q_ref:  # q_ref was set from outside the motion
            self._ref_violation = (self.q_ref, lim.joint_violation_rad(self.q_ref),
                                   lim.boundary_violation_m(self.kin.tcp(self.q_ref)[0]))
        _, jv_old, bv_old = self._ref_violation
        jv_new = lim.joint_violation_rad(q_new)
        if jv_new > 0 and jv_new > jv_old:
            self.protective_stop("joint position limit")
            return
        bv_new = lim.boundary_violation_m(self.kin.tcp(q_new)[0])
        if bv_new > 0 and bv_new > bv_old:
            self.protective_stop("TCP outside the safety boundary")
            return
        self._ref_violation = (q_new, jv_new, bv_new)  # q_new becomes the reference

    def _write_arm_ctrl(self) -> None:
        # Position servo force = kp(ctrl − q) − kv·qd; ctrl = q_ref + kv/kp·qd_ref gives
        # kp(q_ref − q) + kv(qd_ref − qd): tracking without velocity lag.
        self.data.ctrl[self.arm_act] = self.q_ref + self.act_kv_over_kp * self.qd_ref

    def _gripper_tick(self, dt: float) -> None:
        step = self.grip_speed_mps * dt
        self.grip_ref_m += min(max(self.grip_goal_m - self.grip_ref_m, -step), step)
        # PD on the left finger's half-opening, saturated at the commanded grip force.
        half_err = 0.5 * (self.grip_ref_m - self.grip_opening_m())
        force = 5000.0 * half_err - 30.0 * float(self.data.qvel[self.finger_dadr[0]])
        self.data.ctrl[self.finger_act] = min(max(force, -self.grip_force_n), self.grip_force_n)

    def after_step(self, dt: float) -> None:
        """After ``mj_step``: filter the contact forces and run the force check."""
        forces = self._contact_forces()
        if forces is None:
            if not self._force_nonzero:
                return  # no robot contact now or lately: the filter state is exactly zero
            forces = np.zeros_like(self.force_filtered)
        alpha = min(1.0, dt / self.limits.force_filter_s)
        self.force_filtered += alpha * (forces - self.force_filtered)
        worst = math.sqrt(float((self.force_filtered[:self.n_parts] ** 2).sum(axis=1).max()))
        if worst < 1e-6 and not forces.any():
            self.force_filtered[:] = 0.0
        self._force_nonzero = bool(self.force_filtered.any())
        if worst > self.limits.force_limit_n and self.safety_mode == ur.SAFETY_MODE_NORMAL:
            self.protective_stop(f"contact force {worst:.0f} N above {self.limits.force_limit_n:.0f} N")

    def clear_force_filter(self) -> None:
        """Forget the filtered contact forces (on unlocking a protective stop)."""
        self.force_filtered[:] = 0.0
        self._force_nonzero = False

    def _contact_forces(self) -> np.ndarray | None:
        """Net contact force (world frame, N) on each robot part from the environment and from
        the other parts (self-collision), then a row with the gripper's contact torque about the
        world origin (N·m); None when no contact involves the robot."""
        ncon = self.data.ncon
        if ncon == 0:
            return None
        geoms = self.data.contact.geom[:ncon]
        is_robot = self.robot_geom[geoms]
        touching = np.flatnonzero(is_robot[:, 0] | is_robot[:, 1])
        if touching.size == 0:
            return None
        out = np.zeros((self.n_parts + 1, 3))
        gripper = self.n_parts - 1
        parts = self.part_of_body[self.model.geom_bodyid[geoms[touching]]]
        frames = self.data.contact.frame[:ncon]
        points = self.data.contact.pos[:ncon]
        f6 = np.zeros(6)
        normal: dict[str, list] = {}  # this step's contact log: touched name → [force, part, its force]
        for k, i in enumerate(touching):
            if parts[k, 0] == parts[k, 1]:
                continue  # inside one part (the gripper's own pieces): no external force
            mujoco.mj_contactForce(self.model, self.data, int(i), f6)
            if parts[k, 0] < 0 or parts[k, 1] < 0:  # a robot part on something else
                other = 0 if parts[k, 0] < 0 else 1
                entry = normal.setdefault(self.touched_name[geoms[i, other]], [0.0, -1, -1.0])
                entry[0] += f6[0]
                if f6[0] > entry[2]:
                    entry[1:] = parts[k, 1 - other], f6[0]
            # The contact-frame force acts on geom2 (normal points from geom1 to geom2), its
            # reaction on geom1; a self-collision loads both parts.
            frame_t = frames[i].reshape(3, 3).T
            f_world = frame_t @ f6[:3]
            t_world = np.cross(points[i], f_world) + frame_t @ f6[3:]  # about the world origin
            for side, sign in ((1, 1.0), (0, -1.0)):
                part = parts[k, side]
                if part >= 0:
                    out[part] += sign * f_world
                    if part == gripper:
                        out[-1] += sign * t_world
        for name, (force, part, _) in normal.items():
            logged = self.contact_log.get(name)
            if logged is None:
                self.contact_log[name] = [float(self.data.time), float(force), self.part_names[part]]
            elif force > logged[1]:
                logged[1:] = float(force), self.part_names[part]
        return out

    def motion_active(self) -> bool:
        return self.motion is not None

    def settled(self, q_tol_rad: float = 1e-4, qd_tol: float = 5e-3) -> bool:
        """The arm sits on its (resting) reference."""
        return (not self.motion_active() and float(np.abs(self.q_actual() - self.q_ref).max()) < q_tol_rad
                and float(np.abs(self.qd_actual()).max()) < qd_tol)

    def gripper_wrench(self, point) -> np.ndarray:
        """Filtered net contact wrench on the gripper ``[fx, fy, fz, tx, ty, tz]`` (N, N·m,
        base frame), the torque taken about ``point`` (e.g. the TCP)."""
        force, torque_origin = self.force_filtered[self.n_parts - 1], self.force_filtered[-1]
        return np.concatenate([force, torque_origin - np.cross(np.asarray(point, float), force)])
