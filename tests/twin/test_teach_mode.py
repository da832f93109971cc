"""Teach mode (freedrive) on the in-process twin: the arm yields to a push at the TCP, gravity
compensated and damped, comes to rest when let go and holds where it was left; outside teach
mode the servos hold against the same push; stops end teach mode; the safety checks still apply."""

import mujoco
import numpy as np
import pytest

from reconvla_ur5.robot import interface as ur
from reconvla_ur5.twin import constants as C
from reconvla_ur5.twin.controller import (
    ProtectiveStopLimits,
    mat_to_rotvec,
    rotvec_to_mat,
)
from reconvla_ur5.twin.twin import Twin

PUSH_N = (0.0, 20.0, 0.0)   # a firm hand on the tool, sideways (+y)
PUSH_S = 0.5


@pytest.fixture(params=[False, True], ids=["fast", "precise"])
def any_twin(model, request):
    tw = Twin(model, precise=request.param)
    yield tw
    tw.close()


def tcp(twin) -> np.ndarray:
    return np.asarray(twin.receive.getActualTCPPose())


def tcp_speed(twin) -> float:
    return float(np.linalg.norm(twin.receive.getActualTCPSpeed()[:3]))


def push(twin, force=PUSH_N, seconds=PUSH_S, torque=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Push for ``seconds``, let go; the TCP's displacement over the push (m)."""
    p0 = tcp(twin)
    twin.apply_external_wrench(force, torque)
    twin.sleep(seconds)
    twin.clear_external_wrench()
    return tcp(twin)[:3] - p0[:3]


def test_push_in_teach_mode_moves_the_tcp_along_it_and_it_comes_to_rest(any_twin):
    twin = any_twin
    assert twin.control.teachMode() is True
    moved = push(twin)
    along = moved @ np.array(PUSH_N) / np.linalg.norm(PUSH_N)
    assert along > 0.05, moved                                  # 20 N for 0.5 s: several cm
    assert np.linalg.norm(moved - along * np.array(PUSH_N) / 20.0) < 0.3 * along, moved   # mostly along it
    twin.sleep(0.3)
    assert tcp_speed(twin) < 3e-3                               # damped: at rest once let go
    p = tcp(twin)
    twin.sleep(1.0)
    assert np.linalg.norm(tcp(twin)[:3] - p[:3]) < 1e-4         # and it stays (no fall, no drift)
    assert twin.receive.getSafetyMode() == ur.SAFETY_MODE_NORMAL and twin.control.isProgramRunning()
    np.testing.assert_allclose(twin.receive.getTargetQ(), twin.receive.getActualQ(), atol=1e-9)


def test_the_same_push_outside_teach_mode_barely_moves_the_arm(any_twin):
    twin = any_twin
    held = push(twin)
    assert np.linalg.norm(held) < 2e-3   # the servos hold against it
    assert twin.control.teachMode()
    assert np.linalg.norm(push(twin)) > 20 * np.linalg.norm(held)


@pytest.mark.parametrize("q", [C.HOME_Q_RAD, (3.0, -1.2, 1.2, -1.6, -1.2, 0.4)], ids=["home", "reaching"])
def test_teach_mode_with_no_push_keeps_the_arm_where_it_is(model, q):
    """Gravity is compensated on every robot body, the gripper included: nothing falls."""
    with Twin(model, q0=q) as twin:
        assert twin.control.teachMode()
        q0 = np.array(twin.receive.getActualQ())
        twin.sleep(1.0)
        np.testing.assert_allclose(twin.receive.getActualQ(), q0, atol=1e-6)


def test_the_push_acts_at_the_tcp_as_jacobian_transpose_of_the_wrench(twin):
    """The generalized force of the flange's ``xfrc_applied`` (MuJoCo applies it at the body's
    centre of mass) is Jᵀ·[f; τ] with J the TCP's Jacobian (held still: the moment arm is exact)."""
    wrench = np.array([5.0, -12.0, 20.0, 0.3, -0.7, 1.1])
    twin.apply_external_wrench(wrench[:3], wrench[3:])
    twin.sleep(1.0)   # the servos settle against it: the moment arm of the last step is the arm's now
    model, data, ctl = twin.model, twin.data, twin.controller
    flange = model.body("tool0").id
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    mujoco.mj_jac(model, data, jacp, jacr, data.xipos[flange], flange)
    xfrc = data.xfrc_applied[flange]
    qfrc = jacp.T @ xfrc[:3] + jacr.T @ xfrc[3:]
    _, _, jac = ctl.kin.jacobian(ctl.q_actual())
    np.testing.assert_allclose(qfrc[ctl.dadr], jac.T @ wrench, rtol=1e-6, atol=1e-6)
    assert not np.any(np.delete(data.xfrc_applied, flange, axis=0))   # on the flange alone


def test_a_torque_about_the_tcp_turns_the_tool_about_that_axis(twin):
    assert twin.control.teachMode()
    r0 = rotvec_to_mat(tcp(twin)[3:])
    push(twin, force=(0.0, 0.0, 0.0), torque=(1.0, 0.0, 0.0), seconds=0.3)   # 1 N·m about +x
    turn = mat_to_rotvec(rotvec_to_mat(tcp(twin)[3:]) @ r0.T)
    assert turn[0] > 0.02 and np.linalg.norm(turn[1:]) < 0.2 * turn[0], turn


def test_ending_teach_mode_holds_the_arm_where_the_hand_left_it(any_twin):
    twin = any_twin
    start = tcp(twin)
    assert twin.control.teachMode()
    twin.apply_external_wrench(PUSH_N)
    twin.sleep(PUSH_S)                               # still pushed, still moving
    assert tcp_speed(twin) > 0.05
    left = tcp(twin)
    assert twin.control.endTeachMode() is True
    twin.sleep(0.5)
    here = tcp(twin)
    assert np.linalg.norm(here[:3] - left[:3]) < 0.01 < np.linalg.norm(here[:3] - start[:3]) / 5
    p = tcp(twin)
    twin.sleep(0.5)                                  # the push goes on: the servos hold
    assert np.linalg.norm(tcp(twin)[:3] - p[:3]) < 1e-3
    twin.clear_external_wrench()
    assert twin.control.endTeachMode() is True       # not in teach mode: harmless, as on UR
    assert twin.control.moveL(list(tcp(twin) + [0, 0, 0.02, 0, 0, 0]), 0.1, 0.5) is True


def test_motion_commands_are_refused_in_teach_mode_and_the_hand_keeps_the_arm(twin):
    assert twin.control.teachMode()
    pose, q = tcp(twin), twin.receive.getActualQ()
    assert twin.control.servoL(list(pose), 0.5, 0.5, 0.008, 0.1, 300) is False
    assert twin.control.servoJ(q, 0.5, 0.5, 0.008, 0.1, 300) is False
    assert twin.control.moveL(list(pose), 0.1, 0.5) is False
    assert twin.control.moveJ(q, 0.5, 0.5) is False
    assert twin.control.speedL([0.05, 0, 0, 0, 0, 0], 0.5) is False
    assert twin.control.speedJ([0.1, 0, 0, 0, 0, 0], 0.5) is False
    assert twin.control.servoStop() is True          # nothing to stop
    assert twin.control.isProgramRunning() and twin.controller.teaching
    assert np.linalg.norm(push(twin)) > 0.05         # still yielding


@pytest.mark.parametrize("stop", ["stopScript", "triggerProtectiveStop", "emergency stop", "watchdog",
                                  "disconnect", "powerOff", "reuploadScript"])
def test_teach_mode_ends_when_the_program_stops(twin, stop):
    assert twin.control.setWatchdog(10.0)
    assert twin.control.teachMode()
    twin.sleep(0.05)
    {"stopScript": twin.control.stopScript, "triggerProtectiveStop": twin.control.triggerProtectiveStop,
     "emergency stop": twin.press_emergency_stop, "watchdog": lambda: twin.sleep(0.2),
     "disconnect": twin.control.disconnect, "powerOff": twin.dashboard.powerOff,
     "reuploadScript": twin.control.reuploadScript}[stop]()
    assert not twin.controller.teaching
    assert np.linalg.norm(push(twin)) < 2e-3         # the arm holds: nothing leaves it limp
    if stop != "reuploadScript":
        assert not twin.control.isProgramRunning()
        assert twin.control.endTeachMode() is False and twin.control.teachMode() is False


def test_teach_mode_needs_a_running_program(twin):
    twin.control.stopScript()
    assert twin.control.teachMode() is False and not twin.controller.teaching
    assert twin.control.reuploadScript() and twin.control.teachMode() is True


def test_pushing_past_a_joint_limit_in_teach_mode_is_a_protective_stop(model):
    upper = list(C.URDF_JOINT_LIMIT_RAD)
    upper[0] = C.HOME_Q_RAD[0] + 0.02                # the base may turn 20 mrad further
    with Twin(model, limits=ProtectiveStopLimits(joint_upper_rad=tuple(upper))) as twin:
        assert twin.control.teachMode()
        twin.apply_external_wrench(PUSH_N)
        assert twin.wait_for(lambda: twin.receive.isProtectiveStopped(), 2.0)
        assert twin.controller.protective_stop_reason == "joint position limit"
        assert not twin.controller.teaching
        assert twin.receive.getActualQ()[0] == pytest.approx(upper[0], abs=5e-3)
        twin.sleep(0.5)                              # frozen from its speed: a few mrad of overshoot
        q = np.array(twin.receive.getActualQ())
        assert q[0] == pytest.approx(upper[0], abs=5e-3)
        twin.sleep(0.5)                              # still pushed: the arm holds
        np.testing.assert_allclose(twin.receive.getActualQ(), q, atol=1e-4)


def test_a_violent_shove_in_teach_mode_is_a_protective_stop(twin):
    assert twin.control.teachMode()
    twin.apply_external_wrench((0.0, 2000.0, 0.0))
    assert twin.wait_for(lambda: twin.receive.isProtectiveStopped(), 1.0)
    assert twin.controller.protective_stop_reason == "teach mode: joint speed above the limit"
    assert not twin.controller.teaching


def test_reset_lets_go_and_leaves_teach_mode(twin):
    assert twin.control.teachMode()
    twin.apply_external_wrench(PUSH_N)
    twin.sleep(0.1)
    twin.reset()
    assert not twin.controller.teaching and twin.controller.push is None
    twin.sleep(0.5)
    np.testing.assert_allclose(twin.receive.getActualQ(), C.HOME_Q_RAD, atol=1e-6)


@pytest.mark.parametrize("force, torque, match", [
    ((0.0, float("nan"), 0.0), (0.0, 0.0, 0.0), "force_n: expected 3 finite numbers"),
    ((1.0, 2.0), (0.0, 0.0, 0.0), "force_n: expected 3 finite numbers"),
    ((0.0, 0.0, 0.0), (0.0, 0.0, float("inf")), "torque_nm: expected 3 finite numbers"),
    ("push", (0.0, 0.0, 0.0), "force_n: expected 3 numbers"),
])
def test_a_malformed_push_is_a_clear_error_and_changes_nothing(twin, force, torque, match):
    twin.apply_external_wrench(PUSH_N)
    with pytest.raises(ValueError, match=match):
        twin.apply_external_wrench(force, torque)
    np.testing.assert_array_equal(twin.controller.push, [*PUSH_N, 0.0, 0.0, 0.0])
