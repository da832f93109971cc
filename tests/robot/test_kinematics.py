"""Pinocchio kinematics checked against the UR5's DH parameters and finite differences."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from reconvla_ur5.robot.kinematics import Kinematics

D1, A2, A3, D4, D5, D6 = 0.089159, 0.425, 0.39225, 0.10915, 0.09465, 0.0823
Q_HOME = np.array([0.1, -1.4, 1.6, -1.8, -1.57, 0.2])


def dh_fk(q):
    """Standard UR DH forward kinematics; ROS's base_link is the DH base turned π about z."""
    a = [0, -A2, -A3, 0, 0, 0]
    d = [D1, 0, 0, D4, D5, D6]
    alpha = [np.pi / 2, 0, 0, np.pi / 2, -np.pi / 2, 0]
    t = np.diag([-1.0, -1.0, 1.0, 1.0])
    for i in range(6):
        ct, st, ca, sa = np.cos(q[i]), np.sin(q[i]), np.cos(alpha[i]), np.sin(alpha[i])
        t = t @ np.array([[ct, -st * ca, st * sa, a[i] * ct], [st, ct * ca, -ct * sa, a[i] * st],
                          [0, sa, ca, d[i]], [0, 0, 0, 1]])
    return t


@pytest.mark.parametrize("seed", range(5))
def test_fk_matches_dh(kin, seed):
    q = np.random.default_rng(seed).uniform(-np.pi, np.pi, 6)
    pose = kin.fk(q)
    t = dh_fk(q)
    np.testing.assert_allclose(pose[:3], t[:3, 3], atol=1e-6)
    r = Rotation.from_rotvec(pose[3:]).as_matrix()
    # tool0 and the DH flange differ by a fixed rotation; compare frames through it.
    offset = r.T @ t[:3, :3]
    q2 = np.random.default_rng(seed + 100).uniform(-np.pi, np.pi, 6)
    np.testing.assert_allclose(Rotation.from_rotvec(kin.fk(q2)[3:]).as_matrix() @ offset,
                               dh_fk(q2)[:3, :3], atol=1e-6)


def test_fk_results_are_copies(kin):
    first = kin.fk(Q_HOME)
    kept = first.copy()
    kin.fk(Q_HOME + 0.5)
    np.testing.assert_array_equal(first, kept)


def test_jacobian_matches_finite_differences(kin):
    pose = kin.fk(Q_HOME)
    eps = 1e-6
    numeric = np.zeros((6, 6))
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = eps
        p2 = kin.fk(Q_HOME + dq)
        numeric[:3, i] = (p2[:3] - pose[:3]) / eps
        numeric[3:, i] = (Rotation.from_rotvec(p2[3:]) * Rotation.from_rotvec(pose[3:]).inv()).as_rotvec() / eps
    np.testing.assert_allclose(kin.jacobian(Q_HOME), numeric, atol=1e-5)


def test_tool_offset_moves_the_tcp_along_tool_z(kin):
    k = Kinematics(tool_offset=[0, 0, 0.15, 0, 0, 0])
    base = kin.fk(Q_HOME)
    z_axis = Rotation.from_rotvec(base[3:]).as_matrix()[:, 2]
    np.testing.assert_allclose(k.fk(Q_HOME)[:3], base[:3] + 0.15 * z_axis, atol=1e-9)


def test_manipulability_is_product_of_singular_values_and_vanishes_at_wrist_singularity(kin):
    s = np.linalg.svd(kin.jacobian(Q_HOME), compute_uv=False)
    assert kin.manipulability(Q_HOME) == pytest.approx(np.prod(s), rel=1e-9)
    singular = Q_HOME.copy()
    singular[4] = 0.0  # wrist 2 at zero aligns wrist 1 and wrist 3
    assert kin.manipulability(singular) < 1e-6 < kin.manipulability(Q_HOME)


def test_joint_limit_margins(kin):
    q = np.array([0.0, 0.0, 3.0, 0.0, 0.0, 6.5])
    margins = kin.joint_limit_margins(q)
    assert margins[2] == pytest.approx(np.pi - 3.0)
    assert margins[5] == pytest.approx(2 * np.pi - 6.5) and margins[5] < 0


def test_ik_reaches_a_nearby_target_and_refuses_a_far_one(kin):
    target = kin.fk(Q_HOME)
    target[:3] += [0.05, -0.03, 0.04]
    result = kin.ik(target, Q_HOME)
    assert result.success
    np.testing.assert_allclose(kin.fk(result.q)[:3], target[:3], atol=1e-4)
    far = target.copy()
    far[:3] = [1.1, 0.0, 0.3]
    assert not kin.ik(far, Q_HOME).success


def test_bad_joint_vector_is_a_clear_error(kin):
    with pytest.raises(ValueError, match="q: expected 6"):
        kin.fk([0, 0, np.nan, 0, 0, 0])
