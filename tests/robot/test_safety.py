"""Safety zones, enforce-mode clamps and refusals, observe mode, and the last check."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from reconvla_ur5.robot.safety import (FAILURE, SAFE, WARNING, SafetyConfig, SafetyLayer, UnsafeCommand,
                                       check_sendable)

Q_HOME = np.array([0.1, -1.4, 1.6, -1.8, -1.57, 0.2])


def layer(kin, **kw):
    return SafetyLayer(SafetyConfig(**kw), kin)


def test_small_step_is_safe_and_unchanged(kin):
    pose = kin.fk(Q_HOME)
    target = pose + [0.01, 0, 0, 0, 0, 0]
    v = layer(kin).assess(Q_HOME, pose, target)
    assert v.zone == SAFE and not v.refused and not v.clamped and v.ik_success
    np.testing.assert_array_equal(v.target_pose, target)


def test_enforce_clamps_step_rotation_and_box(kin):
    pose = kin.fk(Q_HOME)
    target = pose.copy()
    target[:3] += [0.2, 0, 0]
    target[3:] = (Rotation.from_rotvec([0, 0, 1.0]) * Rotation.from_rotvec(pose[3:])).as_rotvec()
    v = layer(kin, max_step_m=0.05, max_step_rad=0.2).assess(Q_HOME, pose, target)
    assert v.clamped and not v.refused
    assert np.linalg.norm(v.target_pose[:3] - pose[:3]) == pytest.approx(0.05)
    d_rot = Rotation.from_rotvec(v.target_pose[3:]) * Rotation.from_rotvec(pose[3:]).inv()
    assert d_rot.magnitude() == pytest.approx(0.2)
    boxed = layer(kin, workspace_max_m=(0.9, 0.9, pose[2] - 0.01)).assess(Q_HOME, pose, pose)
    assert boxed.clamped and boxed.target_pose[2] == pytest.approx(pose[2] - 0.01)


def test_unreachable_target_is_refused_in_enforce_and_passed_in_observe(kin):
    pose = kin.fk(Q_HOME)
    far = pose.copy()
    far[:3] = [1.05, 0.1, 0.2]
    # A box and step large enough that only reachability decides.
    big = dict(max_step_m=2.0, workspace_min_m=(-2, -2, -2), workspace_max_m=(2, 2, 2))
    v = layer(kin, **big).assess(Q_HOME, pose, far)
    assert v.zone == FAILURE and v.refused and not v.ik_success
    np.testing.assert_array_equal(v.target_pose, pose)
    assert any("unreachable" in r for r in v.reasons)
    o = layer(kin, mode="observe").assess(Q_HOME, pose, far)
    assert o.zone == FAILURE and not o.refused and not o.clamped
    np.testing.assert_array_equal(o.target_pose, far)


def test_reach_edge_and_joint_margin_are_warnings(kin):
    pose = kin.fk(Q_HOME)
    v = layer(kin, reach_warn_m=0.3).assess(Q_HOME, pose, pose)
    assert v.zone == WARNING and any("edge" in r for r in v.reasons)
    q = Q_HOME.copy()
    q[2] = np.pi - 0.05
    w = layer(kin).assess(q, kin.fk(q), kin.fk(q))
    assert w.zone in (WARNING, FAILURE) and any("of its limit" in r for r in w.reasons)


def test_nan_target_is_a_refused_failure(kin):
    pose = kin.fk(Q_HOME)
    v = layer(kin, mode="observe").assess(Q_HOME, pose, [np.nan] * 6)
    assert v.zone == FAILURE and v.refused


@pytest.mark.parametrize("pose", [[np.nan, 0, 0.3, 0, 0, 0], [0.3, np.inf, 0.3, 0, 0, 0], [1.5, 0, 0.3, 0, 0, 0],
                                  [0.3, 0, -1.0, 0, 0, 0], [0.3, 0, 0.3, 7, 0, 0], [0.3, 0, 0.3]])
def test_check_sendable_rejects(pose):
    with pytest.raises(UnsafeCommand):
        check_sendable(pose)


def test_check_sendable_checks_grip_and_servo_parameters():
    ok = [0.4, 0.1, 0.3, 3.1, 0, 0]
    np.testing.assert_array_equal(check_sendable(ok, 0.5, servo=(0.5, 0.5, 0.008, 0.1, 300)), ok)
    with pytest.raises(UnsafeCommand, match="grip"):
        check_sendable(ok, 1.5)
    with pytest.raises(UnsafeCommand, match="servoL"):
        check_sendable(ok, servo=(0.5, 0.5, 0.008, 0.5, 300))
    with pytest.raises(UnsafeCommand, match="servoL"):
        check_sendable(ok, servo=(0.5, 0.5, float("nan"), 0.1, 300))


def test_bad_config_is_a_clear_error():
    with pytest.raises(ValueError, match="safety.mode"):
        SafetyConfig(mode="off")
    with pytest.raises(ValueError, match="workspace"):
        SafetyConfig(workspace_min_m=(0, 0, 1), workspace_max_m=(1, 1, 0.5))
