"""The conventions every part relies on, stated once: action and state layout, cameras, the
state encoding and its quaternion sign rule. ``docs/conventions.md`` is the prose version.

- a TCP pose is ur_rtde's ``[x, y, z, rx, ry, rz]`` in the robot base frame (metres,
  rotation vector in radians);
- action, 7-D (:data:`ACTION_NAMES`): ``[dx, dy, dz, drx, dry, drz, grip]`` in the base
  frame; the target pose is ``(p + dp, exp(dr) · R)``, ``grip`` an absolute command in
  [0, 1] (0 open, 1 closed). The first :data:`POSE_DIMS` components are the pose delta;
- state, 8-D (:data:`STATE_NAMES`): ``[x, y, z, qx, qy, qz, qw, grip]``, the TCP orientation
  in the base frame as a unit quaternion with its sign fixed (q and -q are one rotation;
  without this SMD spikes on a sign flip), ``grip`` the gripper position in [0, 1] on the
  action's scale (0 open, 1 closed: Robotiq position / 255);
- cameras (:data:`CAMERAS`): ``scene`` (fixed, over the table) and ``wrist``.

One helper per direction, shared by the recorder, the control loop and the monitors.

The sign. A literal ``qw >= 0`` flips exactly where this application works: every tool-down
orientation (gripper pointing at the table, any heading) is a rotation by π, so its ``qw``
is 0 and measurement noise alone flips the sign of the whole quaternion from one frame to
the next. The rule kept here is the same idea with a reference: the sign makes
``q · q_ref >= 0``. With ``q_ref`` the identity it *is* ``qw >= 0``; the default ``q_ref``
is :data:`TOOL_DOWN_REFERENCE_XYZW`, the twin's home orientation (tool pointing down), so
the flip boundary lies 180° of rotation away from any tool-down pose instead of on it. A
cell whose nominal tool orientation differs passes its own ``quat_ref_xyzw`` — a
configuration, not another encoding.
"""

from __future__ import annotations

import math

import numpy as np

from reconvla_ur5.rotations import (
    compose_rotvec,
    quat_from_rotvec,
    rotvec_delta,
    rotvec_from_quat,
)

ACTION_NAMES = ("dx", "dy", "dz", "drx", "dry", "drz", "grip")
STATE_NAMES = ("x", "y", "z", "qx", "qy", "qz", "qw", "grip")
ACTION_DIM, STATE_DIM = len(ACTION_NAMES), len(STATE_NAMES)
POSE_DIMS = 6  # the pose-delta part of an action; after it comes the grip command
GRIP_INDEX = ACTION_NAMES.index("grip")
CAMERAS = ("scene", "wrist")
# The sim cell's home orientation (twin.constants.HOME_Q_RAD): tool z along -z of the base,
# the gripper's closing axis along -y; a rotation by π about (1, -1, 0)/√2.
TOOL_DOWN_REFERENCE_XYZW = (math.sqrt(0.5), -math.sqrt(0.5), 0.0, 0.0)
IDENTITY_XYZW = (0.0, 0.0, 0.0, 1.0)


def _finite(value, n: int, name: str, form: str) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        v = np.empty(0)
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: expected {n} finite numbers {form}, got {value!r}")
    return v


def _pose6(tcp_pose_base, name: str) -> np.ndarray:
    return _finite(tcp_pose_base, 6, name, "[x, y, z, rx, ry, rz]")


def canonical_quat_xyzw(quat_xyzw, quat_ref_xyzw=TOOL_DOWN_REFERENCE_XYZW) -> np.ndarray:
    """The unit quaternion ``[qx, qy, qz, qw]`` of the two signs with ``q · q_ref >= 0``.

    ``quat_ref_xyzw = IDENTITY_XYZW`` gives the literal ``qw >= 0``.
    """
    q = np.asarray(quat_xyzw, dtype=float).reshape(4)
    q = q / np.linalg.norm(q)
    return -q if float(np.dot(q, quat_ref_xyzw)) < 0 else q


def state_from_tcp_pose(tcp_pose_base, grip: float, quat_ref_xyzw=TOOL_DOWN_REFERENCE_XYZW) -> np.ndarray:
    """8-D state ``[x, y, z, qx, qy, qz, qw, grip]`` (float32) from a TCP pose and the grip.

    ``grip`` is the gripper position in [0, 1] (0 open, 1 closed); values outside are
    clipped, since a gripper's reported position can overshoot its range by a count or two.
    The quaternion's sign: :func:`canonical_quat_xyzw` with ``quat_ref_xyzw``.
    """
    pose = _pose6(tcp_pose_base, "tcp_pose_base")
    grip = float(grip)
    if not np.isfinite(grip):
        raise ValueError(f"grip: expected a finite position in [0, 1] (0 open, 1 closed), got {grip!r}")
    quat = canonical_quat_xyzw(quat_from_rotvec(pose[3:]), quat_ref_xyzw)
    return np.concatenate([pose[:3], quat, [np.clip(grip, 0.0, 1.0)]]).astype(np.float32)


def tcp_pose_from_state(state) -> tuple[np.ndarray, float]:
    """The inverse of :func:`state_from_tcp_pose`: ``(tcp_pose_base (6,), grip)``."""
    s = _finite(state, STATE_DIM, "state", "[x, y, z, qx, qy, qz, qw, grip]")
    return np.concatenate([s[:3], rotvec_from_quat(s[3:7])]), float(s[7])


def action_from_target(tcp_pose_base, target_pose_base, grip: float) -> np.ndarray:
    """7-D action (float32) that takes the TCP from ``tcp_pose_base`` to ``target_pose_base``.

    Position difference in the base frame, and the rotation vector of ``R_target · R_tcpᵀ``
    (a base-frame rotation applied on the left, as :func:`target_from_action` applies it).
    """
    pose = _pose6(tcp_pose_base, "tcp_pose_base")
    target = _pose6(target_pose_base, "target_pose_base")
    r_delta = rotvec_delta(target[3:], pose[3:])
    return np.concatenate([target[:3] - pose[:3], r_delta, [float(grip)]]).astype(np.float32)


def target_from_action(tcp_pose_base, action) -> tuple[np.ndarray, float]:
    """The commanded ``(target_pose_base (6,), grip)`` of a 7-D action taken at ``tcp_pose_base``."""
    pose = _pose6(tcp_pose_base, "tcp_pose_base")
    a = _finite(action, ACTION_DIM, "action", "[dx, dy, dz, drx, dry, drz, grip]")
    return np.concatenate([pose[:3] + a[:3], compose_rotvec(a[3:6], pose[3:])]), float(a[6])
