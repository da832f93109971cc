"""The Arm wrapper on the real twin: what it sends, what it refuses, how it halts and ends,
what it reports to an operator and how it unlocks a protective stop."""

import dataclasses

import numpy as np
import pytest

from reconvla_ur5.robot.arm import make_arm
from reconvla_ur5.control.config import load_config
from reconvla_ur5.robot import interface as ur
from reconvla_ur5.robot.arm import GRIP_COUNTS, ArmStatus, RobotFault
from reconvla_ur5.robot.safety import UnsafeCommand
from reconvla_ur5.twin.twin import Twin


@pytest.fixture
def arm():
    cfg = load_config()
    twin = Twin(control_rate_hz=cfg.servo.rate_hz)
    a = make_arm(cfg, twin)
    a.start()
    yield a
    twin.close()


def test_send_action_returns_what_was_sent_and_the_arm_gets_there(arm):
    state = arm.read()
    np.testing.assert_allclose(arm.safety.kinematics.fk(state.q), state.tcp_pose_base, atol=1e-6)
    sent = arm.send_action([0.02, -0.01, 0.0, 0, 0, 0, 0.5], state, ticks=13)
    assert sent.verdict.zone == "safe" and not sent.verdict.clamped and sent.ticks == 13
    np.testing.assert_allclose(sent.target_pose[:3], state.tcp_pose_base[:3] + [0.02, -0.01, 0.0], atol=1e-9)
    assert sent.grip_command == round(0.5 * GRIP_COUNTS)
    for _ in range(3):  # let the servo filter settle on the held target
        arm.hold(arm.read(), 13)
    np.testing.assert_allclose(arm.read().tcp_pose_base[:3], sent.target_pose[:3], atol=2e-3)
    assert arm.read().timestamp_s == pytest.approx(4 * 13 / 125)


def test_clamped_step_is_what_is_sent(arm):
    state = arm.read()
    sent = arm.send_action([0.3, 0, 0, 0, 0, 0, 0], state, ticks=12)
    assert sent.verdict.clamped
    assert np.linalg.norm(sent.target_pose[:3] - state.tcp_pose_base[:3]) == pytest.approx(
        arm.safety.config.max_step_m)


def test_nan_action_is_refused_before_anything_is_sent(arm):
    t0 = arm.read().timestamp_s
    with pytest.raises(UnsafeCommand, match="finite"):
        arm.send_action([np.nan, 0, 0, 0, 0, 0, 0], arm.read(), ticks=12)
    assert arm.read().timestamp_s == t0  # no servo period ran


def test_halt_stops_and_blocks_motion_until_resume(arm):
    arm.send_action([0.03, 0, 0, 0, 0, 0, 0], arm.read(), ticks=6)
    arm.halt()
    with pytest.raises(RobotFault, match="halted"):
        arm.send_action([0.01, 0, 0, 0, 0, 0, 0], arm.read(), ticks=6)
    with pytest.raises(RobotFault, match="halted"):
        arm.hold(arm.read(), 3)
    assert not arm.receive.isProtectiveStopped()  # a halt is never a protective stop
    arm.resume()
    assert arm.send_action([0.01, 0, 0, 0, 0, 0, 0], arm.read(), ticks=6).ticks == 6


def test_close_ends_with_servo_stop_and_stop_script(arm):
    assert arm.close() is None
    assert not arm.control.isProgramRunning()
    with pytest.raises(RobotFault, match=r"servoL\(\) returned False"):
        arm.send_action([0.01, 0, 0, 0, 0, 0, 0], arm.read(), ticks=2)
    arm.start()  # reuploads the script
    assert arm.control.isProgramRunning()


def test_protective_stop_is_reported_as_such(arm):
    arm.control.triggerProtectiveStop()
    with pytest.raises(RobotFault) as err:
        arm.send_action([0.01, 0, 0, 0, 0, 0, 0], arm.read(), ticks=2)
    assert err.value.protective_stop
    with pytest.raises(RobotFault, match="protective-stopped"):
        arm.start()


def test_interrupt_ends_the_stream_within_one_period_with_servo_stop(arm):
    """An operator's halt arrives from another thread; the stream must not finish its step."""
    wait_period, ticks_run = arm.control.waitPeriod, []

    def wait_then_interrupt(t_cycle):  # fault injection: the halt lands during tick 3
        wait_period(t_cycle)
        ticks_run.append(1)
        if len(ticks_run) == 3:
            arm.interrupt()

    arm.control.waitPeriod = wait_then_interrupt
    t0 = arm.read().timestamp_s
    sent = arm.send_action([0.03, 0, 0, 0, 0, 0, 0], arm.read(), ticks=12)
    assert sent.ticks == 3 and len(sent.tick_periods_s) == 3
    # three periods streamed, then servoStop's deceleration: at most one more period
    assert t0 + 3 / arm.servo.rate_hz < arm.read().timestamp_s <= t0 + 4 / arm.servo.rate_hz + 1e-9
    assert arm.hold(arm.read(), 5).ticks == 0  # nothing streams until the operator resumes
    assert not arm.receive.isProtectiveStopped()
    arm.resume()
    assert arm.hold(arm.read(), 5).ticks == 5


def test_status_reports_the_controller_modes_and_the_protective_stop(arm):
    assert arm.status() == ArmStatus(ur.ROBOT_MODE_RUNNING, ur.SAFETY_MODE_NORMAL, protective_stopped=False)
    arm.control.triggerProtectiveStop()
    assert arm.status() == ArmStatus(ur.ROBOT_MODE_RUNNING, ur.SAFETY_MODE_PROTECTIVE_STOP, protective_stopped=True)


def test_unlock_protective_stop_clears_it_and_the_arm_runs_again(arm):
    arm.control.triggerProtectiveStop()
    arm.backend.dashboard.disconnect()  # a dropped dashboard connection is opened again
    arm.unlock_protective_stop()
    assert arm.status() == ArmStatus(ur.ROBOT_MODE_RUNNING, ur.SAFETY_MODE_NORMAL, protective_stopped=False)
    assert arm.backend.dashboard.isConnected()
    arm.start()  # the stop ended the program: start reuploads it
    assert arm.send_action([0.01, 0, 0, 0, 0, 0, 0], arm.read(), ticks=2).ticks == 2


def test_an_unlock_that_leaves_the_stop_in_place_raises(arm):
    arm.control.triggerProtectiveStop()
    arm.backend.dashboard.unlockProtectiveStop = lambda: None  # fault injection: the controller ignores it
    with pytest.raises(RobotFault, match="still protective-stopped after unlockProtectiveStop") as err:
        arm.unlock_protective_stop()
    assert err.value.protective_stop and arm.status().protective_stopped


# -- teach mode (freedrive) ------------------------------------------------------------------
PUSH_N = (0.0, 20.0, 0.0)


def pushed_by_hand(arm, seconds=0.5) -> np.ndarray:
    """The twin's arm pushed sideways at the TCP for ``seconds``, then let go and at rest: the
    TCP's displacement (m)."""
    twin = arm.backend
    p0 = arm.read().tcp_pose_base
    twin.apply_external_wrench(PUSH_N)
    twin.sleep(seconds)
    twin.clear_external_wrench()
    twin.sleep(0.5)
    return arm.read().tcp_pose_base[:3] - p0[:3]


def test_teach_mode_lets_the_hand_move_the_arm_and_refuses_motion_until_it_ends(arm):
    arm.teach_mode()
    assert arm.teaching and pushed_by_hand(arm)[1] > 0.03
    state = arm.read()
    with pytest.raises(RobotFault, match=r"motion requested in teach mode \(end_teach_mode first\)"):
        arm.send_action([0.01, 0, 0, 0, 0, 0, 0], state, ticks=2)
    assert arm.read().timestamp_s == state.timestamp_s   # nothing was sent
    assert arm.gripper.move(200)                          # the gripper still obeys
    arm.end_teach_mode()
    assert not arm.teaching and np.linalg.norm(pushed_by_hand(arm)) < 2e-3   # held where it was left
    here = arm.read()
    sent = arm.send_action([0.0, 0.0, 0.01, 0, 0, 0, 0], here, ticks=13)   # from there, not from before
    np.testing.assert_allclose(sent.target_pose[:3], here.tcp_pose_base[:3] + [0, 0, 0.01], atol=1e-9)


def test_close_in_teach_mode_ends_it_and_the_arm_holds(arm):
    arm.teach_mode()
    assert arm.close() is None
    assert not arm.teaching and not arm.backend.controller.teaching
    assert not arm.control.isProgramRunning()
    assert np.linalg.norm(pushed_by_hand(arm)) < 2e-3


def test_halt_in_teach_mode_ends_it_and_the_arm_holds(arm):
    arm.teach_mode()
    arm.halt()
    assert arm.halted and not arm.teaching and not arm.backend.controller.teaching
    assert arm.control.isProgramRunning() and not arm.receive.isProtectiveStopped()
    assert np.linalg.norm(pushed_by_hand(arm)) < 2e-3


def test_a_refused_teach_mode_is_a_fault_with_the_controller_state(arm):
    arm.control.stopScript()
    with pytest.raises(RobotFault, match=r"teachMode\(\) returned False \(safety_mode=1 \(NORMAL\) runtime_state=1"):
        arm.teach_mode()
    assert not arm.teaching
    arm.backend.control.reuploadScript()
    arm.teach_mode()
    arm.control.triggerProtectiveStop()
    with pytest.raises(RobotFault, match=r"endTeachMode\(\) returned False") as err:
        arm.end_teach_mode()
    assert err.value.protective_stop and not arm.teaching


def test_teach_mode_arms_the_controller_watchdog_so_a_dead_recorder_ends_it():
    cfg = load_config()
    cfg = dataclasses.replace(cfg, servo=dataclasses.replace(cfg.servo, controller_watchdog_hz=10.0))
    with Twin(control_rate_hz=cfg.servo.rate_hz) as twin:
        arm = make_arm(cfg, twin)
        arm.start()
        arm.teach_mode()
        for _ in range(10):        # a recorder that keeps the controller informed: 1 s in teach mode
            twin.sleep(0.05)
            arm.keepalive()
        assert twin.controller.teaching
        twin.sleep(0.2)            # the recorder died: the watchdog stops the program
        assert not twin.controller.teaching and not twin.controller.program_running
