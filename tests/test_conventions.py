"""The 8-D state and 7-D action helpers against scipy's rotations, on known poses."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from reconvla_ur5.conventions import (IDENTITY_XYZW, TOOL_DOWN_REFERENCE_XYZW, action_from_target,
                                      canonical_quat_xyzw, state_from_tcp_pose, target_from_action,
                                      tcp_pose_from_state)
from reconvla_ur5.twin.constants import HOME_Q_RAD


def test_state_layout_and_design_sign_with_identity_reference():
    # A rotation of 200 deg about z: scipy's quaternion for it has qw < 0 before canonicalising.
    rotvec = Rotation.from_euler("z", 200, degrees=True).as_rotvec()
    s = state_from_tcp_pose([0.4, -0.1, 0.3, *rotvec], 0.25, quat_ref_xyzw=IDENTITY_XYZW)
    assert s.dtype == np.float32 and s.shape == (8,)
    np.testing.assert_allclose(s[:3], [0.4, -0.1, 0.3], atol=1e-7)
    assert s[6] >= 0 and s[7] == pytest.approx(0.25)
    assert Rotation.from_quat(s[3:7]).approx_equal(Rotation.from_rotvec(rotvec), atol=1e-6)
    np.testing.assert_allclose(canonical_quat_xyzw([0, 0, 0.6, -0.8], IDENTITY_XYZW), [0, 0, -0.6, 0.8])


def test_tool_down_state_does_not_flip_under_noise():
    """Tool-down poses have qw = 0: qw >= 0 flips the whole quaternion on noise, the reference does not."""
    from reconvla_ur5.robot.kinematics import Kinematics

    home = Kinematics(tool_offset=[0, 0, 0.145, 0, 0, 0], base_frame="base").fk(HOME_Q_RAD)
    assert abs(np.dot(Rotation.from_rotvec(home[3:]).as_quat(), TOOL_DOWN_REFERENCE_XYZW)) > 0.999
    down = Rotation.from_rotvec(home[3:])
    tilt_a = (Rotation.from_euler("x", 1e-3) * down).as_rotvec()    # two poses 2 mrad apart, on
    tilt_b = (Rotation.from_euler("x", -1e-3) * down).as_rotvec()   # either side of the qw = 0 boundary
    sa, sb = (state_from_tcp_pose([0.4, 0, 0.3, *r], 0.0) for r in (tilt_a, tilt_b))
    assert np.linalg.norm(sa[3:7] - sb[3:7]) < 2e-3
    fa, fb = (state_from_tcp_pose([0.4, 0, 0.3, *r], 0.0, IDENTITY_XYZW) for r in (tilt_a, tilt_b))
    assert np.linalg.norm(fa[3:7] - fb[3:7]) > 1.9       # what qw >= 0 would have done
    # Any heading within 90 deg of home stays well inside the reference's hemisphere.
    for yaw in np.radians([-90, -45, 0, 45, 90]):
        q = state_from_tcp_pose([0.4, 0, 0.3, *(Rotation.from_euler("z", yaw) * down).as_rotvec()], 0.0)[3:7]
        assert np.dot(q, TOOL_DOWN_REFERENCE_XYZW) > 0.7


def test_state_round_trip_and_grip_clip():
    pose = np.array([0.5, 0.2, 0.1, 2.9, 0.3, -0.4])   # near-π rotation vector
    s = state_from_tcp_pose(pose, 1.3)
    assert s[7] == 1.0
    back, grip = tcp_pose_from_state(s)
    assert grip == 1.0
    np.testing.assert_allclose(back[:3], pose[:3], atol=1e-6)
    assert Rotation.from_rotvec(back[3:]).approx_equal(Rotation.from_rotvec(pose[3:]), atol=1e-5)


def test_action_applies_left_multiplied_rotation():
    pose = np.array([0.45, 0.0, 0.3, np.pi, 0.0, 0.0])           # pointing down
    target = np.concatenate([[0.47, 0.01, 0.28],
                             (Rotation.from_euler("z", 0.1) * Rotation.from_rotvec(pose[3:])).as_rotvec()])
    a = action_from_target(pose, target, 1.0)
    assert a.shape == (7,) and a.dtype == np.float32
    np.testing.assert_allclose(a[:3], [0.02, 0.01, -0.02], atol=1e-6)
    np.testing.assert_allclose(a[3:6], [0, 0, 0.1], atol=1e-6)   # a base-frame yaw of 0.1 rad
    back, grip = target_from_action(pose, a)
    np.testing.assert_allclose(back[:3], target[:3], atol=1e-6)
    assert Rotation.from_rotvec(back[3:]).approx_equal(Rotation.from_rotvec(target[3:]), atol=1e-6)
    assert grip == 1.0


@pytest.mark.parametrize("bad", [[0, 0, 0, 0, 0], [0, 0, np.nan, 0, 0, 0], "pose"])
def test_bad_pose_is_rejected(bad):
    with pytest.raises(ValueError, match="tcp_pose_base"):
        state_from_tcp_pose(bad, 0.0)


def test_bad_action_and_state_are_rejected():
    with pytest.raises(ValueError, match="action"):
        target_from_action([0.4, 0, 0.3, 0, 0, 0], [0, 0, 0, 0, 0, np.inf, 0])
    with pytest.raises(ValueError, match="state"):
        tcp_pose_from_state(np.zeros(7))
