"""Twin interfaces: ur_rtde Protocols, return semantics, dashboard strings, gripper, input checks."""

import numpy as np
import pinocchio as pin
import pytest

from reconvla_ur5.robot import interface as ur
from reconvla_ur5.robot import ur5
from reconvla_ur5.twin import constants as C
from reconvla_ur5.twin.controller import mat_to_rotvec, rotvec_to_mat
from reconvla_ur5.twin.twin import Twin

def test_classes_satisfy_the_robot_protocols(twin):
    assert isinstance(twin, ur.Backend)
    assert isinstance(twin.control, ur.RTDEControl)
    assert isinstance(twin.receive, ur.RTDEReceive)
    assert isinstance(twin.dashboard, ur.Dashboard)
    assert isinstance(twin.gripper, ur.Gripper)


def test_the_protocols_name_only_calls_ur_rtde_has():
    """Every call of the backend contract exists, with that name, on ur_rtde's own classes and
    on the Robotiq URCap client the real backend uses."""
    import dashboard_client
    import rtde_control
    import rtde_receive

    from reconvla_ur5.robot.robotiq import RobotiqGripper

    for proto, real in ((ur.RTDEControl, rtde_control.RTDEControlInterface),
                        (ur.RTDEReceive, rtde_receive.RTDEReceiveInterface),
                        (ur.Dashboard, dashboard_client.DashboardClient), (ur.Gripper, RobotiqGripper)):
        calls = [n for n in vars(proto) if not n.startswith("_")]
        assert calls and [n for n in calls if not hasattr(real, n)] == [], proto.__name__


def test_initial_state_is_running_and_normal(twin):
    r = twin.receive
    assert r.getRobotMode() == ur.ROBOT_MODE_RUNNING
    assert r.getSafetyMode() == ur.SAFETY_MODE_NORMAL
    assert r.getRuntimeState() == ur.RUNTIME_STATE_PLAYING
    assert not r.isProtectiveStopped() and not r.isEmergencyStopped()
    assert r.getSafetyStatusBits() == 1 and r.getRobotStatus() == 3
    assert twin.dashboard.safetystatus() == "Safetystatus: NORMAL"
    assert twin.dashboard.robotmode() == "Robotmode: RUNNING"
    np.testing.assert_allclose(r.getActualQ(), C.HOME_Q_RAD)
    assert r.getTimestamp() == 0.0


def test_tcp_pose_is_pinocchio_tool0_times_the_fingertip_offset(twin):
    """The default TCP is the fingertips' centre: tool0 (Pinocchio, base frame) + 0.145 m along z."""
    pmodel = pin.buildModelFromUrdf(str(ur5.urdf_path()))
    pdata = pmodel.createData()
    twin.control.moveJ([3.0, -1.4, 1.5, -1.6, -1.5, 0.4])
    q = np.array(twin.receive.getActualQ())
    pin.framesForwardKinematics(pmodel, pdata, q)
    bMt = pdata.oMf[pmodel.getFrameId("base")].inverse() * pdata.oMf[pmodel.getFrameId("tool0")]
    pose = twin.receive.getActualTCPPose()
    np.testing.assert_allclose(pose[:3], bMt.translation + bMt.rotation @ [0, 0, 0.145], atol=1e-9)
    np.testing.assert_allclose(rotvec_to_mat(pose[3:]), bMt.rotation, atol=1e-9)
    assert twin.control.getTCPOffset() == pytest.approx([0, 0, 0.145, 0, 0, 0], abs=1e-12)
    assert twin.control.getForwardKinematics() == pytest.approx(pose, abs=1e-12)


def test_setTcp_changes_the_reported_pose_and_moveL_frame(twin):
    c, r = twin.control, twin.receive
    flange = c.getForwardKinematics(r.getActualQ(), [0, 0, 0, 0, 0, 0])
    assert c.setTcp([0, 0, 0, 0, 0, 0])
    assert r.getActualTCPPose() == pytest.approx(flange, abs=1e-12)
    assert c.moveL([flange[0] + 0.05, *flange[1:]], 0.2, 1.0)
    assert r.getActualTCPPose()[0] == pytest.approx(flange[0] + 0.05, abs=1e-3)


def test_inverse_kinematics_round_trips(twin):
    c = twin.control
    target = [0.5, 0.1, 0.2, *mat_to_rotvec(rotvec_to_mat([0, 3.0, 0.2]))]
    q = c.getInverseKinematics(target)
    assert len(q) == 6 and c.getInverseKinematicsHasSolution(target)
    reached = c.getForwardKinematics(q)
    assert reached[:3] == pytest.approx(target[:3], abs=1e-6)
    np.testing.assert_allclose(rotvec_to_mat(reached[3:]), rotvec_to_mat(target[3:]), atol=1e-6)


def test_target_tcp_pose_leads_the_actual_during_a_move(twin):
    c, r = twin.control, twin.receive
    start = r.getActualTCPPose()
    assert c.moveL([start[0], start[1] + 0.1, *start[2:]], 0.25, 1.2, asynchronous=True)
    twin.sleep(0.2)
    assert r.getTargetTCPPose()[1] > r.getActualTCPPose()[1] - 1e-4
    assert np.linalg.norm(r.getActualTCPSpeed()[:3]) > 0.1
    assert r.getTargetQ() != r.getActualQ() and len(r.getTargetQd()) == 6


def test_disconnect_refuses_commands_until_reconnect(twin):
    c = twin.control
    pose = twin.receive.getActualTCPPose()
    c.disconnect()
    assert not c.isConnected() and not c.isProgramRunning()
    assert not c.moveL(pose) and not c.stopL() and not c.kickWatchdog()
    assert c.reconnect() and c.isProgramRunning()
    assert c.moveL(pose)


def test_stopScript_and_dashboard_play_stop(twin):
    c, d = twin.control, twin.dashboard
    c.stopScript()
    assert not c.isProgramRunning() and twin.receive.getRuntimeState() == ur.RUNTIME_STATE_STOPPED
    assert not c.moveJ(twin.receive.getActualQ())
    d.play()
    assert c.isProgramRunning()
    start = twin.receive.getActualTCPPose()
    assert c.moveL([start[0] + 0.05, *start[1:]], 0.1, 0.5, asynchronous=True)
    d.play()  # already playing: the move goes on
    assert c.getAsyncOperationProgress() == 0
    d.stop()
    assert not c.isProgramRunning()
    assert c.reuploadScript()


def test_triggered_protective_stop_and_dashboard_strings(twin):
    c, d, r = twin.control, twin.dashboard, twin.receive
    assert c.triggerProtectiveStop()
    assert d.safetystatus() == "Safetystatus: PROTECTIVE_STOP"
    assert r.getSafetyStatusBits() & (1 << 2)
    assert not c.reuploadScript()
    d.closeSafetyPopup()
    d.unlockProtectiveStop()
    assert d.safetystatus() == "Safetystatus: NORMAL"
    assert c.reuploadScript()


def test_dashboard_power_cycle_and_identity(twin):
    d, c = twin.dashboard, twin.control
    assert d.isInRemoteControl() and d.polyscopeVersion().startswith("URSoftware 5.")
    d.powerOff()
    assert d.robotmode() == "Robotmode: POWER_OFF" and not c.isProgramRunning()
    assert not c.reuploadScript()
    d.powerOn()
    assert d.robotmode() == "Robotmode: IDLE"
    d.brakeRelease()
    assert d.robotmode() == "Robotmode: RUNNING" and c.reuploadScript()
    d.disconnect()
    with pytest.raises(RuntimeError, match="not connected"):
        d.safetystatus()
    d.connect()
    assert d.isConnected()


def test_cb_series_rate_sets_the_period(model):
    twin = Twin(model, control_rate_hz=125.0)
    t0 = twin.control.initPeriod()
    twin.control.waitPeriod(t0)
    assert twin.sim_time_s == pytest.approx(0.008)
    assert twin.dashboard.polyscopeVersion().startswith("URSoftware 3.")
    with pytest.raises(ValueError, match="control_rate_hz"):
        Twin(model, control_rate_hz=100.0)


@pytest.mark.parametrize("call", [
    lambda c: c.moveL([0.4, 0, 0.3, 0, 3.14]),
    lambda c: c.moveL([0.4, float("nan"), 0.3, 0, 3.14, 0]),
    lambda c: c.moveL([0.4, 0, 0.3, 0, 3.14, 0], speed=5.0),
    lambda c: c.moveJ([0, 0, 0, 0, 0, float("inf")]),
    lambda c: c.moveJ([0, 0, 0, 0, 0, 0], acceleration=100.0),
    lambda c: c.servoL([0.4, 0, 0.3, 0, 3.14, 0], 0, 0, 0.008, 0.5, 300),
    lambda c: c.servoL([0.4, 0, 0.3, 0, 3.14, 0], 0, 0, 0.008, 0.1, 5000),
    lambda c: c.speedL([0, 0, 0, 0, 0]),
    lambda c: c.setTcp(["a", 0, 0, 0, 0, 0]),
])
def test_malformed_commands_raise_value_error(twin, call):
    with pytest.raises(ValueError):
        call(twin.control)
    assert twin.receive.getSafetyMode() == ur.SAFETY_MODE_NORMAL


def test_gripper_opens_closes_and_detects_an_object(twin, cube):
    g, c, r = twin.gripper, twin.control, twin.receive
    assert not g.move(255)  # not activated yet
    g.activate()
    assert g.is_active()
    pos, detected = g.move_and_wait_for_pos(255, 255, 100)
    assert pos == 255 and not detected and g.opening_m() < 1e-3
    pos, detected = g.move_and_wait_for_pos(0)
    assert pos == 0 and not detected and g.opening_m() == pytest.approx(C.GRIPPER_STROKE_M, abs=1e-3)
    # Down around the 4 cm cube, close, lift it.
    above = r.getActualTCPPose()
    assert c.moveL([0.45, 0.0, 0.015, *above[3:]], 0.2, 1.0)
    pos, detected = g.move_and_wait_for_pos(255, 128, 150)
    assert detected and g.object_detected()
    assert 0.035 < g.opening_m() < 0.041 and 120 < pos < 160
    assert c.moveL([0.45, 0.0, 0.2, *above[3:]], 0.2, 1.0)
    assert twin.object_pose("cube")[0][2] > 0.18  # lifted with the gripper
    # The squeeze cancels inside the gripper; what is left is the cube's weight (mj_contactForce).
    twin.sleep(0.3)
    weight = np.array([0, 0, -cube.mass_kg * 9.81])
    wrench = np.array(r.getActualTCPForce())
    np.testing.assert_allclose(wrench[:3], weight, atol=0.05)
    cube_pos = twin.object_pose("cube")[0]
    lever = cube_pos - np.array(r.getActualTCPPose()[:3])  # the cube hangs ~5 mm above the TCP
    np.testing.assert_allclose(wrench[3:], np.cross(lever, weight), atol=5e-3)
    assert c.setTcp([0.1, 0, 0.145, 0, 0, 0])  # a TCP 10 cm to the side: the weight now has a lever
    lever = cube_pos - np.array(r.getActualTCPPose()[:3])
    np.testing.assert_allclose(r.getActualTCPForce()[3:], np.cross(lever, weight), atol=5e-3)
    assert np.linalg.norm(r.getActualTCPForce()[3:]) == pytest.approx(0.1 * cube.mass_kg * 9.81, rel=0.05)
    assert c.setTcp([0, 0, 0.145, 0, 0, 0])
    g.move_and_wait_for_pos(0)
    twin.sleep(0.6)
    assert twin.object_pose("cube")[0][2] == pytest.approx(0.02, abs=2e-3)  # dropped back


def test_gripper_speed_sets_the_travel_time(twin):
    g = twin.gripper
    g.activate()
    t0 = twin.sim_time_s
    g.move_and_wait_for_pos(255, 0)  # slowest: 20 mm/s over 85 mm
    assert twin.sim_time_s - t0 == pytest.approx(C.GRIPPER_STROKE_M / C.GRIPPER_SPEED_MPS[0], rel=0.1)


def test_tcp_speed_is_the_derivative_of_the_tcp_pose(twin):
    c, r = twin.control, twin.receive
    start = r.getActualTCPPose()
    assert c.moveL([start[0] + 0.1, start[1] - 0.1, *start[2:]], 0.25, 1.2, asynchronous=True)
    twin.sleep(0.3)
    p0, v = np.array(r.getActualTCPPose()[:3]), np.array(r.getActualTCPSpeed())
    twin.sleep(twin.dt_s)
    p1 = np.array(r.getActualTCPPose()[:3])
    np.testing.assert_allclose((p1 - p0) / twin.dt_s, v[:3], atol=2e-3)
    assert np.linalg.norm(v[:3]) == pytest.approx(0.25, abs=0.01)  # cruising
    assert c.stopL(2.0)
    twin.sleep(0.3)
    assert r.getTargetTCPPose() == pytest.approx(r.getActualTCPPose(), abs=2e-4)  # settled on its reference
