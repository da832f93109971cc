"""A scripted expert with privileged state: top-down pick and place, one target per decision.

At every decision (10 Hz) the expert reads the TCP pose, the gripper and every object's
pose (privileged: the twin's ground truth) and returns the next TCP target pose and the
absolute grip command, which the episode sends with ``servoL`` and ``Gripper.move``; the
recorded action is the delta from the TCP pose to that target (``conventions.action_from_target``), so a policy
trained on it commands exactly what the expert commanded.

Motion. Phases: ``approach`` (above the object, fingers turned across its narrow side),
``descend``, ``close``, ``lift``, ``carry`` (above the goal of :func:`tasks.goal_xy`),
``lower``, ``release``, ``retreat``, ``hold``. Between way-points the commanded pose moves
on a straight line with a trapezoidal speed profile (``max_speed_mps``, ``accel_time_s``)
shared by position and yaw, so every demonstration has the same smooth shape. A grasp that
does not lift the object is retried from ``approach`` (at most ``max_regrasps`` times).

The gripper points straight down throughout: orientation ``Rz(yaw) · Rx(π)`` (gripper z
along -z of the base, fingers closing along gripper x, i.e. along ``(cos yaw, sin yaw)``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from reconvla_ur5.envs.objects import catalogue_entry
from reconvla_ur5.envs.tasks import Pose, Task, goal_xy, segment_distance_m
from reconvla_ur5.rotations import (
    matrix_from_quat,
    quat_from_rotvec,
    quat_multiply,
    rotvec_from_quat,
)

DOWN_XYZW = quat_from_rotvec([math.pi, 0.0, 0.0])  # the gripper pointing down: a half turn about x


@dataclass(frozen=True)
class ExpertParams:
    """Speeds, clearances and timings of the expert (SI units)."""

    max_speed_mps: float = 0.20         # TCP speed on straight segments
    max_yaw_rate_radps: float = 1.2
    accel_time_s: float = 0.4           # from rest to full speed
    decision_dt_s: float = 0.1
    approach_height_m: float = 0.09     # above the grasp height
    grasp_below_top_m: float = 0.030    # TCP (fingertips) this far below the object's top
    min_grasp_height_m: float = 0.015   # fingertips never lower than this above the table
    carry_clearance_m: float = 0.04     # object's bottom above whatever it passes over
    min_lift_m: float = 0.07
    place_drop_m: float = 0.004         # release with the object's bottom this high
    retreat_m: float = 0.08
    close_steps: int = 6
    release_steps: int = 4
    hold_steps: int = 5
    settle_tolerance_m: float = 0.006   # TCP within this of a precision way-point
    settle_max_steps: int = 8
    max_regrasps: int = 2


@dataclass
class PrivilegedState:
    """What the expert reads each decision: the TCP pose (base frame), the measured grip
    (0 open .. 1 closed) and every object's ``(pos, quat_wxyz)``."""

    tcp_pose_base: np.ndarray
    grip: float
    objects: dict[str, Pose] = field(default_factory=dict)


def yaw_of(rotvec) -> float:
    """Heading of the gripper's closing axis (gripper x) on the table plane, of a TCP
    orientation given as a rotation vector."""
    x_axis = matrix_from_quat(quat_from_rotvec(rotvec))[:, 0]
    return math.atan2(x_axis[1], x_axis[0])


def object_yaw(quat_wxyz) -> float:
    w, x, y, z = quat_wxyz
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def pose_from(pos, yaw: float) -> np.ndarray:
    """A gripper-down TCP pose ``[x, y, z, rx, ry, rz]`` at ``pos`` with heading ``yaw``."""
    turn = [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]  # about the base's z
    return np.concatenate([np.asarray(pos, dtype=float), rotvec_from_quat(quat_multiply(turn, DOWN_XYZW))])


def nearest_equivalent(angle: float, reference: float, period: float) -> float:
    """``angle + k·period`` closest to ``reference``."""
    return angle + period * round((reference - angle) / period)


class ScriptedExpert:
    """The expert for one episode of ``task``: call :meth:`reset` with the first state, then
    :meth:`act` once per decision until :attr:`done`."""

    def __init__(self, task: Task, params: ExpertParams = ExpertParams()):
        if not task.demonstrate:
            raise ValueError(f"task {task.name!r} is not demonstrable (demonstrate = false in {task.path})")
        self.task, self.p = task, params
        self.entry = catalogue_entry(task.moved)
        self.phase = "approach"

    # -------------------------------------------------------------- set-up
    def reset(self, state: PrivilegedState) -> None:
        self.initial = {n: (np.array(p), np.array(q)) for n, (p, q) in state.objects.items()}
        self.rest_z = float(self.initial[self.task.moved][0][2])
        layout = {n: (float(p[0]), float(p[1]), object_yaw(q)) for n, (p, q) in self.initial.items()
                  if n in self.task.objects}
        self.goal = goal_xy(self.task, layout)
        self.cmd_pos = np.array(state.tcp_pose_base[:3], dtype=float)
        self.cmd_yaw = yaw_of(state.tcp_pose_base[3:])
        self.speed = 0.0          # fraction of full speed on the current segment
        self.grip_cmd = 0.0
        self.regrasps = 0
        self._enter("approach")

    @property
    def done(self) -> bool:
        return self.phase == "done"

    def _enter(self, phase: str) -> None:
        self.phase, self.phase_steps, self.speed = phase, 0, 0.0

    # -------------------------------------------------------------- geometry
    def grasp_height_m(self) -> float:
        top = 2 * self.entry.half_height_m
        return max(top - self.p.grasp_below_top_m, self.p.min_grasp_height_m)

    def grasp_yaw(self, obj_quat) -> float:
        """Fingers closing across the object's narrow horizontal side (any side of a cylinder)."""
        if self.entry.shape == "cylinder":
            return self.cmd_yaw
        yaw = object_yaw(obj_quat)
        hx, hy = self.entry.size[:2]
        yaw = yaw + math.pi / 2 if hx >= hy else yaw
        return nearest_equivalent(yaw, self.cmd_yaw, math.pi)

    def carry_height_m(self, start_xy, goal_xy_) -> float:
        """TCP height for carrying: the object's bottom clears every object near the path."""
        bottom_below_tcp = self.grasp_height_m()  # object's bottom is this far below the TCP
        clear = 0.0
        r_moved = self.entry.footprint_radius_m
        for name, (pos, _) in self.initial.items():
            if name == self.task.moved:
                continue
            e = catalogue_entry(name)
            if segment_distance_m(pos, start_xy, goal_xy_) < e.footprint_radius_m + r_moved:
                clear = max(clear, 2 * e.half_height_m)
        lift = max(self.p.min_lift_m, clear + self.p.carry_clearance_m)
        return bottom_below_tcp + lift

    # -------------------------------------------------------------- motion
    def _step_towards(self, pos, yaw) -> bool:
        """Advance the command one decision towards (pos, yaw); True once it is there."""
        d_pos = np.asarray(pos, dtype=float) - self.cmd_pos
        d_yaw = yaw - self.cmd_yaw
        # Time to go at full speed: position and yaw move together on one profile.
        t_go = max(float(np.linalg.norm(d_pos)) / self.p.max_speed_mps, abs(d_yaw) / self.p.max_yaw_rate_radps)
        if t_go < 1e-6:
            self.speed = 0.0
            return True
        dt, ta = self.p.decision_dt_s, self.p.accel_time_s
        # Trapezoid in normalised units: accelerate, cruise, and brake in time to stop there.
        self.speed = min(1.0, self.speed + dt / ta, math.sqrt(2.0 * t_go / ta))
        frac = min(1.0, self.speed * dt / t_go)
        self.cmd_pos = self.cmd_pos + frac * d_pos
        self.cmd_yaw = self.cmd_yaw + frac * d_yaw
        return frac >= 1.0

    def _settled(self, state: PrivilegedState, arrived: bool) -> bool:
        """A precision way-point is done when the TCP caught up with the command (or waited long enough)."""
        if not arrived:
            return False
        self.phase_steps += 1
        err = float(np.linalg.norm(np.asarray(state.tcp_pose_base[:3]) - self.cmd_pos))
        return err <= self.p.settle_tolerance_m or self.phase_steps >= self.p.settle_max_steps

    # -------------------------------------------------------------- one decision
    def act(self, state: PrivilegedState) -> tuple[np.ndarray, float]:
        """The TCP target pose for the next decision (base frame) and the grip command (0 open, 1 closed)."""
        obj_pos, obj_quat = state.objects[self.task.moved]
        p = self.p
        if self.phase == "approach":
            self.grip_cmd = 0.0
            self.target_yaw = self.grasp_yaw(obj_quat)
            above = np.array([obj_pos[0], obj_pos[1], self.grasp_height_m() + p.approach_height_m])
            if self._step_towards(above, self.target_yaw):
                self._enter("descend")
        elif self.phase == "descend":
            grasp = np.array([obj_pos[0], obj_pos[1], self.grasp_height_m()])
            if self._settled(state, self._step_towards(grasp, self.target_yaw)):
                self._enter("close")
        elif self.phase == "close":
            self.grip_cmd = 1.0
            self.phase_steps += 1
            if self.phase_steps >= p.close_steps:
                self.carry_z = self.carry_height_m(obj_pos[:2], self.goal)
                self._enter("lift")
        elif self.phase == "lift":
            up = np.array([self.cmd_pos[0], self.cmd_pos[1], self.carry_z])
            if self._step_towards(up, self.cmd_yaw):
                lifted = obj_pos[2] - self.rest_z
                if lifted < 0.5 * (self.carry_z - self.grasp_height_m()) and self.regrasps < p.max_regrasps:
                    self.regrasps += 1        # the object stayed behind: open and try again
                    self.grip_cmd = 0.0
                    self._enter("approach")
                else:
                    self._enter("carry")
        elif self.phase == "carry":
            over = np.array([self.goal[0], self.goal[1], self.carry_z])
            if self._step_towards(over, self.cmd_yaw):
                # Lower by the object's measured height above the table, so a grasp that
                # slipped a little still puts the object down gently.
                drop = float(obj_pos[2] - self.rest_z) - p.place_drop_m
                self.place_z = max(self.cmd_pos[2] - drop, p.min_grasp_height_m)
                self._enter("lower")
        elif self.phase == "lower":
            down = np.array([self.goal[0], self.goal[1], self.place_z])
            if self._settled(state, self._step_towards(down, self.cmd_yaw)):
                self._enter("release")
        elif self.phase == "release":
            self.grip_cmd = 0.0
            self.phase_steps += 1
            if self.phase_steps >= p.release_steps:
                self.retreat_z = self.cmd_pos[2] + p.retreat_m
                self._enter("retreat")
        elif self.phase == "retreat":
            up = np.array([self.cmd_pos[0], self.cmd_pos[1], self.retreat_z])
            if self._step_towards(up, self.cmd_yaw):
                self._enter("hold")
        elif self.phase == "hold":
            self.phase_steps += 1
            if self.phase_steps >= p.hold_steps:
                self._enter("done")
        return pose_from(self.cmd_pos, self.cmd_yaw), self.grip_cmd
