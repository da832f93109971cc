"""Rotation maths on rotation vectors (ur_rtde's ``[rx, ry, rz]``, radians) and unit
quaternions ``[x, y, z, w]`` (scalar last, the state's layout): the few operations the
application needs, in plain numpy, so that ``run`` does not import ``scipy.spatial`` (a
quarter of a second of start-up).

The formulas, small-angle series and sign rule are ``scipy.spatial.transform.Rotation``'s,
in its order of operations: the robot's commands and the safety checks come out as they did
with scipy, bit for bit on every input compared (``tests/test_rotations.py`` holds them to
1e-12 of scipy). Every function takes a single value or a stack of them (leading axes).
"""

from __future__ import annotations

import numpy as np

_SERIES_BELOW_RAD = 1e-3  # angles this small use the series of sin(θ/2)/θ and θ/sin(θ/2): no 0/0


def _norm3(v: np.ndarray) -> np.ndarray:
    return np.sqrt(v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1] + v[..., 2] * v[..., 2])


def quat_from_rotvec(rotvec) -> np.ndarray:
    """The unit quaternion(s) ``(..., 4)`` of rotation vector(s) ``(..., 3)``."""
    v = np.asarray(rotvec, dtype=float)
    angle = _norm3(v)
    small = angle <= _SERIES_BELOW_RAD
    a2 = angle * angle
    scale = np.where(small, 0.5 - a2 / 48 + a2 * a2 / 3840, np.sin(angle / 2) / np.where(small, 1.0, angle))
    return np.concatenate([v * scale[..., None], np.cos(angle / 2)[..., None]], axis=-1)


def _normalised(quat_xyzw) -> np.ndarray:
    q = np.asarray(quat_xyzw, dtype=float)
    norm = np.sqrt(np.sum(q * q, axis=-1, keepdims=True)) if q.shape[-1:] == (4,) else np.zeros(0)
    if not (norm.size and 0 < norm.min() and norm.max() < np.inf):  # NaN fails both
        raise ValueError(f"expected quaternions [x, y, z, w] of non-zero norm, got {q.tolist()!r}")
    return q / norm


def rotvec_from_quat(quat_xyzw) -> np.ndarray:
    """The rotation vector(s) ``(..., 3)`` of quaternion(s) ``(..., 4)``, normalised first (any
    non-zero norm; ``ValueError`` on zero). Its angle lies in [0, π]; q and -q give the same."""
    q = _normalised(quat_xyzw)
    # The sign whose first non-zero of w, x, y, z is positive (w > 0 but at π): angle in [0, π].
    wxyz = q[..., [3, 0, 1, 2]]
    lead = np.take_along_axis(wxyz, np.argmax(wxyz != 0, axis=-1)[..., None], axis=-1)
    q = np.where(lead < 0, -q, q)
    angle = 2 * np.arctan2(_norm3(q), q[..., 3])
    small = angle <= _SERIES_BELOW_RAD
    a2 = angle * angle
    scale = np.where(small, 2 + a2 / 12 + 7 * a2 * a2 / 2880,
                     angle / np.where(small, 1.0, np.sin(angle / 2)))
    return scale[..., None] * q[..., :3]


def quat_multiply(p_xyzw, q_xyzw) -> np.ndarray:
    """The Hamilton product ``p · q``: the rotation ``q`` then ``p`` (unit up to rounding when
    both are; :func:`rotvec_from_quat` normalises)."""
    p, q = np.asarray(p_xyzw, dtype=float), np.asarray(q_xyzw, dtype=float)
    px, py, pz, pw = (p[..., i] for i in range(4))
    qx, qy, qz, qw = (q[..., i] for i in range(4))
    return np.stack([pw * qx + qw * px + (py * qz - pz * qy),
                     pw * qy + qw * py + (pz * qx - px * qz),
                     pw * qz + qw * pz + (px * qy - py * qx),
                     pw * qw - px * qx - py * qy - pz * qz], axis=-1)


def quat_inverse(quat_xyzw) -> np.ndarray:
    """The inverse of a unit quaternion: its conjugate."""
    return np.asarray(quat_xyzw, dtype=float) * np.array([-1.0, -1.0, -1.0, 1.0])


def compose_rotvec(a, b) -> np.ndarray:
    """The rotation vector of ``R(a) · R(b)`` (``b`` applied first)."""
    return rotvec_from_quat(quat_multiply(quat_from_rotvec(a), quat_from_rotvec(b)))


def rotvec_delta(target, current) -> np.ndarray:
    """The rotation vector of ``R(target) · R(current)ᵀ``: the base-frame rotation that takes
    ``current`` to ``target`` (applied on the left)."""
    return rotvec_from_quat(quat_multiply(quat_from_rotvec(target), quat_inverse(quat_from_rotvec(current))))


def slerp_rotvec(start, end, alphas) -> np.ndarray:
    """Rotation vectors ``(n, 3)`` at fractions ``alphas`` (n,) of the way from ``start`` to
    ``end`` (3,) along the shortest arc: ``R(start) · exp(α · log(R(start)ᵀ R(end)))``."""
    q0 = quat_from_rotvec(start)
    step = rotvec_from_quat(quat_multiply(quat_inverse(q0), quat_from_rotvec(end)))
    alphas = np.asarray(alphas, dtype=float).reshape(-1, 1)
    return rotvec_from_quat(quat_multiply(q0, quat_from_rotvec(step * alphas)))


def matrix_from_quat(quat_xyzw) -> np.ndarray:
    """The rotation matrix (matrices) ``(..., 3, 3)`` of unit quaternion(s) ``(..., 4)``."""
    q = np.asarray(quat_xyzw, dtype=float)
    x, y, z, w = (q[..., i] for i in range(4))
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    m = np.stack([x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw),
                  2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw),
                  2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2], axis=-1)
    return m.reshape(*q.shape[:-1], 3, 3)


def euler_xyz_from_quat(quat_xyzw) -> np.ndarray:
    """Extrinsic x-y-z angles ``(..., 3)`` in radians (``R = Rz(c) · Ry(b) · Rx(a)``; scipy's
    ``as_euler("xyz")``), each in [-π, π], ``b`` in [-π/2, π/2]. At gimbal lock (``|b| = π/2``
    within 1e-7) ``c`` is 0 and ``a`` carries the whole turn about the locked axis."""
    q = np.asarray(quat_xyzw, dtype=float)
    x, y, z, w = (q[..., i] for i in range(4))
    # Bernardes & Viollet (2022), the asymmetric sequence (i, j, k) = (x, y, z), as scipy.
    a, b, c, d = w - y, x + z, y + w, z - x
    half_sum, half_diff = np.arctan2(b, a), np.arctan2(d, c)
    middle = 2 * np.arctan2(np.hypot(c, d), np.hypot(a, b))
    near_0, near_pi = np.abs(middle) <= 1e-7, np.abs(middle - np.pi) <= 1e-7
    locked = near_0 | near_pi
    first = np.where(locked, np.where(near_0, 2 * half_sum, -2 * half_diff), half_sum - half_diff)
    third = np.where(locked, 0.0, half_sum + half_diff)
    angles = np.stack([first, middle - np.pi / 2, third], axis=-1)
    return np.where(angles < -np.pi, angles + 2 * np.pi, np.where(angles > np.pi, angles - 2 * np.pi, angles))
