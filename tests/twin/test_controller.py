"""Twin controller: motions reach their targets with UR-like timing, stops decelerate,
protective stops freeze the arm until the dashboard unlocks and the script restarts."""

import threading
import time

import numpy as np
import pytest

from reconvla_ur5.robot import interface as ur
from reconvla_ur5.twin import constants as C
from reconvla_ur5.twin.controller import ProtectiveStopLimits, Trapezoid, rotation_error, rotvec_to_mat
from reconvla_ur5.twin.twin import Twin

def _pose_error(a, b):
    pa, pb = np.asarray(a), np.asarray(b)
    return np.linalg.norm(pa[:3] - pb[:3]), np.linalg.norm(rotation_error(rotvec_to_mat(pa[3:]), rotvec_to_mat(pb[3:])))


def _offset(pose, dx=0.0, dy=0.0, dz=0.0):
    return [pose[0] + dx, pose[1] + dy, pose[2] + dz, *pose[3:]]


def test_trapezoid_profile_matches_closed_form():
    prof = Trapezoid(0.2, 0.25, 1.2)  # cruise reached: t_acc = v/a
    assert prof.duration_s == pytest.approx(2 * 0.25 / 1.2 + (0.2 - 0.25 ** 2 / 1.2) / 0.25)
    tri = Trapezoid(0.01, 0.25, 1.2)  # too short to cruise
    assert tri.duration_s == pytest.approx(2 * np.sqrt(0.01 / 1.2))
    assert prof.fraction(prof.duration_s / 2)[0] == pytest.approx(0.5)
    assert prof.fraction(prof.duration_s / 2)[1] * 0.2 == pytest.approx(0.25)


def test_moveL_reaches_the_target_on_a_straight_line_with_trapezoid_timing(twin):
    c, r = twin.control, twin.receive
    start = r.getActualTCPPose()
    target = _offset(start, dx=0.12, dy=-0.08, dz=-0.15)
    dist = np.linalg.norm(np.subtract(target[:3], start[:3]))
    t0 = twin.sim_time_s
    samples = []
    assert c.moveL(target, 0.25, 1.2, asynchronous=True)
    while c.getAsyncOperationProgress() >= 0:
        samples.append(r.getActualTCPPose()[:3])
        twin.sleep(0.02)
    assert c.moveL(target, 0.25, 1.2)  # already there: returns once settled
    elapsed = twin.sim_time_s - t0
    expected = Trapezoid(dist, 0.25, 1.2).duration_s
    assert expected <= elapsed <= expected + 0.3
    pos_err, rot_err = _pose_error(r.getActualTCPPose(), target)
    assert pos_err < 1e-3 and rot_err < 1e-3
    # On the line: distance of each sample to the start-target segment.
    a, b = np.asarray(start[:3]), np.asarray(target[:3])
    u = (b - a) / dist
    off_line = [np.linalg.norm((p - a) - ((p - a) @ u) * u) for p in np.asarray(samples)]
    assert max(off_line) < 2e-3
    assert r.getSafetyMode() == ur.SAFETY_MODE_NORMAL


def test_moveL_rotation_only_and_async_progress(twin):
    c, r = twin.control, twin.receive
    start = r.getActualTCPPose()
    rot = rotvec_to_mat([0.0, 0.0, 0.5]) @ rotvec_to_mat(start[3:])
    from reconvla_ur5.twin.controller import mat_to_rotvec
    target = [*start[:3], *mat_to_rotvec(rot)]
    assert c.moveL(target, 0.5, 1.0, asynchronous=True)
    progress = []
    while (p := c.motion_progress()) is not None:
        progress.append(p)
        twin.sleep(0.05)
    assert len(progress) > 5 and np.all(np.diff(progress) >= 0) and progress[0] < 0.2
    twin.sleep(0.3)
    pos_err, rot_err = _pose_error(r.getActualTCPPose(), target)
    assert pos_err < 1e-3 and rot_err < 2e-3


def test_moveJ_reaches_joint_target_with_trapezoid_timing(twin):
    c, r = twin.control, twin.receive
    q0 = np.array(r.getActualQ())
    q1 = q0 + np.array([0.4, -0.2, 0.3, 0.1, -0.3, 0.5])
    t0 = twin.sim_time_s
    assert c.moveJ(list(q1), 1.05, 1.4)
    elapsed = twin.sim_time_s - t0
    expected = Trapezoid(0.5, 1.05, 1.4).duration_s
    assert expected <= elapsed <= expected + 0.3
    assert np.abs(np.array(r.getActualQ()) - q1).max() < 2e-4
    assert c.isSteady()


def test_servoL_tracks_a_streamed_line(twin):
    c, r = twin.control, twin.receive
    start = np.array(r.getActualTCPPose())
    period = 1.0 / c.frequency * 4  # a 125 Hz stream
    errors = []
    for k in range(1, 101):  # 0.8 s at 0.1 m/s along y
        t_start = c.initPeriod()
        target = _offset(start, dy=0.1 * k * period)
        assert c.servoL(target, 0.0, 0.0, period, 0.05, 600)
        twin.wait_until(t_start + period)
        errors.append(np.linalg.norm(np.subtract(r.getActualTCPPose()[:3], target[:3])))
    # Lag of a ramp through the interpolation (one period) and the filter (τ = 0.025 s).
    assert max(errors[50:]) < 0.1 * (period + 0.05 * 300 / 600) + 1e-3
    twin.sleep(0.3)
    assert _pose_error(r.getActualTCPPose(), target)[0] < 1e-3
    assert c.servoStop()


def test_speedL_reaches_the_commanded_velocity_and_speedStop_decelerates(twin):
    c, r = twin.control, twin.receive
    assert c.speedL([0.0, 0.1, -0.05, 0, 0, 0], 0.5)
    twin.sleep(0.6)
    np.testing.assert_allclose(r.getActualTCPSpeed()[:3], [0.0, 0.1, -0.05], atol=3e-3)
    np.testing.assert_allclose(r.getActualTCPSpeed()[3:], 0.0, atol=1e-2)
    assert c.speedStop(0.5)
    speed = np.linalg.norm(r.getActualTCPSpeed()[:3])
    assert speed < 5e-3
    # Deceleration 0.5 m/s² from 0.112 m/s takes ≈0.22 s, not a jump.
    assert c.speedL([0.0, -0.1, 0.0, 0, 0, 0], 2.0)
    twin.sleep(0.3)
    p_at_stop = np.array(r.getActualTCPPose()[:3])
    t0 = twin.sim_time_s
    assert c.stopL(0.5)
    assert twin.sim_time_s - t0 == pytest.approx(0.1 / 0.5, abs=0.03)
    travelled = np.linalg.norm(np.array(r.getActualTCPPose()[:3]) - p_at_stop)
    assert travelled == pytest.approx(0.1 ** 2 / (2 * 0.5), rel=0.25)


def test_speedL_with_time_ramps_down_by_itself(twin):
    c, r = twin.control, twin.receive
    assert c.speedL([0.05, 0.0, 0.0, 0, 0, 0], 1.0, 0.3)
    twin.sleep(0.2)
    assert np.linalg.norm(r.getActualTCPSpeed()[:3]) == pytest.approx(0.05, abs=3e-3)
    twin.sleep(0.4)
    assert np.linalg.norm(r.getActualTCPSpeed()[:3]) < 2e-3


def test_stopJ_decelerates_an_async_moveJ(twin):
    c, r = twin.control, twin.receive
    q0 = np.array(r.getActualQ())
    q1 = q0 + np.array([1.5, 0, 0, 0, 0, 0])
    assert c.moveJ(list(q1), 1.0, 4.0, asynchronous=True)
    twin.sleep(0.5)  # cruising at 1 rad/s
    assert r.getActualQd()[0] == pytest.approx(1.0, abs=0.02)
    t0 = twin.sim_time_s
    q_stop = r.getActualQ()[0]
    assert c.stopJ(2.0)
    assert twin.sim_time_s - t0 == pytest.approx(0.5, abs=0.03)
    assert r.getActualQ()[0] - q_stop == pytest.approx(1.0 ** 2 / (2 * 2.0), rel=0.1)
    assert abs(r.getActualQ()[0] - q1[0]) > 0.3  # stopped short of the target
    assert c.getAsyncOperationProgress() < 0


def _recover(twin):
    twin.dashboard.unlockProtectiveStop()
    assert twin.receive.getSafetyMode() == ur.SAFETY_MODE_NORMAL
    assert not twin.control.isProgramRunning()  # the script is still stopped
    assert twin.control.reuploadScript()
    assert twin.control.isProgramRunning()


def _assert_protective_stop(twin, reason):
    r, c = twin.receive, twin.control
    assert r.isProtectiveStopped() and r.getSafetyMode() == ur.SAFETY_MODE_PROTECTIVE_STOP
    assert "PROTECTIVE_STOP" in twin.dashboard.safetystatus()
    assert not c.isProgramRunning() and r.getRuntimeState() == ur.RUNTIME_STATE_STOPPED
    assert reason in twin.controller.stop_reason
    # Frozen: nothing moves, every motion call is refused.
    q = np.array(r.getActualQ())
    pose = r.getActualTCPPose()
    assert not c.moveJ(list(q + 0.1))
    assert not c.moveL(_offset(pose, dz=0.05))
    assert not c.servoL(_offset(pose, dz=0.01), 0, 0, 0.008, 0.1, 300)
    assert not c.speedL([0, 0, 0.05, 0, 0, 0])
    assert not c.servoJ(list(q + 0.01), 0, 0, 0.008, 0.1, 300)
    assert not c.speedJ([0.1, 0, 0, 0, 0, 0])
    twin.sleep(0.2)
    assert np.abs(np.array(r.getActualQ()) - q).max() < 5e-3  # frozen (a contact may relax a little)
    twin.dashboard.play()
    assert not c.reuploadScript() and not c.isProgramRunning()  # still locked


def test_protective_stop_at_a_joint_limit_and_recovery(model):
    limits = ProtectiveStopLimits(joint_lower_rad=(2.5, -3, -3, -3, -3, -3), joint_upper_rad=(3.2, 3, 3, 3, 3, 3))
    twin = Twin(model, limits=limits)
    c, r = twin.control, twin.receive
    q = list(C.HOME_Q_RAD)
    q[0] = 3.4
    assert not c.moveJ(q, 0.5, 1.0)
    _assert_protective_stop(twin, "joint position limit")
    assert r.getActualQ()[0] == pytest.approx(3.2, abs=0.01)
    _recover(twin)
    q[0] = 2.9  # back inside: allowed
    assert c.moveJ(q, 0.5, 1.0)
    assert r.getActualQ()[0] == pytest.approx(2.9, abs=1e-3)


def test_protective_stop_on_table_collision_and_recovery(twin):
    c, r = twin.control, twin.receive
    start = r.getActualTCPPose()
    into_table = [start[0], 0.2, -0.04, *start[3:]]  # beside the cube, 4 cm into the table top
    assert not c.moveL(into_table, 0.1, 0.5)
    _assert_protective_stop(twin, "contact force")
    assert r.getActualTCPPose()[2] == pytest.approx(0.0, abs=3e-3)  # the fingertips on the table
    _recover(twin)
    assert c.moveL(start, 0.1, 0.5)
    assert _pose_error(r.getActualTCPPose(), start)[0] < 1e-3


def test_protective_stop_at_the_safety_boundary(model):
    twin = Twin(model, limits=ProtectiveStopLimits(box_max_m=(0.95, 0.65, 0.35)))
    c, r = twin.control, twin.receive
    start = r.getActualTCPPose()
    assert not c.moveL(_offset(start, dz=0.2), 0.2, 1.0)
    _assert_protective_stop(twin, "safety boundary")
    assert r.getActualTCPPose()[2] == pytest.approx(0.35, abs=3e-3)
    _recover(twin)
    assert c.moveL(start, 0.2, 1.0)  # moving back in is allowed


def test_unreachable_target_is_a_protective_stop(twin):
    c, r = twin.control, twin.receive
    q = r.getActualQ()
    assert not c.moveL([1.5, 0.0, 0.3, *r.getActualTCPPose()[3:]])
    _assert_protective_stop(twin, "out of reach")
    assert np.abs(np.array(r.getActualQ()) - q).max() < 1e-3  # never moved
    _recover(twin)
    assert c.getInverseKinematics([1.5, 0.0, 0.3, 0, 3.14, 0]) == []


def test_speedL_into_the_stretched_arm_stops_protectively(twin):
    c, r = twin.control, twin.receive
    assert c.speedL([0.25, 0.0, 0.0, 0, 0, 0], 1.0)
    twin.wait_for(r.isProtectiveStopped, 5.0)
    assert r.isProtectiveStopped()
    assert "singularity" in twin.controller.stop_reason or "reach" in twin.controller.stop_reason


def test_emergency_stop_and_recovery(twin):
    c, r, d = twin.control, twin.receive, twin.dashboard
    start = r.getActualTCPPose()
    assert c.moveL(_offset(start, dx=0.1), 0.1, 0.5, asynchronous=True)
    twin.sleep(0.3)
    twin.press_emergency_stop()
    assert r.isEmergencyStopped() and r.getSafetyMode() == ur.SAFETY_MODE_ROBOT_EMERGENCY_STOP
    assert not c.isProgramRunning() and "POWER_OFF" in d.robotmode()
    assert not c.moveL(start)
    d.powerOn()
    assert "POWER_OFF" in d.robotmode()  # not while the button is pressed
    twin.release_emergency_stop()
    d.closeSafetyPopup()
    assert not c.reuploadScript()  # still powered off
    d.powerOn()
    d.brakeRelease()
    assert "RUNNING" in d.robotmode() and "NORMAL" in d.safetystatus()
    assert c.reuploadScript()
    assert c.moveL(start, 0.1, 0.5)


def test_watchdog_stops_the_program_without_kicks(twin):
    c = twin.control
    assert c.setWatchdog(10.0)
    for _ in range(10):
        twin.sleep(0.05)
        assert c.kickWatchdog()
    assert c.isProgramRunning()
    assert c.speedL([0.05, 0, 0, 0, 0, 0], 1.0)
    twin.sleep(0.15)
    assert not c.isProgramRunning()
    assert not c.speedL([0.05, 0, 0, 0, 0, 0], 1.0)
    twin.sleep(0.3)
    assert np.linalg.norm(twin.receive.getActualTCPSpeed()[:3]) < 1e-3  # it decelerated
    assert c.reuploadScript() and c.isProgramRunning()


def _trajectory(model, twin=None):
    twin = twin or Twin(model)
    c, r = twin.control, twin.receive
    start = r.getActualTCPPose()
    c.moveL(_offset(start, dx=0.1, dz=-0.2), 0.3, 1.5, asynchronous=True)
    traj = []
    for k in range(60):
        t0 = c.initPeriod()
        if k == 30:
            c.servoL(_offset(start, dy=0.05), 0, 0, 0.01, 0.1, 300)
        c.waitPeriod(t0)
        traj.append(twin.data.qpos.copy())
    twin.gripper.activate()
    twin.gripper.move_and_wait_for_pos(200)
    traj.append(twin.data.qpos.copy())
    return np.array(traj)


def test_sim_clock_is_deterministic_bitwise(model):
    a, b = _trajectory(model), _trajectory(model)
    assert a.shape == b.shape and np.array_equal(a, b)
    twin = Twin(model)
    twin.control.moveJ([3.0, -1.4, 1.5, -1.6, -1.5, 0.4])
    twin.reset()  # an episode boundary: the rerun must not remember the past
    assert np.array_equal(_trajectory(model, twin), a)


def test_wall_clock_runs_physics_in_the_background(model):
    with Twin(model, clock="wall") as twin:
        t_sim0, t_wall0 = twin.sim_time_s, time.monotonic()
        time.sleep(0.5)
        advanced_s, wall_s = twin.sim_time_s - t_sim0, time.monotonic() - t_wall0
        # Functional, not a timing assertion: physics runs by itself and never ahead of the
        # wall clock (it may fall behind on a loaded machine).
        assert 0.0 < advanced_s < 1.1 * wall_s + 0.01
        # A blocking moveL from another thread while this one polls the state.
        start = twin.receive.getActualTCPPose()
        result = {}
        worker = threading.Thread(target=lambda: result.setdefault("ok", twin.control.moveL(_offset(start, dz=-0.05))))
        worker.start()
        while worker.is_alive():
            assert len(twin.receive.getActualQ()) == 6
            time.sleep(0.01)
        assert result["ok"]
        assert _pose_error(twin.receive.getActualTCPPose(), _offset(start, dz=-0.05))[0] < 1e-3
        # An emergency stop from this thread ends the other thread's blocking move with False.
        worker = threading.Thread(target=lambda: result.update(ok=twin.control.moveL(start, 0.05, 0.5)))
        worker.start()
        time.sleep(0.2)
        twin.press_emergency_stop()
        worker.join(timeout=5.0)
        assert not worker.is_alive() and result["ok"] is False


@pytest.mark.parametrize("x, y", [(C.WORKSPACE_X_M[i], C.WORKSPACE_Y_M[j]) for i in (0, 1) for j in (0, 1)])
def test_workspace_corners_are_reachable_pointing_down_without_a_stop(model, x, y):
    twin = Twin(model)
    c, r = twin.control, twin.receive
    down = r.getActualTCPPose()[3:]
    assert c.moveL([x, y, 0.10, *down], 0.5, 1.5)
    assert c.moveL([x, y, 0.01, *down], 0.25, 1.2)  # fingertips 1 cm above the table
    assert _pose_error(r.getActualTCPPose(), [x, y, 0.01, *down])[0] < 1e-3
    assert r.getSafetyMode() == ur.SAFETY_MODE_NORMAL


def test_keep_in_plane_stops_the_tcp_at_the_plane(model):
    twin = Twin(model, limits=ProtectiveStopLimits(planes=(((0.0, -1.0, 0.0), -0.05),)))  # keep y <= 0.05
    start = twin.receive.getActualTCPPose()
    assert not twin.control.moveL(_offset(start, dy=0.1), 0.2, 1.0)
    _assert_protective_stop(twin, "safety boundary")
    assert twin.receive.getActualTCPPose()[1] == pytest.approx(0.05, abs=3e-3)


@pytest.mark.parametrize("kwargs", [dict(box_min_m=(0, 0, 0), box_max_m=(1, 1, 0)),
                                    dict(joint_lower_rad=(0,) * 6, joint_upper_rad=(0,) * 6),
                                    dict(force_limit_n=0.0)])
def test_inconsistent_protective_stop_limits_are_refused(kwargs):
    with pytest.raises(ValueError, match="ProtectiveStopLimits"):
        ProtectiveStopLimits(**kwargs)


def test_servoJ_and_speedJ_in_joint_space(twin):
    c, r = twin.control, twin.receive
    q0 = np.array(r.getActualQ())
    for k in range(1, 51):  # 0.4 s ramp of the pan joint at 0.5 rad/s, streamed at 125 Hz
        t0 = c.initPeriod()
        assert c.servoJ(list(q0 + [0.5 * 0.008 * k, 0, 0, 0, 0, 0]), 0, 0, 0.008, 0.03, 2000)
        twin.wait_until(t0 + 0.008)
    twin.sleep(0.2)
    assert np.abs(np.array(r.getActualQ()) - (q0 + [0.2, 0, 0, 0, 0, 0])).max() < 2e-4
    assert c.speedJ([0, 0, 0, 0, 0, 0.8], 4.0, 0.5)  # wrist 3 at 0.8 rad/s for 0.5 s, then ramps down
    twin.sleep(0.3)
    assert r.getActualQd()[5] == pytest.approx(0.8, abs=0.02)
    twin.sleep(0.6)
    assert abs(r.getActualQd()[5]) < 1e-2
    assert r.getActualQ()[5] - q0[5] == pytest.approx(0.8 * 0.5, abs=0.02)  # area under the ramps


def test_servoL_stream_into_the_table_stops_protectively(twin):
    c, r = twin.control, twin.receive
    assert c.moveL(_offset(r.getActualTCPPose(), dy=0.2))  # beside the cube
    start = r.getActualTCPPose()
    refused_at = None
    for k in range(1, 400):  # down at 0.1 m/s towards z = -0.05
        t0 = c.initPeriod()
        target = _offset(start, dz=max(-0.1 * 0.008 * k, -0.05 - start[2]))
        if not c.servoL(target, 0, 0, 0.008, 0.1, 300):
            refused_at = k
            break
        twin.wait_until(t0 + 0.008)
    assert refused_at is not None
    _assert_protective_stop(twin, "contact force")


def test_a_move_commanded_while_moving_decelerates_first_without_a_jump(twin):
    c, r, ctl = twin.control, twin.receive, twin.controller
    q0 = np.array(r.getActualQ())
    assert c.moveJ(list(q0 + [1.0, 0, 0, 0, 0, 0]), 1.0, 2.0, asynchronous=True)
    twin.sleep(0.7)  # cruising at 1 rad/s
    target = q0 + [-0.3, 0.2, 0, 0, 0, 0]
    assert c.moveJ(list(target), 1.0, 2.0, asynchronous=True)
    qd_prev, worst = ctl.qd_ref.copy(), 0.0
    while c.getAsyncOperationProgress() >= 0:
        twin.sleep(twin.dt_s)
        worst = max(worst, float(np.abs(ctl.qd_ref - qd_prev).max()) / twin.dt_s)
        qd_prev = ctl.qd_ref.copy()
    assert worst <= 2.0 * 1.01  # the reference never accelerates faster than commanded
    twin.sleep(0.3)
    assert np.abs(np.array(r.getActualQ()) - target).max() < 2e-4


def test_folding_the_gripper_into_the_forearm_is_a_protective_stop(twin):
    c, r = twin.control, twin.receive
    q = list(C.HOME_Q_RAD)
    q[3] += 2.5  # wrist 1 swings the gripper back onto the forearm
    assert not c.moveJ(q, 0.5, 1.0)
    _assert_protective_stop(twin, "contact force")
    assert r.getActualQ()[3] < q[3] - 0.5  # stopped well short of the target
    assert twin.in_contact("gripper/gripper_base", "forearm_link")
