"""The safety layer at its boundaries: every envelope limit exactly at and just beyond, each
SafetyConfig field, clamps measured independently with scipy's Rotation, zone escalation,
the verdict's numbers against the Kinematics object, refusal and observe mode."""

import math
import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from reconvla_ur5.robot.kinematics import Kinematics
from reconvla_ur5.robot.safety import (
    FAILURE,
    SAFE,
    WARNING,
    Envelope,
    SafetyConfig,
    SafetyLayer,
    UnsafeCommand,
    check_sendable,
)

Q_HOME = np.array([0.1, -1.4, 1.6, -1.8, -1.57, 0.2])
OK_POSE = [0.4, 0.1, 0.3, 0.0, 3.1, 0.0]
OK_SERVO = (0.5, 0.5, 0.008, 0.1, 300.0)  # speed, acceleration, time, lookahead, gain


def up(x):
    return np.nextafter(x, math.inf)


def down(x):
    return np.nextafter(x, -math.inf)


def layer(kin, **kw):
    return SafetyLayer(SafetyConfig(**kw), kin)


def assess(kin, q, current, target, **kw):
    v = layer(kin, **kw).assess(q, current, target)
    assert all(isinstance(r, str) for r in v.reasons)  # every reason is readable text
    return v


def dyadic_pose(kin, q=Q_HOME):
    """FK(q) with the position rounded to 1/64 m: sums and norms of such numbers are exact."""
    pose = kin.fk(q)
    pose[:3] = np.round(pose[:3] * 64) / 64
    return pose


# -- check_sendable -----------------------------------------------------------------------

@pytest.mark.parametrize("pose", [
    [1.2, 0, 0, 0, 0, 0],             # radius exactly max_radius_m
    [0, 0.72, 0.96, 0, 0, 0],         # radius 1.2 as a 3-4-5 triangle
    [0.3, 0, -0.5, 0, 0, 0],          # z exactly min_z_m
    [0.3, 0, 0.3, 2 * np.pi, 0, 0],   # rotation-vector norm exactly 2π
])
def test_envelope_accepts_its_limits(pose):
    np.testing.assert_array_equal(check_sendable(pose), pose)


@pytest.mark.parametrize("pose, message", [
    ([up(1.2), 0, 0, 0, 0, 0], "outside the envelope"),
    ([0.3, 0, down(-0.5), 0, 0, 0], "outside the envelope"),
    ([0.3, 0, 0.3, up(2 * np.pi), 0, 0], "norm > 2π"),
    ([0.3, 0, 0.3, 0, 0, 7.0], "norm > 2π"),
    ([0.3, 0, 0.3, 0, 0, np.nan], "6 finite numbers"),
    ([0.3, 0, 0.3, 0, 0], "6 finite numbers"),
])
def test_envelope_rejects_just_beyond(pose, message):
    with pytest.raises(UnsafeCommand, match=message):
        check_sendable(pose)


def test_envelope_fields_are_the_ones_used():
    env = Envelope(max_radius_m=0.5, min_z_m=0.2)
    np.testing.assert_array_equal(check_sendable([0.3, 0, 0.4, 0, 0, 0], envelope=env), [0.3, 0, 0.4, 0, 0, 0])
    for pose in ([0.3, 0, 0.41, 0, 0, 0], [0.3, 0, 0.19, 0, 0, 0]):
        with pytest.raises(UnsafeCommand, match=r"radius <= 0\.5 m, z >= 0\.2 m"):
            check_sendable(pose, envelope=env)


def test_sendable_pose_comes_back_as_6_floats():
    out = check_sendable(np.array([[0], [0], [1], [0], [0], [0]]))  # an integer column vector
    assert out.dtype == np.float64 and out.shape == (6,)
    np.testing.assert_array_equal(out, [0, 0, 1, 0, 0, 0])


def test_rejections_quote_the_offending_numbers_in_mm():
    with pytest.raises(UnsafeCommand, match=re.escape("pose [1.235, 0.0, 0.3] m is outside")):
        check_sendable([1.23456, 0, 0.3, 0, 0, 0])
    with pytest.raises(UnsafeCommand, match=re.escape("rotation vector [7.123, 0.0, 0.0] has")):
        check_sendable([0.3, 0, 0.3, 7.12345, 0, 0])


@pytest.mark.parametrize("grip", [0.0, 1.0, 0.5])
def test_grip_limits_are_allowed(grip):
    check_sendable(OK_POSE, grip)


@pytest.mark.parametrize("grip", [down(0.0), -0.1, up(1.0), 2.0, np.nan, np.inf])
def test_grip_beyond_its_limits_is_refused(grip):
    with pytest.raises(UnsafeCommand, match="grip"):
        check_sendable(OK_POSE, grip)


# (index in the servo tuple, lowest, highest) with the default Envelope.
SERVO_RANGES = [(0, 0.0, 3.0), (1, 0.0, 10.0), (2, 0.001, 0.5), (3, 0.03, 0.2), (4, 100.0, 2000.0)]


def _servo(i, value):
    s = list(OK_SERVO)
    s[i] = value
    return tuple(s)


@pytest.mark.parametrize("i, lo, hi", SERVO_RANGES)
def test_each_servo_parameter_range_is_closed(i, lo, hi):
    for value in (lo, hi):
        check_sendable(OK_POSE, servo=_servo(i, value))
    for value in (down(lo), up(hi)):
        with pytest.raises(UnsafeCommand, match=r"servoL \(speed, acc, time, lookahead, gain\)"):
            check_sendable(OK_POSE, servo=_servo(i, value))
    for value in (np.nan, np.inf):
        with pytest.raises(UnsafeCommand, match="servoL parameters must be finite"):
            check_sendable(OK_POSE, servo=_servo(i, value))


def test_servo_ranges_come_from_the_envelope():
    env = Envelope(servo_time_s=(0.01, 0.02), lookahead_s=(0.1, 0.15), gain=(500.0, 600.0),
                   max_speed=1.0, max_acceleration=2.0)
    check_sendable(OK_POSE, servo=(1.0, 2.0, 0.01, 0.15, 500.0), envelope=env)
    for bad in [(1.1, 2.0, 0.01, 0.1, 500.0), (1.0, 2.1, 0.01, 0.1, 500.0), (1.0, 2.0, 0.008, 0.1, 500.0),
                (1.0, 2.0, 0.01, 0.2, 500.0), (1.0, 2.0, 0.01, 0.1, 300.0)]:
        with pytest.raises(UnsafeCommand):
            check_sendable(OK_POSE, servo=bad, envelope=env)


# -- SafetyConfig -------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["max_step_m", "max_step_rad", "reach_warn_m"])
@pytest.mark.parametrize("value", [0.0, -0.1, float("nan")])
def test_positive_fields_must_be_positive(name, value):
    with pytest.raises(ValueError, match=f"safety.{name}: expected a positive number"):
        SafetyConfig(**{name: value})
    SafetyConfig(**{name: 1e-9})  # any positive value is fine


@pytest.mark.parametrize("lo, hi", [
    ((0, 0, 0.5), (1, 1, 0.5)),      # min == max on one axis: an empty box
    ((0, 0, 0), (1, 1)),             # not 3-vectors
    ((0, 0, 0), (5.0,)),             # broadcastable, but not a 3-vector
    ((-5.0,), (1, 1, 1)),
    ((0, 0, 0, 0), (1, 1, 1, 1)),
])
def test_workspace_box_must_be_two_3_vectors_with_min_below_max(lo, hi):
    with pytest.raises(ValueError, match="safety.workspace_min_m/max_m"):
        SafetyConfig(workspace_min_m=lo, workspace_max_m=hi)


def test_mode_and_default_kinematics():
    with pytest.raises(ValueError, match="safety.mode"):
        SafetyConfig(mode="Enforce")
    lay = SafetyLayer(SafetyConfig(mode="observe"))
    assert isinstance(lay.kinematics, Kinematics) and lay.config.mode == "observe"


def test_given_kinematics_is_used(kin):
    assert layer(kin).kinematics is kin


# -- clamps (enforce) ---------------------------------------------------------------------

def test_step_at_the_limit_is_not_clamped_and_beyond_is(kin):
    cur = dyadic_pose(kin)
    target = cur + [0.0625, 0, 0, 0, 0, 0]  # exactly 1/16 m
    v = assess(kin, Q_HOME, cur, target, max_step_m=0.0625)
    assert v.clamped is False and not v.refused
    np.testing.assert_array_equal(v.target_pose, target)
    w = assess(kin, Q_HOME, cur, target, max_step_m=0.03125)
    assert w.clamped is True
    np.testing.assert_allclose(w.target_pose, cur + [0.03125, 0, 0, 0, 0, 0], atol=1e-15)


@pytest.mark.parametrize("step, expect", [
    ([0.2, 0, 0], [0.05, 0, 0]),
    ([0, -0.3, 0.4], [0, -0.03, 0.04]),  # 3-4-5: direction kept, length 0.05
])
def test_step_clamp_keeps_direction(kin, step, expect):
    cur = kin.fk(Q_HOME)
    v = assess(kin, Q_HOME, cur, cur + [*step, 0, 0, 0], workspace_min_m=(-2, -2, -2), workspace_max_m=(2, 2, 2))
    np.testing.assert_allclose(v.target_pose[:3], cur[:3] + expect, atol=1e-12)
    np.testing.assert_allclose(v.target_pose[3:], cur[3:], atol=1e-12)
    assert v.clamped and f"step {np.linalg.norm(step):.3f} m clamped to 0.05 m" in v.reasons


def test_rotation_clamp_measured_with_scipy(kin):
    cur = kin.fk(Q_HOME)
    axis = np.array([1.0, 2.0, 2.0]) / 3
    target = cur.copy()
    target[3:] = (Rotation.from_rotvec(0.8 * axis) * Rotation.from_rotvec(cur[3:])).as_rotvec()
    v = assess(kin, Q_HOME, cur, target, max_step_rad=0.2)
    delta = Rotation.from_rotvec(v.target_pose[3:]) * Rotation.from_rotvec(cur[3:]).inv()
    np.testing.assert_allclose(delta.as_rotvec(), 0.2 * axis, atol=1e-9)  # same axis, 0.2 rad
    np.testing.assert_array_equal(v.target_pose[:3], cur[:3])
    assert v.clamped and "rotation 0.800 rad clamped to 0.2 rad" in v.reasons


def test_rotation_at_the_limit_is_not_clamped(kin):
    cur = dyadic_pose(kin)
    cur[3:] = 0.0
    target = cur.copy()
    target[3:] = [0, 0, 0.25]  # 0.25 rad about z from the identity: exact in float
    v = assess(kin, Q_HOME, cur, target, max_step_rad=0.25)
    assert v.clamped is False and v.reasons == ()
    w = assess(kin, Q_HOME, cur, target, max_step_rad=down(0.25))
    assert w.clamped is True


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("side", ["min", "max"])
def test_box_clamps_each_side(kin, axis, side):
    cur = kin.fk(Q_HOME)
    lo, hi = np.array([-0.9, -0.9, 0.0]), np.array([0.9, 0.9, 0.9])
    bound = cur[axis] + (0.01 if side == "min" else -0.01)
    (lo if side == "min" else hi)[axis] = bound
    v = assess(kin, Q_HOME, cur, cur, workspace_min_m=tuple(lo), workspace_max_m=tuple(hi))
    expect = cur.copy()
    expect[axis] = bound
    np.testing.assert_array_equal(v.target_pose, expect)
    assert v.clamped and any("kept inside the workspace box" in r for r in v.reasons)


def test_box_reason_quotes_the_target_in_mm(kin):
    cur = kin.fk(Q_HOME)
    cur[:3] = [0.54321, 0.16395, 0.35055]
    v = assess(kin, Q_HOME, cur, cur, workspace_max_m=(0.9, 0.9, 0.3))
    assert "target [0.543, 0.164, 0.351] m kept inside the workspace box" in v.reasons


def test_integer_inputs_give_the_float_verdict(kin):
    cur_i, far_i = [0, 0, 1, 0, 0, 0], [1, 0, 0, 3, 0, 0]
    vi = assess(kin, Q_HOME, np.array(cur_i), np.array(far_i), mode="enforce")
    vf = assess(kin, Q_HOME, np.array(cur_i, float), np.array(far_i, float))
    for a, b in [(vi.target_pose, vf.target_pose), (vi.requested_pose, vf.requested_pose)]:
        assert a.dtype == np.float64
        np.testing.assert_array_equal(a, b)
    # 6-element poses of any shape are read as [x, y, z, rx, ry, rz].
    cur = kin.fk(Q_HOME)
    col = assess(kin, Q_HOME, cur.reshape(6, 1), (cur + [0.01, 0, 0, 0, 0, 0]).reshape(1, 6))
    assert col.zone == SAFE and col.target_pose.shape == (6,)


# -- refusal and non-finite input ---------------------------------------------------------

def test_refused_target_is_the_current_pose(kin):
    cur = kin.fk(Q_HOME)
    far = cur.copy()
    far[:3] = [1.05, 0.1, 0.2]
    v = assess(kin, Q_HOME, cur, far, max_step_m=2.0, workspace_min_m=(-2, -2, -2), workspace_max_m=(2, 2, 2))
    assert v.refused is True and v.zone == FAILURE and v.ik_success is False
    np.testing.assert_array_equal(v.target_pose, cur)
    np.testing.assert_array_equal(v.requested_pose, far)
    assert v.reasons[-1] == "refused: holding"


@pytest.mark.parametrize("mode", ["enforce", "observe"])
@pytest.mark.parametrize("bad", ["current", "target"])
def test_non_finite_input_is_a_refused_failure(kin, mode, bad):
    cur, target = kin.fk(Q_HOME), kin.fk(Q_HOME) + [0.01, 0, 0, 0, 0, 0]
    (cur if bad == "current" else target)[4] = np.nan
    v = assess(kin, Q_HOME, cur, target, mode=mode)
    assert (v.zone, v.reasons, v.refused, v.clamped, v.ik_success) == (
        FAILURE, ("non-finite target or state",), True, False, False)
    np.testing.assert_array_equal(v.target_pose, cur)
    np.testing.assert_array_equal(v.requested_pose, target)
    assert all(math.isnan(x) for x in (v.joint_margin_rad, v.manipulability, v.target_reach_m))
    assert v.ik_q.shape == (kin.nq,) and np.isnan(v.ik_q).all()


def test_observe_changes_nothing(kin):
    cur = kin.fk(Q_HOME)
    target = cur.copy()
    target[:3] += [0.1, 0, 0]
    target[3:] = (Rotation.from_rotvec([0, 0, 0.6]) * Rotation.from_rotvec(cur[3:])).as_rotvec()
    v = assess(kin, Q_HOME, cur, target, mode="observe", max_step_m=0.01, max_step_rad=0.01,
               workspace_max_m=(0.9, 0.9, cur[2] - 0.05))
    assert v.clamped is False and v.refused is False and v.zone == SAFE and v.reasons == ()
    np.testing.assert_array_equal(v.target_pose, target)


# -- zones and the verdict's numbers ------------------------------------------------------

def _at_joint0(kin, q0):
    q = Q_HOME.copy()
    q[0] = q0
    return q


@pytest.mark.parametrize("offset, zone, reason", [
    (-0.5, SAFE, None),
    (-0.1, WARNING, "joint 0 within 0.100 rad of its limit"),
    (0.0, WARNING, "joint 0 within 0.000 rad of its limit"),  # on the limit: not beyond it
    (0.01, FAILURE, "joint 0 beyond its limit by 0.010 rad"),
])
def test_joint_margin_zones(kin, offset, zone, reason):
    q = _at_joint0(kin, kin.upper[0] + offset)
    pose = kin.fk(q)
    v = assess(kin, q, pose, kin.fk(np.clip(q, kin.lower, kin.upper)))
    assert v.zone == zone and v.joint_margin_rad == kin.joint_limit_margins(q).min()
    assert v.joint_margin_rad == pytest.approx(-offset, abs=1e-12)
    assert (reason in v.reasons) if reason else v.reasons == ()


def test_joint_margin_warning_threshold_is_strict(kin):
    q = _at_joint0(kin, kin.upper[0] - 0.1)
    margin = kin.joint_limit_margins(q).min()
    pose = kin.fk(q)
    assert assess(kin, q, pose, pose, joint_margin_warn_rad=margin).zone == SAFE
    assert assess(kin, q, pose, pose, joint_margin_warn_rad=up(margin)).zone == WARNING


def test_manipulability_warning_threshold_is_strict(kin):
    pose = kin.fk(Q_HOME)
    manip = kin.manipulability(Q_HOME)
    v = assess(kin, Q_HOME, pose, pose, manipulability_warn=manip)
    assert v.zone == SAFE and v.manipulability == manip
    w = assess(kin, Q_HOME, pose, pose, manipulability_warn=up(manip))
    assert w.zone == WARNING
    assert any(r.startswith(f"manipulability {manip:.4f} <") for r in w.reasons)
    assert "target near a singularity" in w.reasons  # the target's joints are the same


def test_target_near_a_singularity_is_a_warning(kin):
    pose = kin.fk(Q_HOME)
    q_t = Q_HOME.copy()
    q_t[2] = 1.2  # a straighter elbow: closer to the elbow singularity
    target = kin.fk(q_t)
    ik = kin.ik(target, Q_HOME)
    m_now, m_target = kin.manipulability(Q_HOME), kin.manipulability(ik.q)
    assert ik.success and m_target < m_now
    v = assess(kin, Q_HOME, pose, target, mode="observe", manipulability_warn=(m_now + m_target) / 2)
    assert v.zone == WARNING and v.reasons == ("target near a singularity",)
    np.testing.assert_array_equal(v.ik_q, ik.q)
    assert v.manipulability == m_now


def test_reach_is_measured_from_the_shoulder(kin):
    pose = dyadic_pose(kin)
    shoulder = tuple(pose[:3] - [0.1875, 0.25, 0.0])  # 3-4-5 scaled by 1/16: reach 0.3125
    v = assess(kin, Q_HOME, pose, pose, shoulder_m=shoulder, reach_warn_m=0.3125)
    assert v.target_reach_m == 0.3125 and v.zone == SAFE
    w = assess(kin, Q_HOME, pose, pose, shoulder_m=shoulder, reach_warn_m=down(0.3125))
    assert w.zone == WARNING
    assert w.reasons == (f"target 0.312 m from the shoulder (edge at {down(0.3125)} m)",)
    # The default shoulder is the UR5's at (0, 0, 0.089159).
    d = assess(kin, Q_HOME, pose, pose)
    assert d.target_reach_m == pytest.approx(math.dist(pose[:3], (0, 0, 0.089159)), abs=1e-15)


def test_a_failure_stays_a_failure_when_warnings_also_apply(kin):
    q = _at_joint0(kin, kin.upper[0] + 0.01)  # beyond the limit: failure
    reachable = kin.fk(np.clip(q, kin.lower, kin.upper))
    v = assess(kin, q, kin.fk(q), reachable, reach_warn_m=0.01, manipulability_warn=1e9)
    assert v.ik_success and not v.refused
    assert v.zone == FAILURE
    assert len(v.reasons) == 4  # the limit, manipulability, reach, singular target
    np.testing.assert_array_equal(v.ik_q, kin.ik(reachable, q).q)


def test_warnings_do_not_downgrade_to_safe(kin):
    pose = kin.fk(Q_HOME)
    # A margin warning plus a reach warning is still a warning.
    q = _at_joint0(kin, kin.upper[0] - 0.05)
    v = assess(kin, q, kin.fk(q), kin.fk(q), reach_warn_m=0.01)
    assert v.zone == WARNING and len(v.reasons) == 2
    assert assess(kin, Q_HOME, pose, pose, reach_warn_m=0.01).zone == WARNING
