"""The Arm wrapper on the real twin: what it sends, what it refuses, how it halts and ends,
what it reports to an operator and how it unlocks a protective stop."""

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
