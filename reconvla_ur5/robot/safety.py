"""The safety layer between a chosen action and the robot: zones, clamps and the last check.

Zones (the paper's workspace-edge study):

- ``safe``    — inside the nominal task space;
- ``warning`` — joint-limit margin or manipulability below configured values, or the target
  at the edge of the arm's reach;
- ``failure`` — a joint limit exceeded, or the target unreachable (no IK solution).

Two modes: ``enforce`` (the operator default) clamps the step size, keeps the target inside
a workspace box and refuses unreachable targets; ``observe`` records zones and changes
nothing, which the workspace-edge comparison needs (without SMD the arm must be free to run
into its protective stop).

Whatever the mode, :func:`check_sendable` is the last check before every command: nothing
NaN, infinite or outside the envelope reaches the robot.

Poses are ``[x, y, z, rx, ry, rz]`` in the base frame (metres, rotation vector in radians).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from reconvla_ur5.robot.interface import SERVO_GAIN_RANGE, SERVO_LOOKAHEAD_RANGE
from reconvla_ur5.robot.kinematics import Kinematics
from reconvla_ur5.rotations import compose_rotvec, rotvec_delta

MODES = ("enforce", "observe")
SAFE, WARNING, FAILURE = "safe", "warning", "failure"
_ZONE_RANK = {SAFE: 0, WARNING: 1, FAILURE: 2}


class UnsafeCommand(ValueError):
    """A command that must not reach the robot (NaN, infinite, outside the envelope)."""


@dataclass(frozen=True)
class Envelope:
    """Hard bounds on anything sent, independent of the safety mode.

    ``max_radius_m`` bounds the TCP distance from the base origin (the UR5 reaches 0.85 m from
    its shoulder; beyond ~1.0 m nothing is physically meaningful). The servoL lookahead and
    gain ranges are ur_rtde's (``robot.interface``).
    """

    max_radius_m: float = 1.2
    min_z_m: float = -0.5
    servo_time_s: tuple[float, float] = (0.001, 0.5)
    lookahead_s: tuple[float, float] = SERVO_LOOKAHEAD_RANGE
    gain: tuple[float, float] = SERVO_GAIN_RANGE
    max_speed: float = 3.0
    max_acceleration: float = 10.0


def _inside(value: float, bounds: tuple[float, float]) -> bool:
    return bounds[0] <= value <= bounds[1]


def check_sendable(pose, grip: float | None = None, *, envelope: Envelope = Envelope(),
                   servo: tuple[float, float, float, float, float] | None = None) -> np.ndarray:
    """Return ``pose`` as a float array if it may be sent, else raise :class:`UnsafeCommand`.

    ``servo`` is servoL's ``(speed, acceleration, time, lookahead_time, gain)`` when the pose is
    a servo target. ``grip`` (absolute command in [0, 1]) is checked when given.
    """
    p = np.asarray(pose, dtype=float).reshape(-1)
    if p.shape != (6,) or not np.all(np.isfinite(p)):
        raise UnsafeCommand(f"pose: expected 6 finite numbers [x, y, z, rx, ry, rz], got {pose!r}")
    if np.linalg.norm(p[:3]) > envelope.max_radius_m or p[2] < envelope.min_z_m:
        raise UnsafeCommand(f"pose {p[:3].round(3).tolist()} m is outside the envelope "
                            f"(radius <= {envelope.max_radius_m} m, z >= {envelope.min_z_m} m)")
    if np.linalg.norm(p[3:]) > 2 * np.pi:
        raise UnsafeCommand(f"rotation vector {p[3:].round(3).tolist()} has norm > 2π")
    if grip is not None and not (np.isfinite(grip) and 0.0 <= grip <= 1.0):
        raise UnsafeCommand(f"grip: expected a finite command in [0, 1], got {grip!r}")
    if servo is not None:
        speed, acc, time_s, lookahead_s, gain = (float(v) for v in servo)
        if not all(np.isfinite(v) for v in (speed, acc, time_s, lookahead_s, gain)):
            raise UnsafeCommand(f"servoL parameters must be finite, got {servo!r}")
        if not (0 <= speed <= envelope.max_speed and 0 <= acc <= envelope.max_acceleration
                and _inside(time_s, envelope.servo_time_s) and _inside(lookahead_s, envelope.lookahead_s)
                and _inside(gain, envelope.gain)):
            raise UnsafeCommand(f"servoL (speed, acc, time, lookahead, gain) = {servo!r} outside "
                                f"the envelope {envelope!r}")
    return p


@dataclass(frozen=True)
class SafetyConfig:
    """Thresholds of the zones and the clamps of ``enforce`` mode (see the module docstring).

    ``workspace_min_m`` / ``workspace_max_m`` are the TCP box in the base frame;
    ``max_step_m`` / ``max_step_rad`` bound one decision's motion; ``reach_warn_m`` is the
    target distance from the shoulder (``shoulder_m`` in the base frame) that counts as the
    edge of the reach.
    """

    mode: str = "enforce"
    max_step_m: float = 0.05
    max_step_rad: float = 0.35
    workspace_min_m: tuple[float, float, float] = (-0.9, -0.9, 0.0)
    workspace_max_m: tuple[float, float, float] = (0.9, 0.9, 0.9)
    joint_margin_warn_rad: float = 0.15
    manipulability_warn: float = 0.01
    reach_warn_m: float = 0.80
    shoulder_m: tuple[float, float, float] = (0.0, 0.0, 0.089159)
    envelope: Envelope = field(default_factory=Envelope)

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"safety.mode: expected one of {MODES}, got {self.mode!r}")
        lo, hi = np.asarray(self.workspace_min_m), np.asarray(self.workspace_max_m)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
            raise ValueError(f"safety.workspace_min_m/max_m: expected two 3-vectors with min < max, "
                             f"got {self.workspace_min_m!r}, {self.workspace_max_m!r}")
        for name in ("max_step_m", "max_step_rad", "reach_warn_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"safety.{name}: expected a positive number, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class SafetyVerdict:
    """What the layer decided for one target.

    ``target_pose`` is what may be commanded (the request, clamped in ``enforce`` mode);
    ``refused`` means nothing is to be commanded (hold). ``reasons`` explain the zone and any
    intervention; the numbers are for the step record.
    """

    zone: str
    reasons: tuple[str, ...]
    requested_pose: np.ndarray
    target_pose: np.ndarray
    refused: bool
    clamped: bool
    joint_margin_rad: float
    manipulability: float
    target_reach_m: float
    ik_success: bool
    ik_q: np.ndarray


def _worse(zone: str, other: str) -> str:
    return zone if _ZONE_RANK[zone] >= _ZONE_RANK[other] else other


class SafetyLayer:
    """Classifies a target into a zone and, in ``enforce`` mode, clamps or refuses it."""

    def __init__(self, config: SafetyConfig, kinematics: Kinematics | None = None):
        self.config = config
        self.kinematics = kinematics or Kinematics()

    def _clamp(self, current, requested) -> tuple[np.ndarray, list[str]]:
        cfg = self.config
        notes = []
        target = requested.copy()
        step = target[:3] - current[:3]
        norm = float(np.linalg.norm(step))
        if norm > cfg.max_step_m:
            target[:3] = current[:3] + step * (cfg.max_step_m / norm)
            notes.append(f"step {norm:.3f} m clamped to {cfg.max_step_m} m")
        d_rot = rotvec_delta(target[3:], current[3:])
        angle = float(np.linalg.norm(d_rot))
        if angle > cfg.max_step_rad:
            target[3:] = compose_rotvec(d_rot * (cfg.max_step_rad / angle), current[3:])
            notes.append(f"rotation {angle:.3f} rad clamped to {cfg.max_step_rad} rad")
        boxed = np.clip(target[:3], cfg.workspace_min_m, cfg.workspace_max_m)
        if not np.array_equal(boxed, target[:3]):
            notes.append(f"target {target[:3].round(3).tolist()} m kept inside the workspace box")
            target[:3] = boxed
        return target, notes

    def assess(self, q_now, tcp_pose_now, target_pose) -> SafetyVerdict:
        """Zone of the current joints and of ``target_pose``; clamps/refusal per the mode."""
        cfg = self.config
        kin = self.kinematics
        current = np.asarray(tcp_pose_now, dtype=float).reshape(6)
        requested = np.asarray(target_pose, dtype=float).reshape(6)
        zone, reasons = SAFE, []
        if not (np.all(np.isfinite(requested)) and np.all(np.isfinite(current))):
            return SafetyVerdict(FAILURE, ("non-finite target or state",), requested, current.copy(),
                                 True, False, float("nan"), float("nan"), float("nan"), False,
                                 np.full(kin.nq, np.nan))
        margins = kin.joint_limit_margins(q_now)
        margin = float(margins.min())
        manip = kin.manipulability(q_now)
        if margin < 0:
            zone, reasons = FAILURE, [f"joint {int(margins.argmin())} beyond its limit by {-margin:.3f} rad"]
        elif margin < cfg.joint_margin_warn_rad:
            zone, reasons = WARNING, [f"joint {int(margins.argmin())} within {margin:.3f} rad of its limit"]
        if manip < cfg.manipulability_warn:
            zone = _worse(zone, WARNING)
            reasons.append(f"manipulability {manip:.4f} < {cfg.manipulability_warn}")

        target, clamped = requested, False
        if cfg.mode == "enforce":
            target, notes = self._clamp(current, requested)
            clamped = bool(notes)
            reasons.extend(notes)
        reach = float(np.linalg.norm(target[:3] - np.asarray(cfg.shoulder_m)))
        if reach > cfg.reach_warn_m:
            zone = _worse(zone, WARNING)
            reasons.append(f"target {reach:.3f} m from the shoulder (edge at {cfg.reach_warn_m} m)")
        ik = kin.ik(target, q_now)
        if not ik.success:
            zone = FAILURE
            reasons.append(f"target unreachable (IK residual {ik.position_error_m:.3f} m, "
                           f"{ik.rotation_error_rad:.3f} rad)")
        elif kin.manipulability(ik.q) < cfg.manipulability_warn:
            zone = _worse(zone, WARNING)
            reasons.append("target near a singularity")
        refused = cfg.mode == "enforce" and not ik.success
        if refused:
            reasons.append("refused: holding")
        return SafetyVerdict(zone, tuple(reasons), requested, target if not refused else current.copy(),
                             refused, clamped, margin, manip, reach, ik.success, ik.q)
