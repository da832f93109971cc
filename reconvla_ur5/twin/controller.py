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

Cost. ``Controller(precise=False)``, the default, computes the same per step more cheaply
(servo references several steps at a time, the reference checks under a bound, contact forces
in C, a fast IK); ``precise=True`` is the plain per-step code it is tested against. Both run the
force check and the gripper loop every physics step.

Teach mode (freedrive; ``start_teach`` / ``end_teach``): no motion runs and the arm yields to
what pushes it — a contact, or the push ``set_push`` applies at the TCP (``xfrc_applied`` on the
flange). The scene compensates gravity on every robot body (``gravcomp``), so the servos only
damp: each joint's command becomes ``−TEACH_DAMPING · q̇`` (the position servo's own damping
cancelled). The reference follows the actual joints, and the checks below run on them; a joint
faster than its speed limit is a protective stop too. Teach mode ends, the arm holding where it
is, at ``end_teach``, a protective or emergency stop and when the program halts.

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
_STALE_JAC_RAD = 0.02  # fast IK: a kept Jacobian serves a first step from within this of where it was taken
_clip = np.clip if not hasattr(np, "_core") else np._core.umath.clip  # np.clip's ufunc, without its wrapper
_NO_ROBOT_CONTACT = object()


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


def rotvec_to_quat(rotvec) -> tuple[float, float, float, float]:
    """Rotation vector (axis·angle, rad) → unit quaternion (w, x, y, z)."""
    rx, ry, rz = (float(v) for v in rotvec)
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-15:
        return 1.0, 0.0, 0.0, 0.0
    s = math.sin(0.5 * angle) / angle
    return math.cos(0.5 * angle), rx * s, ry * s, rz * s


def _quat_to_mat(quat) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, float))
    return mat.reshape(3, 3)


def _as_slice(adr) -> slice | None:
    """``adr`` as a slice when it is a run of consecutive indices (cheaper than fancy indexing)."""
    adr = np.asarray(adr)
    if adr.size and np.array_equal(adr, np.arange(adr[0], adr[0] + adr.size)):
        return slice(int(adr[0]), int(adr[0]) + int(adr.size))
    return None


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
    if arr.shape != (n,) or not all(map(math.isfinite, arr.tolist())):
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
    """TCP forward kinematics, Jacobian and DLS inverse kinematics on a scratch MjData.

    ``precise=True`` keeps the original IK (numpy's solver, a rotation matrix per iteration):
    the reference the fast one is tested against. The fast IK is the same damped least
    squares step with the same tolerances and step cap, the pose error in floats (quaternion
    error) and MuJoCo's Cholesky on preallocated buffers: its solutions differ from the
    reference's by less than the convergence tolerance."""

    def __init__(self, model: mujoco.MjModel, arm_qpos_adr: np.ndarray, arm_dof_adr: np.ndarray,
                 precise: bool = False):
        self.model = model
        self.data = mujoco.MjData(model)
        self.qadr = arm_qpos_adr
        self.dadr = arm_dof_adr
        self.precise = bool(precise)
        self.tool0_id = model.body(ur5.TOOL_FRAME).id
        self.tcp_pos_tool0 = np.zeros(3)    # the TCP offset from the flange (setTcp)
        self.tcp_rot_tool0 = np.eye(3)
        self.tcp_version = 0                # bumped by set_tcp (cached bounds depend on the TCP)
        self._tcp_quat_tool0 = np.array([1.0, 0.0, 0.0, 0.0])
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        # Hot-path views and scratch buffers (MjData's arrays never move).
        self._qpos, self._xpos, self._xmat = self.data.qpos, self.data.xpos, self.data.xmat
        self._xquat = self.data.xquat
        n = len(arm_qpos_adr)
        self._qslice = _as_slice(arm_qpos_adr)
        self._dslice = _as_slice(arm_dof_adr)
        self._jac = np.zeros((6, n))
        self._lhs = np.zeros((6, 6))
        self._damp = _IK_DAMPING * np.eye(6)
        self._err = np.zeros(6)
        self._sol = np.zeros(6)
        self.last_q: np.ndarray | None = None   # the last configuration ``ik`` evaluated, and its TCP position
        self.last_p: np.ndarray | None = None

    def set_tcp(self, pos_tool0, rot_tool0) -> None:
        self.tcp_pos_tool0 = np.asarray(pos_tool0, float).copy()
        self.tcp_rot_tool0 = np.asarray(rot_tool0, float).copy()
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(self.tcp_rot_tool0).ravel())
        self._tcp_quat_tool0 = quat
        self.tcp_version += 1
        self.last_q = self.last_p = None

    def _load(self, q) -> None:
        if self._qslice is not None:
            self._qpos[self._qslice] = q
        else:
            self._qpos[self.qadr] = q
        mujoco.mj_kinematics(self.model, self.data)

    def tool0(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Flange pose in the base (= world) frame."""
        self._load(q)
        return self._xpos[self.tool0_id].copy(), self._xmat[self.tool0_id].reshape(3, 3).copy()

    def tcp(self, q) -> tuple[np.ndarray, np.ndarray]:
        """TCP pose (position, rotation) in the base frame at joint positions ``q``."""
        p0, r0 = self.tool0(q)
        return p0 + r0 @ self.tcp_pos_tool0, r0 @ self.tcp_rot_tool0

    def tcp_position(self, q) -> np.ndarray:
        """TCP position alone (the safety boundary's input), the same figure ``tcp`` gives."""
        self._load(q)
        t = self.tool0_id
        return self._xpos[t] + self._xmat[t].reshape(3, 3) @ self.tcp_pos_tool0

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
        if self.precise:
            return self._ik_reference(pos, rot, q_seed, max_iter, tol_scale)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rot, float).ravel())
        return self.ik_quat(pos, quat, q_seed, max_iter, tol_scale)

    def ik_quat(self, pos, quat_target, q_seed, max_iter: int = 100, tol_scale: float = 1.0,
                jac_cache: list | None = None) -> tuple[np.ndarray, bool]:
        """``ik`` with the target orientation as a unit quaternion (w, x, y, z).

        ``jac_cache`` (a list, [] at first): the first iteration steps with the Jacobian and its
        factorisation kept there by an earlier call, when that was taken within 0.02 rad of the
        seed (a servo stream's previous target); further iterations take fresh ones and keep
        them. Convergence is judged on the forward kinematics either way."""
        if self.precise:
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, np.asarray(quat_target, float))
            return self._ik_reference(pos, rot.reshape(3, 3), q_seed, max_iter, tol_scale)
        model, data, t = self.model, self.data, self.tool0_id
        qpos, xpos, xmat, xquat = self._qpos, self._xpos, self._xmat, self._xquat
        qs = self._qslice if self._qslice is not None else self.qadr
        ds = self._dslice if self._dslice is not None else self.dadr
        jacp, jacr, jac, lhs, damp = self._jacp, self._jacr, self._jac, self._lhs, self._damp
        err, sol = self._err, self._sol
        # Per evaluation in floats: p = x0 + R0·o (TCP offset o), q_tcp = q0 ⊗ q_o, and the
        # rotation error rotvec(q_target ⊗ q_tcp⁻¹) (world frame), as mju_quat2Vel computes it.
        ox, oy, oz = self.tcp_pos_tool0.tolist()
        ow, oa, ob, oc = self._tcp_quat_tool0.tolist()
        px, py, pz = (float(v) for v in pos)
        tw, ta, tb, tc = (float(v) for v in quat_target)
        pos_tol2 = (_IK_POS_TOL_M * tol_scale) ** 2
        rot_tol2 = (_IK_ROT_TOL_RAD * tol_scale) ** 2
        sqrt, atan2, pi = math.sqrt, math.atan2, math.pi
        q = np.array(q_seed, float)
        # The kept Jacobian only near where it was taken (a streamed target moves mrad a period).
        stale = bool(jac_cache) and max(map(abs, (q - jac_cache[2]).tolist())) < _STALE_JAC_RAD
        for _ in range(max_iter):
            qpos[qs] = q
            mujoco.mj_kinematics(model, data)
            r00, r01, r02, r10, r11, r12, r20, r21, r22 = xmat[t].tolist()
            x0, y0, z0 = xpos[t].tolist()
            qw, qa, qb, qc = xquat[t].tolist()
            cx = x0 + (r00 * ox + r01 * oy + r02 * oz)
            cy = y0 + (r10 * ox + r11 * oy + r12 * oz)
            cz = z0 + (r20 * ox + r21 * oy + r22 * oz)
            # q_tcp = q0 ⊗ q_o
            sw = qw * ow - qa * oa - qb * ob - qc * oc
            sa = qw * oa + qa * ow + qb * oc - qc * ob
            sb = qw * ob - qa * oc + qb * ow + qc * oa
            sc = qw * oc + qa * ob - qb * oa + qc * ow
            # q_err = q_target ⊗ conj(q_tcp)
            ew = tw * sw + ta * sa + tb * sb + tc * sc
            ea = -tw * sa + ta * sw - tb * sc + tc * sb
            eb = -tw * sb + ta * sc + tb * sw - tc * sa
            ec = -tw * sc - ta * sb + tb * sa + tc * sw
            s = sqrt(ea * ea + eb * eb + ec * ec)
            if s > 1e-15:
                angle = 2.0 * atan2(s, ew)
                if angle > pi:
                    angle -= 2.0 * pi
                k = angle / s
                rx, ry, rz = ea * k, eb * k, ec * k
            else:
                rx = ry = rz = 0.0
            ex, ey, ez = px - cx, py - cy, pz - cz
            if ex * ex + ey * ey + ez * ez < pos_tol2 and rx * rx + ry * ry + rz * rz < rot_tol2:
                self.last_q, self.last_p = q, np.array((cx, cy, cz))
                return q, True
            err[:] = (ex, ey, ez, rx, ry, rz)
            if stale:
                jac_use, chol, _ = jac_cache
                stale = False   # one step at most with the kept Jacobian
            else:
                mujoco.mj_comPos(model, data)
                mujoco.mj_jac(model, data, jacp, jacr, np.array((cx, cy, cz)), t)
                jac[:3] = jacp[:, ds]
                jac[3:] = jacr[:, ds]
                np.matmul(jac, jac.T, out=lhs)
                lhs += damp
                mujoco.mju_cholFactor(lhs, 0.0)
                jac_use, chol = jac, lhs
                if jac_cache is not None:
                    jac_cache[:] = (jac.copy(), lhs.copy(), q)
            mujoco.mju_cholSolve(sol, chol, err)
            step = jac_use.T @ sol
            # Cap the step so far targets converge along a path rather than jumping branches.
            big = max(map(abs, step.tolist()))
            q = q + (step if big <= 0.5 else (0.5 / max(big, 1e-12)) * step)
        p, r = self.tcp(q)
        self.last_q, self.last_p = q, p
        e = float(np.linalg.norm(np.asarray(pos, float) - p)) + 0.1 * float(
            np.linalg.norm(rotation_error(_quat_to_mat(quat_target), r)))
        return q, bool(e < _REACH_TOL_M)

    def _ik_reference(self, pos, rot, q_seed, max_iter: int = 100,
                      tol_scale: float = 1.0) -> tuple[np.ndarray, bool]:
        """The original DLS loop (``precise``): the figures the fast ``ik`` is checked against."""
        q = np.array(q_seed, float)
        pos_tol, rot_tol = _IK_POS_TOL_M * tol_scale, _IK_ROT_TOL_RAD * tol_scale
        for _ in range(max_iter):
            p, r = self.tcp(q)
            e = np.concatenate([pos - p, rotation_error(rot, r)])
            if np.linalg.norm(e[:3]) < pos_tol and np.linalg.norm(e[3:]) < rot_tol:
                self.last_q, self.last_p = q, p
                return q, True
            jac = self._jacobian_loaded(p)
            step = jac.T @ np.linalg.solve(jac @ jac.T + _IK_DAMPING * np.eye(6), e)
            # Cap the step so far targets converge along a path rather than jumping branches.
            scale = min(1.0, 0.5 / max(np.abs(step).max(), 1e-12))
            q = q + scale * step
        p, r = self.tcp(q)
        self.last_q, self.last_p = q, p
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
        self.q_goal_prev: np.ndarray | None = None   # the goals before this one (the IK's extrapolated seed)
        self.q_goal_prev2: np.ndarray | None = None
        self._dq = np.zeros_like(self.q_from)        # q_goal − q_from
        self.t_cmd = 0.0
        self.horizon_s = C.PHYSICS_DT_S
        self.tau_s = 0.1
        self.pose_goal: tuple | None = None          # the Cartesian target q_goal solves (servoL), as given
        self._chunk: _ServoChunk | None = None       # fast mode: the next steps' references, computed at once
        self.jac_cache: list = []                    # fast mode: the servoL IK's last Jacobian (MjKinematics.ik_quat)
        self._exact_only = False                     # the speed clip may act: step() until the next target

    def retarget(self, q_goal, horizon_s, lookahead_s, gain):
        self.q_from = self._interp()
        self.q_goal_prev2, self.q_goal_prev = self.q_goal_prev, self.q_goal
        self.q_goal = np.asarray(q_goal, float)
        self._dq = self.q_goal - self.q_from
        self.t_cmd = self.t
        self.horizon_s = max(horizon_s, C.PHYSICS_DT_S)
        self.tau_s = max(lookahead_s * 300.0 / gain, 2 * C.PHYSICS_DT_S)
        self.pose_goal = None
        self._chunk, self._exact_only = None, False

    def ik_seed(self) -> np.ndarray:
        """Where the next target's IK starts: the last three goals extrapolated quadratically (a
        streamed target moves on smoothly, one period at a time: one Newton step from there, often
        none, meets the tolerance), or fewer goals linearly, or the last goal."""
        g0, g1, g2 = self.q_goal, self.q_goal_prev, self.q_goal_prev2
        if g1 is None:
            return g0
        if g2 is None:
            return g0 + (g0 - g1)
        return 3.0 * (g0 - g1) + g2

    def _interp(self):
        u = min(1.0, (self.t - self.t_cmd) / self.horizon_s)
        return self.q_from + u * self._dq

    def step(self, ctl: "Controller", dt: float):
        self.t += dt
        u = min(1.0, (self.t - self.t_cmd) / self.horizon_s)
        q_ref = ctl.q_ref
        qd = (self.q_from + u * self._dq - q_ref) / self.tau_s
        return q_ref + dt * _clip(qd, ctl.neg_joint_speed_limit, ctl.joint_speed_limit)

    def next_reference(self, ctl: "Controller", dt: float):
        """Fast mode: ``(q_ref, qd_ref, ctrl, inside)`` for the next step, or None (then ``step``).

        While the joint-speed clip stays inactive, ``step``'s recursion q_k = q_{k-1} + a·(q_des,k
        − q_{k-1}), a = dt/τ, q_des,k = q_from + u_k·Δq, is q_k = c0_k·q_0 + c1_k·q_from + c2_k·Δq
        with scalar coefficients: one small matrix product gives the references, their speeds,
        the actuator commands and the clip's inputs for every step up to this target's horizon
        (4 steps for a 125 Hz stream). They equal ``step``'s to rounding (1e-15 rad); where the
        clip could act, ``step`` runs instead. ``inside``: the reference check's bound holds for
        every one of these steps (``Controller._check_reference``'s, row by row)."""
        ch = self._chunk
        if (ch is None or ch.k >= ch.n or ctl.q_ref is not ch.prev or dt != ch.dt
                or ch.tcp_version != ctl.kin.tcp_version):
            if self._exact_only:
                return None
            ch = self._chunk = self._make_chunk(ctl, dt)
            if ch is None:
                self._exact_only = True
                return None
        k = ch.k
        ch.k = k + 1
        self.t += dt
        q = ch.prev = ch.q[k]
        return q, ch.qd[k], ch.ctrl[k], ch.inside

    def _make_chunk(self, ctl: "Controller", dt: float) -> "_ServoChunk | None":
        remaining = self.t_cmd + self.horizon_s - self.t
        n = min(_CHUNK_STEPS, max(1, math.ceil(remaining / dt - 1e-9))) if remaining > 0 else _CHUNK_STEPS
        # The coefficients depend on the steps since the target (u_k), n, dt/τ and the horizon:
        # a steady stream reuses one matrix.
        since = round((self.t - self.t_cmd) / dt)
        if (since + 1) * dt >= self.horizon_s:
            since = -1   # the interpolation has reached the target: u = 1 throughout
        key = (n, since, dt, self.tau_s, self.horizon_s)
        coef = _CHUNK_COEF.get(key)
        if coef is None:
            coef = _chunk_coefficients(n, since, dt, self.tau_s, self.horizon_s)
            if len(_CHUNK_COEF) >= 256:
                _CHUNK_COEF.clear()
            _CHUNK_COEF[key] = coef
        anchor = ctl._ref_anchor
        if anchor is not None and (anchor[3] is not ctl.limits or anchor[4] != ctl.kin.tcp_version):
            anchor = None
        # Rows: q_k, qd_k, then q_des,k − q_{k-1} (the clip's input · τ) and q_k − anchor.
        out = coef @ np.array((ctl.q_ref, self.q_from, self._dq, ctl.q_ref if anchor is None else anchor[0]))
        size = np.abs(out[2 * n:])
        # Clip inactive (each q_des,k − q_{k-1} below the slowest joint's limit · τ), with a
        # margin far above the rounding between the two forms.
        if size[:n].max() >= ctl.min_joint_speed_limit * self.tau_s * (1.0 - 1e-9):
            return None
        q, qd = out[:n], out[n:2 * n]
        ch = _ServoChunk()
        ch.n, ch.k, ch.dt, ch.prev = n, 0, dt, ctl.q_ref
        ch.q, ch.qd, ch.ctrl = q, qd, q + ctl.act_kv_over_kp * qd
        if anchor is None:
            ch.inside = False
        else:   # Controller._check_reference's bound for every row
            s_box, s_joint = (size[n:] @ ctl._bound_w).max(axis=0).tolist()
            ch.inside = s_joint < anchor[1] and s_box < anchor[2]
        ch.tcp_version = ctl.kin.tcp_version
        return ch


def _chunk_coefficients(n: int, since: int, dt: float, tau: float, horizon: float) -> np.ndarray:
    """(4n, 4): rows giving q_k, qd_k, q_des,k − q_{k-1} and q_k − a (k = 1..n) from
    (q_0, q_from, Δq, a)."""
    a = dt / tau
    b = 1.0 - a
    c0, c1, c2 = 1.0, 0.0, 0.0
    rows_q, rows_qd, rows_in, rows_a = [], [], [], []
    for k in range(1, n + 1):
        u = 1.0 if since < 0 else min(1.0, (since + k) * dt / horizon)
        rows_in.append((-c0, 1.0 - c1, u - c2, 0.0))
        n0, n1, n2 = b * c0, b * c1 + a, b * c2 + a * u
        rows_qd.append(((n0 - c0) / dt, (n1 - c1) / dt, (n2 - c2) / dt, 0.0))
        rows_q.append((n0, n1, n2, 0.0))
        rows_a.append((n0, n1, n2, -1.0))
        c0, c1, c2 = n0, n1, n2
    return np.array(rows_q + rows_qd + rows_in + rows_a)


_CHUNK_COEF: dict[tuple, np.ndarray] = {}
_CHUNK_STEPS = 8   # at most this many steps of a servo chunk past the target's horizon


class _ServoChunk:
    __slots__ = ("n", "k", "dt", "prev", "q", "qd", "ctrl", "inside", "tcp_version")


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

    def boundary_margin_m(self, p) -> float:
        """How far ``p`` is inside the keep-in region (its distance to the nearest face; <= 0 on or outside)."""
        lo, hi = self._box
        margin = min(min((p - lo).tolist()), min((hi - p).tolist()))
        for normal, offset in self._planes:
            margin = min(margin, float(normal @ p) - offset)
        return margin

    def joint_margin_rad(self, q) -> float:
        """How far every joint of ``q`` is inside its limits (<= 0 on or outside one)."""
        lo, hi = self._joints
        return min(min((q - lo).tolist()), min((hi - q).tolist()))


# --- the controller ----------------------------------------------------------------------

class Controller:
    """Controller state (modes, references, gripper) and the per-step update. Not thread-safe:
    ``Twin`` calls it under its lock.

    ``precise=False`` (the default) runs the same control law and checks as ``precise=True``,
    cheaper: the reference's joint-limit and TCP-boundary checks skip the forward kinematics
    while a bound proves the reference stays inside (the same verdict at the same physics
    step), the contact forces are read for all contacts at once, and the Cartesian IK is the
    fast solver of ``MjKinematics`` seeded by extrapolating the servo goals. ``precise=True``
    is the original per-step code: the reference the fast mode is tested against
    (``tests/twin/test_fast_controller.py``)."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData,
                 limits: ProtectiveStopLimits | None = None, precise: bool = False):
        self.model, self.data = model, data
        self.limits = limits or ProtectiveStopLimits()
        self.precise = bool(precise)
        joints = [model.joint(n) for n in ur5.JOINT_NAMES]
        self.qadr = np.array([j.qposadr[0] for j in joints])
        self.dadr = np.array([j.dofadr[0] for j in joints])
        self.arm_act = np.array([model.actuator(n).id for n in ur5.JOINT_NAMES])
        self.act_kv_over_kp = np.array([-model.actuator_biasprm[i, 2] / model.actuator_gainprm[i, 0]
                                        for i in self.arm_act])
        self.joint_speed_limit = np.asarray(C.JOINT_SPEED_LIMIT_RADPS, float)
        self.neg_joint_speed_limit = -self.joint_speed_limit
        self.min_joint_speed_limit = float(self.joint_speed_limit.min())
        self._singular_speed = 1.05 * self.joint_speed_limit
        self.kin = MjKinematics(model, self.qadr, self.dadr, precise=precise)
        site = model.site(scene.TCP_SITE).id
        tool0 = model.body(ur5.TOOL_FRAME).id
        # The default TCP: the gripper's fingertip centre, expressed in the flange frame.
        self.kin.data.qpos[:] = model.qpos0
        mujoco.mj_kinematics(model, self.kin.data)
        r_t0 = self.kin.data.xmat[tool0].reshape(3, 3)
        self.default_tcp_pos = r_t0.T @ (self.kin.data.site_xpos[site] - self.kin.data.xpos[tool0])
        self.default_tcp_rot = r_t0.T @ self.kin.data.site_xmat[site].reshape(3, 3)
        self.kin.set_tcp(self.default_tcp_pos, self.default_tcp_rot)
        # For the reference-check bound: the distance from each arm joint's axis to the flange
        # along the chain (constant: consecutive joint anchors are fixed in one body, the last
        # anchor and tool0 in the wrist), so a reference step Δq moves the TCP by at most
        # Σ_j (reach_j + |TCP offset|)·|Δq_j|.
        anchors = self.kin.data.xanchor[[j.id for j in joints]]
        links = np.linalg.norm(np.diff(np.vstack([anchors, self.kin.data.xpos[tool0]]), axis=0), axis=1)
        self._reach_to_flange = np.cumsum(links[::-1])[::-1].copy()
        self._bound_w: np.ndarray | None = None   # (6, 2): [reach_j, 1] for the TCP in use
        self._bound_tcp_version = -1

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
        self.part_of_geom = self.part_of_body[model.geom_bodyid]
        # The fast contact forces (``_contact_forces``): the per-part sum of MuJoCo's per-body
        # contact wrenches, all robot bodies in one kinematic tree (one root CoM for torques),
        # and each contact's normal force at its efc address (elliptic cones).
        robot_bodies = np.flatnonzero(self.part_of_body >= 0)
        self._part_sum = (self.part_of_body[None, :] == np.arange(self.n_parts)[:, None]).astype(float)
        roots = set(model.body_rootid[robot_bodies].tolist())
        self._fast_forces = (model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and len(roots) == 1
                             and not precise)
        self._root_com = data.subtree_com[roots.pop()] if len(roots) == 1 else None
        self._cfrc_ext, self._xfrc = data.cfrc_ext, data.xfrc_applied
        self._xfrc_zero = bytes(self._xfrc.nbytes)
        self._pair_cache: dict[bytes, object] = {}   # contact geom pairs → _classify_contacts

        # Hot-path views of MjData's arrays (they never move) and plain indices.
        self._ctrl, self._qpos, self._qvel = data.ctrl, data.qpos, data.qvel
        # Teach mode: servo command q + (kv − D)·q̇ / kp gives the force kp(ctrl − q) − kv·q̇ = −D·q̇.
        kp = np.array([model.actuator_gainprm[i, 0] for i in self.arm_act])
        kv = self.act_kv_over_kp * kp
        self._teach_qd_gain = (kv - np.asarray(C.TEACH_DAMPING_NMS_PER_RAD, float)) / kp
        self._flange = self.kin.tool0_id
        arm_slice = _as_slice(self.arm_act)
        self._arm_ctrl = arm_slice if arm_slice is not None else self.arm_act
        self._finger_q, self._finger_v = int(self.finger_qadr[0]), int(self.finger_dadr[0])
        self._finger_act = int(self.finger_act)
        self.reset(np.asarray(C.HOME_Q_RAD))

    # --- state ---------------------------------------------------------------------------
    def reset(self, q0) -> None:
        self.q_ref = np.asarray(q0, float).copy()
        self.qd_ref = np.zeros(6)
        self._ref_violation: tuple = (None, 0.0, 0.0)  # (reference it belongs to, joint, boundary)
        # A reference known to be inside with its margins: (q, joint margin, boundary margin,
        # the limits and TCP they hold for); None until the first full check.
        self._ref_anchor: tuple | None = None
        self._ctrl_src: tuple = (None, None)           # the (q_ref, qd_ref) last written to ctrl
        self._qd_idle: np.ndarray | None = None        # the zero qd_ref set while no motion runs
        self.motion: Motion | None = None
        self.teaching = False                          # teach mode (freedrive) is on
        self.set_push(None)                            # no external wrench at the TCP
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
        return float(2.0 * self._qpos[self._finger_q])

    def grip_speed_now(self) -> float:
        return float(2.0 * abs(self._qvel[self._finger_v]))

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

    def start_teach(self) -> None:
        """Teach mode on (callers have checked ``can_move``): any motion ends, the arm yields."""
        self.motion = None
        self.teaching = True
        self._ctrl_src = (None, None)   # ctrl is written by the teach step, not from the reference

    def end_teach(self) -> None:
        """Teach mode off: the arm holds where it is now (no motion back to an old reference)."""
        if self.teaching:
            self.hold_here()

    def set_push(self, wrench) -> None:
        """An external wrench ``[fx, fy, fz, tx, ty, tz]`` (N, N·m; base frame, the torque about the
        TCP) on the flange from the next step on, held until replaced; None or zeros: none."""
        wrench = None if wrench is None else np.asarray(wrench, float).copy()
        self.push: np.ndarray | None = wrench if wrench is not None and wrench.any() else None
        self._xfrc[self._flange] = 0.0

    def _apply_push(self) -> None:
        """``xfrc_applied`` on the flange: the push at the TCP, moved to the flange's centre of mass
        (the TCP offset turns with the flange, so every step)."""
        f, t = self.push[:3], self.push[3:]
        kin, b = self.kin, self._flange
        xmat = self.data.xmat[b].reshape(3, 3)
        p_tcp = self.data.xpos[b] + xmat @ kin.tcp_pos_tool0
        self._xfrc[b, :3] = f
        self._xfrc[b, 3:] = t + np.cross(p_tcp - self.data.xipos[b], f)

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
        """The control script stops (watchdog, stopScript, disconnect): motion decelerates, teach
        mode ends."""
        self.program_running = False
        self.stop_reason = reason
        self.end_teach()
        self.stop(decelerate_s)

    def hold_here(self) -> None:
        """No motion, teach mode off, the reference where the arm is now."""
        self.q_ref = self.q_actual()
        self.qd_ref = np.zeros(6)
        self.motion = None
        self.teaching = False
        self._write_arm_ctrl()

    def _freeze(self) -> None:
        self.hold_here()
        self.program_running = False

    # --- per-step update ---------------------------------------------------------------
    def tick(self, dt: float) -> None:
        """Before ``mj_step``: advance the motion and write the actuator commands."""
        if (self.watchdog_period_s > 0 and self.program_running
                and self.data.time - self.watchdog_last_kick_s > self.watchdog_period_s):
            self.watchdog_period_s = 0.0
            self.halt_program("watchdog: no kick within the period", self.stop_duration_joint(4.0))
        if self.push is not None:
            self._apply_push()
        if self.teaching:
            self._teach_step()
            self._gripper_tick(dt)
            return
        motion = self.motion
        if motion is not None and type(motion) is Servo and not self.precise:
            ref = motion.next_reference(self, dt)
            if ref is not None:
                q_new, qd_new, ctrl, inside = ref
                if inside:
                    self._ref_violation = (q_new, 0.0, 0.0)
                else:
                    self._check_reference(q_new)
                if self.safety_mode == ur.SAFETY_MODE_NORMAL:
                    self.q_ref, self.qd_ref = q_new, qd_new
                    self._ctrl[self._arm_ctrl] = ctrl
                    self._ctrl_src = (q_new, qd_new)
                self._gripper_tick(dt)
                return
        if motion is not None:
            try:
                q_new = motion.step(self, dt)
            except SafetyFault as fault:
                self.protective_stop(str(fault))
            else:
                qd_new = (q_new - self.q_ref) / dt
                if (motion.kind in ("moveL", "speedL")
                        and np.any(np.abs(qd_new) > self._singular_speed)):
                    self.protective_stop(f"{motion.kind}: singularity (joint speed limit)")
                else:
                    self._check_reference(q_new)
                    if self.safety_mode == ur.SAFETY_MODE_NORMAL:
                        self.q_ref, self.qd_ref = q_new, qd_new
                        if motion.done:  # the final reference is held from here on
                            self.qd_ref = np.zeros(6)
                            self.motion = None
            self._write_arm_ctrl()
        else:
            if self.qd_ref is not self._qd_idle:
                self.qd_ref = self._qd_idle = np.zeros(6)
            if self.q_ref is not self._ctrl_src[0] or self.qd_ref is not self._ctrl_src[1]:
                self._write_arm_ctrl()   # otherwise ctrl holds this q_ref already
        self._gripper_tick(dt)

    def _teach_step(self) -> None:
        """Teach mode: the reference follows the arm, checked as a moving reference is; the servos
        damp (``TEACH_DAMPING``), gravity being the scene's to compensate."""
        q, qd = self.q_actual(), self.qd_actual()
        if np.any(np.abs(qd) > self.joint_speed_limit):
            self.protective_stop("teach mode: joint speed above the limit")
            return
        self._check_reference(q)
        if self.safety_mode != ur.SAFETY_MODE_NORMAL:
            return
        self.q_ref, self.qd_ref = q, qd
        self._ctrl[self._arm_ctrl] = q + self._teach_qd_gain * qd

    def _check_reference(self, q_new) -> None:
        """Joint limits and the TCP boundary, on the reference, only when moving further out.

        Fast mode: while ``q_new`` is within a bound of the last reference checked in full
        (``_ref_anchor``) — Σ|Δq_j| below that reference's joint margin and Σ reach_j·|Δq_j|
        below its TCP's distance to the boundary — both violations are exactly zero, which is
        what the full check would find: no stop. Otherwise, and always with ``precise``, the
        full check runs (forward kinematics), so a stop comes at the same physics step."""
        anchor = self._ref_anchor
        if anchor is not None and anchor[3] is self.limits and anchor[4] == self.kin.tcp_version:
            s_box, s_joint = (np.abs(q_new - anchor[0]) @ self._bound_w).tolist()
            if s_joint < anchor[1] and s_box < anchor[2]:
                self._ref_violation = (q_new, 0.0, 0.0)  # q_new becomes the reference
                return
        self._check_reference_full(q_new)

    def _check_reference_full(self, q_new) -> None:
        lim, kin = self.limits, self.kin
        if self._ref_violation[0] is not self.q_ref:  # q_ref was set from outside the motion
            self._ref_violation = (self.q_ref, lim.joint_violation_rad(self.q_ref),
                                   lim.boundary_violation_m(kin.tcp_position(self.q_ref)))
        _, jv_old, bv_old = self._ref_violation
        jv_new = lim.joint_violation_rad(q_new)
        if jv_new > 0 and jv_new > jv_old:
            self.protective_stop("joint position limit")
            return
        # A moveL reference is the IK's answer: its TCP position is known already.
        p_new = kin.last_p if (q_new is kin.last_q and kin.last_q is not None) else kin.tcp_position(q_new)
        bv_new = lim.boundary_violation_m(p_new)
        if bv_new > 0 and bv_new > bv_old:
            self.protective_stop("TCP outside the safety boundary")
            return
        self._ref_violation = (q_new, jv_new, bv_new)  # q_new becomes the reference
        if not self.precise:
            self._ref_anchor = None
            if jv_new == 0.0 and bv_new == 0.0:
                if self._bound_tcp_version != kin.tcp_version:
                    reach = self._reach_to_flange + float(np.linalg.norm(kin.tcp_pos_tool0))
                    # 1e-6 relative and 1 nm of slack over the exact bound (rounding in the FK).
                    self._bound_w = np.column_stack([reach * (1 + 1e-6) + 1e-9, np.ones(len(reach))])
                    self._bound_tcp_version = kin.tcp_version
                self._ref_anchor = (q_new, lim.joint_margin_rad(q_new) - 1e-12,
                                    lim.boundary_margin_m(p_new) - 1e-9, lim, kin.tcp_version)

    def _write_arm_ctrl(self) -> None:
        # Position servo force = kp(ctrl − q) − kv·qd; ctrl = q_ref + kv/kp·qd_ref gives
        # kp(q_ref − q) + kv(qd_ref − qd): tracking without velocity lag.
        q_ref, qd_ref = self.q_ref, self.qd_ref
        self._ctrl[self._arm_ctrl] = q_ref + self.act_kv_over_kp * qd_ref
        self._ctrl_src = (q_ref, qd_ref)

    def run_until(self, limit_s: float, dt: float) -> None:
        """The sim clock's physics loop: ``tick``, ``mj_step``, ``after_step`` while the clock
        reads below ``limit_s``.

        Fast mode runs the common step inline, with the same arithmetic as ``tick`` and
        ``after_step``: the next reference of a servo chunk inside the reference check's bound
        (``Servo.next_reference``), the gripper loop, the physics step, and, when the contact
        list holds no robot contact and the force filter is at rest, nothing more. Every other
        step goes through ``tick`` / ``after_step``."""
        model, data, mj_step = self.model, self.data, mujoco.mj_step
        if self.precise:
            tick, after_step = self.tick, self.after_step
            while data.time < limit_s:
                tick(dt)
                mj_step(model, data)
                after_step(dt)
            return
        ctrl, qpos, qvel = self._ctrl, self._qpos, self._qvel
        arm, fq, fv, fa = self._arm_ctrl, self._finger_q, self._finger_v, self._finger_act
        pairs, kin, normal = self._pair_cache, self.kin, ur.SAFETY_MODE_NORMAL
        while data.time < limit_s:
            motion = self.motion
            ch = motion._chunk if type(motion) is Servo else None
            watchdog = self.watchdog_period_s > 0 and self.program_running
            kick, period = self.watchdog_last_kick_s, self.watchdog_period_s
            if not (ch is not None and ch.inside and ch.k < ch.n and self.q_ref is ch.prev and ch.dt == dt
                    and ch.tcp_version == kin.tcp_version and self.safety_mode == normal
                    and self.push is None and not (watchdog and data.time - kick > period)):
                self.tick(dt)
                mj_step(model, data)
                self.after_step(dt)
                continue
            # The rest of this chunk inline: between its steps only a robot contact (after_step),
            # the watchdog or the end of the wait changes anything.
            q_rows, qd_rows, ctrl_rows = ch.q, ch.qd, ch.ctrl
            for k in range(ch.k, ch.n):
                if data.time >= limit_s or (watchdog and data.time - kick > period):
                    break
                ch.k = k + 1
                motion.t += dt
                q = ch.prev = q_rows[k]
                qd = qd_rows[k]
                self._ref_violation = (q, 0.0, 0.0)
                self.q_ref, self.qd_ref = q, qd
                ctrl[arm] = ctrl_rows[k]
                self._ctrl_src = (q, qd)
                # _gripper_tick
                step = self.grip_speed_mps * dt
                ref = self.grip_ref_m = self.grip_ref_m + min(max(self.grip_goal_m - self.grip_ref_m, -step), step)
                force = 5000.0 * (0.5 * (ref - float(2.0 * qpos[fq]))) - 30.0 * float(qvel[fv])
                ctrl[fa] = min(max(force, -self.grip_force_n), self.grip_force_n)
                mj_step(model, data)
                if data.ncon == 0 or pairs.get(data.contact.geom.tobytes()) is _NO_ROBOT_CONTACT:
                    if self._force_nonzero:
                        self.after_step(dt)
                        break
                else:
                    self.after_step(dt)
                    break

    def _gripper_tick(self, dt: float) -> None:
        step = self.grip_speed_mps * dt
        self.grip_ref_m += min(max(self.grip_goal_m - self.grip_ref_m, -step), step)
        # PD on the left finger's half-opening, saturated at the commanded grip force.
        half_err = 0.5 * (self.grip_ref_m - float(2.0 * self._qpos[self._finger_q]))
        force = 5000.0 * half_err - 30.0 * float(self._qvel[self._finger_v])
        self._ctrl[self._finger_act] = min(max(force, -self.grip_force_n), self.grip_force_n)

    def after_step(self, dt: float) -> None:
        """After ``mj_step``: filter the contact forces and run the force check."""
        forces = self._contact_forces_reference() if self.precise else self._contact_forces()
        if forces is None:
            if not self._force_nonzero:
                return  # no robot contact now or lately: the filter state is exactly zero
            forces = np.zeros_like(self.force_filtered)
        alpha = min(1.0, dt / self.limits.force_filter_s)
        filtered = self.force_filtered
        filtered += alpha * (forces - filtered)
        if self.precise:
            worst = math.sqrt(float((filtered[:self.n_parts] ** 2).sum(axis=1).max()))
        else:   # the same figure: each row's x² + y² + z² summed in that order
            worst = math.sqrt(max(x * x + y * y + z * z for x, y, z in filtered[:self.n_parts].tolist()))
        if worst < 1e-6 and not forces.any():
            filtered[:] = 0.0
        self._force_nonzero = bool(filtered.any())
        if worst > self.limits.force_limit_n and self.safety_mode == ur.SAFETY_MODE_NORMAL:
            self.protective_stop(f"contact force {worst:.0f} N above {self.limits.force_limit_n:.0f} N")

    def clear_force_filter(self) -> None:
        """Forget the filtered contact forces (on unlocking a protective stop)."""
        self.force_filtered[:] = 0.0
        self._force_nonzero = False

    def _contact_forces(self) -> np.ndarray | None:
        """Net contact force (world frame, N) on each robot part from the environment and from
        the other parts (self-collision), then a row with the gripper's contact torque about the
        world origin (N·m); None when no contact involves the robot (or only contacts inside one
        part). Updates ``contact_log``.

        Fast mode: which contacts matter is looked up by the contact list's geom pairs (a set
        of pairs persists over many steps); the contact log takes each contact's normal force
        from ``efc_force`` at its address (what ``mj_contactForce`` returns first for an
        elliptic cone); the net force on each part is the sum of MuJoCo's per-body contact
        wrenches (``mj_rnePostConstraint``: the same contacts, in C; one inside a part cancels
        in its sum). The figures equal ``_contact_forces_reference``'s up to rounding, the log's
        exactly (tests/twin/test_fast_controller.py)."""
        data = self.data
        if data.ncon == 0:
            return None
        con = data.contact
        geoms = con.geom
        key = geoms.tobytes()
        pairs = self._pair_cache.get(key)
        if pairs is None:
            pairs = self._classify_contacts(geoms)
            if len(self._pair_cache) >= 4096:
                self._pair_cache.clear()
            self._pair_cache[key] = pairs
        if pairs is _NO_ROBOT_CONTACT:
            return None
        if not self._fast_forces or self._xfrc.tobytes() != self._xfrc_zero:
            return self._contact_forces_reference()   # a pyramidal cone, or a perturbation on a body
        if pairs:   # this step's contact log: touched name → [summed normal force, part at the largest, it]
            efc, adr = data.efc_force, con.efc_address.tolist()
            normal: dict[str, list] = {}
            for k, name, part in pairs:
                a = adr[k]
                f = efc[a] if a >= 0 else 0.0
                entry = normal.get(name)
                if entry is None:
                    entry = normal[name] = [0.0, -1, -1.0]
                entry[0] += f
                if f > entry[2]:
                    entry[1], entry[2] = part, f
            self._log_contacts(normal)
        # cfrc_ext rows: [torque about the subtree CoM of the robot's root body, force] per body.
        mujoco.mj_rnePostConstraint(self.model, data)
        wrench = self._part_sum @ self._cfrc_ext
        n = self.n_parts
        out = np.empty((n + 1, 3))
        out[:n] = wrench[:, 3:]
        tx, ty, tz, fx, fy, fz = wrench[n - 1].tolist()
        cx, cy, cz = self._root_com.tolist()
        out[n] = (tx + cy * fz - cz * fy, ty + cz * fx - cx * fz, tz + cx * fy - cy * fx)
        return out

    def _classify_contacts(self, geoms) -> list | object:
        """For a contact list's geom pairs: ``_NO_ROBOT_CONTACT`` when no contact is between a
        robot part and something else or another part, else the contacts to log — (index,
        touched name, robot part) for each robot part on something that is not the robot."""
        part, names = self.part_of_geom, self.touched_name
        found, log = False, []
        for k, (g0, g1) in enumerate(geoms.tolist()):
            a, b = part[g0], part[g1]
            if a == b:
                continue   # both not the robot, or inside one part (the gripper's own pieces)
            found = True
            if a < 0:
                log.append((k, names[g0], int(b)))
            elif b < 0:
                log.append((k, names[g1], int(a)))
        return log if found else _NO_ROBOT_CONTACT

    def _log_contacts(self, normal: dict) -> None:
        for name, (force, part, _) in normal.items():
            logged = self.contact_log.get(name)
            if logged is None:
                self.contact_log[name] = [float(self.data.time), float(force), self.part_names[part]]
            elif force > logged[1]:
                logged[1:] = float(force), self.part_names[part]

    def _contact_forces_reference(self) -> np.ndarray | None:
        """``_contact_forces`` one contact at a time with ``mj_contactForce`` (``precise``)."""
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
        self._log_contacts(normal)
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
