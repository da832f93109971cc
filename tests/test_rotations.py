"""The numpy rotation maths against scipy's ``Rotation`` (the reference, and what it replaced on
the robot's command path): random rotations and the edge cases — zero and tiny angles, angles
near and at π, quaternions of any norm and either sign, gimbal lock."""

import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from reconvla_ur5.rotations import (
    compose_rotvec,
    euler_xyz_from_quat,
    matrix_from_quat,
    quat_from_rotvec,
    quat_inverse,
    quat_multiply,
    rotvec_delta,
    rotvec_from_quat,
    slerp_rotvec,
)

TOL = 1e-12


def _unit(rng, n):
    v = rng.standard_normal((n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def rotvecs(seed: int, n: int = 400) -> np.ndarray:
    """Rotation vectors over every range of angle: uniform in [0, π], tiny (1e-12 .. 1e-2,
    either side of the series switch at 1e-3), within 1e-12 .. 1e-2 of π, exactly π, and
    beyond π (up to 3π: the same rotations as shorter vectors the other way)."""
    rng = np.random.default_rng(seed)
    k = n // 6
    angles = np.concatenate([rng.uniform(0, np.pi, n - 5 * k), 10 ** rng.uniform(-12, -2, k),
                             np.pi - 10 ** rng.uniform(-12, -2, k), np.full(k, np.pi),
                             np.pi + 10 ** rng.uniform(-12, -2, k), rng.uniform(np.pi, 3 * np.pi, k)])
    edges = np.array([[0.0, 0.0, 0.0], [1e-12, 0, 0], [0, -1e-12, 0], [np.pi, 0, 0], [0, -np.pi, 0],
                      [0, 0, np.pi], [1e-3, 0, 0], [0, 1e-3 * (1 + 1e-15), 0], [-2 * np.pi, 0, 0]])
    return np.concatenate([_unit(rng, n) * angles[:, None], edges])


def assert_same_rotation(rotvec_a, rotvec_b):
    """Equal rotations whether or not the vectors are (at π, v and -v are one rotation)."""
    np.testing.assert_allclose(Rotation.from_rotvec(rotvec_a).as_matrix(), Rotation.from_rotvec(rotvec_b).as_matrix(),
                               atol=TOL)


def test_quat_from_rotvec_matches_scipy_single_and_stacked():
    v = rotvecs(0)
    expect = Rotation.from_rotvec(v).as_quat()
    np.testing.assert_allclose(quat_from_rotvec(v), expect, rtol=0, atol=TOL)
    np.testing.assert_allclose([quat_from_rotvec(r) for r in v], expect, rtol=0, atol=TOL)
    assert quat_from_rotvec(v[0]).shape == (4,)
    np.testing.assert_array_equal(quat_from_rotvec([0.0, 0.0, 0.0]), [0, 0, 0, 1])
    # Tiny angles keep their direction and size (the series, no 0/0): q ≈ (v/2, 1).
    np.testing.assert_allclose(quat_from_rotvec([3e-12, -4e-12, 0.0]), [1.5e-12, -2e-12, 0.0, 1.0], rtol=1e-12)


def quats(seed: int, n: int = 400) -> np.ndarray:
    """Quaternions of norms 1e-3 .. 1e3 and both signs, plus the w = 0 (angle π) cases whose
    sign scipy fixes by the first non-zero of x, y, z, and near-identities of either sign."""
    rng = np.random.default_rng(seed)
    q = rng.standard_normal((n, 4)) * 10 ** rng.uniform(-3, 3, (n, 1))
    edges = [[0, 0, 0, 1], [0, 0, 0, -1], [0, 0, 0, 2.5], [1, 0, 0, 0], [-1, 0, 0, 0], [0, -1, 0, 0],
             [0, 0, -3, 0], [0, -1, 1, 0], [-1, 1, 0, 0], [1e-13, 0, 0, 1], [1e-13, 0, 0, -1],
             [0, 2e-12, 0, -7], [0.6, 0.8, 0, 1e-12], [0.6, 0.8, 0, -1e-12]]
    return np.concatenate([q, np.array(edges, dtype=float)])


def test_rotvec_from_quat_matches_scipy_for_any_norm_and_sign():
    q = quats(1)
    expect = Rotation.from_quat(q).as_rotvec()
    np.testing.assert_allclose(rotvec_from_quat(q), expect, rtol=0, atol=TOL)
    np.testing.assert_allclose([rotvec_from_quat(x) for x in q], expect, rtol=0, atol=TOL)
    # q and -q: one rotation, one vector; its angle never exceeds π.
    np.testing.assert_allclose(rotvec_from_quat(-q), rotvec_from_quat(q), rtol=0, atol=TOL)
    assert np.all(np.linalg.norm(rotvec_from_quat(q), axis=1) <= np.pi + TOL)
    # At exactly π (w = 0) the sign rule picks the vector: the first non-zero of x, y, z positive.
    np.testing.assert_allclose(rotvec_from_quat([-1.0, 0, 0, 0]), [np.pi, 0, 0], atol=TOL)
    np.testing.assert_allclose(rotvec_from_quat([0, 0, -2.0, 0]), [0, 0, np.pi], atol=TOL)
    np.testing.assert_allclose(rotvec_from_quat([0.0, -1.0, 1.0, 0]), np.pi * np.array([0, 1, -1]) / np.sqrt(2),
                               atol=TOL)


def test_round_trip_of_every_range_of_angle():
    v = rotvecs(2)
    back = rotvec_from_quat(quat_from_rotvec(v))
    np.testing.assert_allclose(back, Rotation.from_rotvec(v).as_rotvec(), rtol=0, atol=TOL)
    assert_same_rotation(back, v)
    short = np.linalg.norm(v, axis=1) < np.pi - 1e-6  # below π the vector itself comes back
    np.testing.assert_allclose(back[short], v[short], rtol=0, atol=1e-11)


@pytest.mark.parametrize("bad", [[0.0, 0.0, 0.0, 0.0], [np.nan, 0, 0, 1], [0, 0, 1], [[1, 0, 0, 0], [0, 0, 0, 0]]])
def test_a_quaternion_without_a_rotation_is_refused(bad):
    with pytest.raises(ValueError, match="non-zero norm"):
        rotvec_from_quat(bad)


def test_composition_and_delta_match_scipy():
    a, b = rotvecs(3), rotvecs(4)
    ra, rb = Rotation.from_rotvec(a), Rotation.from_rotvec(b)
    np.testing.assert_allclose(compose_rotvec(a, b), (ra * rb).as_rotvec(), rtol=0, atol=TOL)
    np.testing.assert_allclose(rotvec_delta(a, b), (ra * rb.inv()).as_rotvec(), rtol=0, atol=TOL)
    np.testing.assert_allclose([compose_rotvec(x, y) for x, y in zip(a, b)], (ra * rb).as_rotvec(), rtol=0, atol=TOL)
    # The delta undoes the composition: R(delta(a, b)) · R(b) = R(a).
    assert_same_rotation(compose_rotvec(rotvec_delta(a, b), b), a)
    np.testing.assert_allclose(rotvec_delta(a, a), 0.0, atol=TOL)
    # Order matters: R(a)·R(b) is b first, then a.
    x, z = [np.pi / 2, 0, 0], [0, 0, np.pi / 2]
    np.testing.assert_allclose(Rotation.from_rotvec(compose_rotvec(z, x)).apply([0, 1, 0]), [0, 0, 1], atol=TOL)


def test_quaternion_product_and_inverse_match_scipy():
    p, q = quats(5), quats(6)
    pu, qu = (x / np.linalg.norm(x, axis=1, keepdims=True) for x in (p, q))
    expect = (Rotation.from_quat(p) * Rotation.from_quat(q)).as_quat()
    got = quat_multiply(pu, qu)
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=TOL)
    np.testing.assert_allclose(got * np.sign(np.sum(got * expect, axis=1))[:, None], expect, rtol=0, atol=TOL)
    np.testing.assert_allclose(quat_inverse(pu), Rotation.from_quat(p).inv().as_quat(), rtol=0, atol=TOL)
    np.testing.assert_allclose(rotvec_from_quat(quat_multiply(pu, quat_inverse(pu))), 0.0, atol=TOL)


def test_slerp_matches_scipy_from_small_to_near_pi_arcs():
    rng = np.random.default_rng(7)
    alphas = np.concatenate([np.arange(1, 13) / 12, [1e-9, 0.5 + 1e-12]])
    starts, ends = rotvecs(8, 60), rotvecs(9, 60)
    # Arcs of every length: the random pairs, a zero arc, a tiny one and one within 1e-9 of π.
    near_pi = compose_rotvec(_unit(rng, 1)[0] * (np.pi - 1e-9), starts[0])
    starts = np.concatenate([starts, starts[:3]])
    ends = np.concatenate([ends, [starts[1], compose_rotvec([1e-11, 0, 0], starts[2]), near_pi]])
    for s, e in zip(starts, ends):
        expect = Slerp([0.0, 1.0], Rotation.from_rotvec([s, e]))(alphas).as_rotvec()
        got = slerp_rotvec(s, e, alphas)
        assert got.shape == (alphas.size, 3)
        np.testing.assert_allclose(got, expect, rtol=0, atol=TOL)
        assert_same_rotation(got[11], e)  # α = 1 ends at the target


def test_matrix_matches_scipy_and_rotates_vectors_the_same():
    q = Rotation.from_quat(quats(10)).as_quat()  # scipy's own unit quaternions
    m = matrix_from_quat(q)
    np.testing.assert_allclose(m, Rotation.from_quat(q).as_matrix(), rtol=0, atol=TOL)
    np.testing.assert_allclose(m @ np.swapaxes(m, -1, -2), np.broadcast_to(np.eye(3), m.shape), atol=TOL)
    d = np.array([0.3, -0.5, 0.81])
    np.testing.assert_allclose(matrix_from_quat(q[3]) @ d, Rotation.from_quat(q[3]).apply(d), rtol=0, atol=TOL)
    assert matrix_from_quat(q[0]).shape == (3, 3)


def test_euler_xyz_matches_scipy_including_gimbal_lock():
    rng = np.random.default_rng(11)
    angles = np.column_stack([rng.uniform(-np.pi, np.pi, 300), rng.uniform(-np.pi / 2, np.pi / 2, 300),
                              rng.uniform(-np.pi, np.pi, 300)])
    locked = np.array([[0.4, np.pi / 2, -0.3], [1.2, -np.pi / 2, 0.5], [0.1, np.pi / 2 - 1e-9, 0.0]])
    q = np.concatenate([Rotation.from_euler("xyz", angles).as_quat(), Rotation.from_euler("xyz", locked).as_quat(),
                        Rotation.from_rotvec(rotvecs(12)).as_quat()])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # scipy warns on gimbal lock
        expect = Rotation.from_quat(q).as_euler("xyz")
    got = euler_xyz_from_quat(q)
    np.testing.assert_allclose(got, expect, rtol=0, atol=TOL)
    np.testing.assert_allclose(got[:300], angles, rtol=0, atol=1e-9)  # the angles that made them
    # Locked or not, the angles give back the rotation.
    np.testing.assert_allclose(Rotation.from_euler("xyz", got).as_matrix(), Rotation.from_quat(q).as_matrix(),
                               atol=1e-9)
