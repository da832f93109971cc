"""UR5 kinematics with Pinocchio: forward kinematics, Jacobian, manipulability, joint-limit
margins and inverse-kinematics reachability of a target pose.

The model is ``reconvla_ur5.robot.ur5.urdf_path()`` — the same URDF the MuJoCo twin loads, so
both agree on where ``tool0`` is. Poses are ur_rtde's ``[x, y, z, rx, ry, rz]`` of the tool
frame in the base frame (metres, rotation vector in radians); joint vectors are 6 radians.

Pinocchio keeps one ``Data`` per model and ``data.oMf[i]`` is overwritten by the next FK
call (a Pinocchio pitfall), so every pose leaving this module is a copy.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from reconvla_ur5.robot import ur5


def pose6_from_se3(m: pin.SE3) -> np.ndarray:
    """``[x, y, z, rx, ry, rz]`` of a Pinocchio placement (a fresh array)."""
    return np.concatenate([np.array(m.translation, copy=True), pin.log3(m.rotation)])


def se3_from_pose6(pose) -> pin.SE3:
    """The placement of a ``[x, y, z, rx, ry, rz]`` pose."""
    p = np.asarray(pose, dtype=float).reshape(6)
    return pin.SE3(pin.exp3(p[3:]), p[:3].copy())


@dataclass(frozen=True)
class IKResult:
    """Outcome of :meth:`Kinematics.ik`: the joint solution, whether it meets the tolerances,
    its residual position (m) and rotation (rad) errors and the iterations used."""

    q: np.ndarray
    success: bool
    position_error_m: float
    rotation_error_rad: float
    iterations: int


@dataclass(frozen=True)
class KinematicsConfig:
    """Frames the controller reports in (UR's ``base``) and the TCP offset from ``tool0``."""

    base_frame: str = "base"
    tool_frame: str = "tool0"
    tcp_offset: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


class Kinematics:
    """FK / Jacobian / IK of one serial arm between ``base_frame`` and ``tool_frame``.

    ``tool_offset`` is an optional ``[x, y, z, rx, ry, rz]`` TCP offset in the tool frame
    (ur_rtde's ``setTcp``), so poses match what the controller reports with a TCP set.
    """

    @classmethod
    def from_config(cls, cfg: KinematicsConfig) -> "Kinematics":
        return cls(tool_frame=cfg.tool_frame, base_frame=cfg.base_frame, tool_offset=cfg.tcp_offset)

    def __init__(self, urdf: str | Path | None = None, tool_frame: str = ur5.TOOL_FRAME,
                 base_frame: str = ur5.BASE_FRAME, tool_offset=None):
        path = Path(urdf) if urdf is not None else ur5.urdf_path()
        if not path.is_file():
            raise FileNotFoundError(f"{path}: URDF not found")
        self.model = pin.buildModelFromUrdf(str(path))
        self.data = self.model.createData()
        for name in (tool_frame, base_frame):
            if not self.model.existFrame(name):
                raise ValueError(f"{path}: no frame named {name!r}")
        self._tool = self.model.getFrameId(tool_frame)
        self._base = self.model.getFrameId(base_frame)
        self._tcp = se3_from_pose6(np.zeros(6) if tool_offset is None else tool_offset)
        self.lower = np.array(self.model.lowerPositionLimit, copy=True)
        self.upper = np.array(self.model.upperPositionLimit, copy=True)
        self.velocity_limit = np.array(self.model.velocityLimit, copy=True)

    @property
    def nq(self) -> int:
        return self.model.nq

    def _q(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float).reshape(-1)
        if q.shape != (self.nq,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q: expected {self.nq} finite joint angles (rad), got {q!r}")
        return q

    def _tcp_in_base(self, q: np.ndarray) -> pin.SE3:
        pin.framesForwardKinematics(self.model, self.data, q)
        # Copies: the next FK call overwrites data.oMf in place.
        base = pin.SE3(self.data.oMf[self._base])
        tool = pin.SE3(self.data.oMf[self._tool])
        return base.actInv(tool) * self._tcp

    def fk(self, q) -> np.ndarray:
        """TCP pose ``[x, y, z, rx, ry, rz]`` in the base frame at joints ``q``."""
        return pose6_from_se3(self._tcp_in_base(self._q(q)))

    def jacobian(self, q) -> np.ndarray:
        """(6, nq) TCP Jacobian, rows ``[v; ω]`` in the base frame's orientation at the TCP."""
        q = self._q(q)
        tcp = self._tcp_in_base(q)
        pin.computeJointJacobians(self.model, self.data, q)
        j_tool = pin.getFrameJacobian(self.model, self.data, self._tool, pin.LOCAL)
        # Move the tool-frame Jacobian to the TCP, then rotate it into the base axes.
        j_tcp = self._tcp.inverse().toActionMatrix() @ j_tool
        rot = tcp.rotation
        out = np.zeros_like(j_tcp)
        out[:3] = rot @ j_tcp[:3]
        out[3:] = rot @ j_tcp[3:]
        return out

    def manipulability(self, q) -> float:
        """Yoshikawa's measure ``sqrt(det(J Jᵀ))`` — zero at a singularity."""
        j = self.jacobian(q)
        return float(np.sqrt(max(np.linalg.det(j @ j.T), 0.0)))

    def joint_limit_margins(self, q) -> np.ndarray:
        """Per joint, the distance (rad) to the nearer limit; negative when outside."""
        q = self._q(q)
        return np.minimum(q - self.lower, self.upper - q)

    def ik(self, target_pose, q0, *, max_iterations: int = 100, position_tol_m: float = 1e-4,
           rotation_tol_rad: float = 1e-3, damping: float = 1e-4,
           max_step_rad: float = 0.3) -> IKResult:
        """Damped least squares IK from ``q0`` toward ``target_pose`` (base frame), kept inside
        the joint limits. ``success`` says whether the residual meets both tolerances."""
        target = se3_from_pose6(target_pose)
        q = np.clip(self._q(q0), self.lower, self.upper)
        err = np.zeros(6)
        it = 0
        for it in range(1, max_iterations + 1):
            tcp = self._tcp_in_base(q)
            # Error in the base axes: translation difference and log of R_target R_tcpᵀ.
            err[:3] = target.translation - tcp.translation
            err[3:] = pin.log3(target.rotation @ tcp.rotation.T)
            if np.linalg.norm(err[:3]) < position_tol_m and np.linalg.norm(err[3:]) < rotation_tol_rad:
                break
            j = self.jacobian(q)
            dq = j.T @ np.linalg.solve(j @ j.T + damping * np.eye(6), err)
            # Near a singularity DLS steps blow up; a capped step keeps the iteration local.
            norm = np.linalg.norm(dq)
            if norm > max_step_rad:
                dq *= max_step_rad / norm
            q = np.clip(q + dq, self.lower, self.upper)
        tcp = self._tcp_in_base(q)
        pos_err = float(np.linalg.norm(target.translation - tcp.translation))
        rot_err = float(np.linalg.norm(pin.log3(target.rotation @ tcp.rotation.T)))
        return IKResult(q=q, success=pos_err < position_tol_m and rot_err < rotation_tol_rad,
                        position_error_m=pos_err, rotation_error_rad=rot_err, iterations=it)
