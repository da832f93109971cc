"""The twin's robot-contact log and object speeds, on the one-cube scene (tests/twin/conftest.py)."""

import numpy as np
import pytest


def down_to(twin, xy, z, speed):
    """moveL the fingertips (the default TCP) to ``(x, y, z)``, gripper down, via 5 cm above."""
    p = twin.receive.getActualTCPPose()
    twin.control.moveL([*xy, 0.05, *p[3:]], 0.25, 1.2)
    twin.control.moveL([*xy, z, *p[3:]], speed, 1.2)


def test_nothing_is_logged_in_free_air_and_the_table_by_name_when_pressed(twin):
    assert twin.robot_contacts() == {} and twin.robot_touching() == {}
    down_to(twin, (0.45, 0.20), 0.01, 0.1)
    assert twin.robot_contacts() == {}            # 1 cm above the table: no contact
    t_before = twin.sim_time_s
    twin.control.moveL([0.45, 0.20, -0.01, *twin.receive.getActualTCPPose()[3:]], 0.1, 1.2)
    twin.sleep(0.2)
    log = twin.robot_contacts()
    assert set(log) == {"table"}
    first, peak, part = log["table"]
    assert part == "gripper" and t_before < first < twin.sim_time_s
    # Pressed 1 cm into the table: the force check protective-stops the arm near its 120 N limit.
    assert twin.controller.protective_stop_reason.startswith("contact force") and peak > 100.0
    assert "table" in twin.robot_touching()
    twin.reset()
    assert twin.robot_contacts() == {} and twin.robot_touching() == {}   # reset with the scene


def test_fingertips_set_down_on_the_table_are_a_collision_force_not_a_stop(twin):
    """The figures behind ``SuccessParams.collision_min_force_n`` (3 N): setting the fingertips
    down on the table top at 2 cm/s already peaks well above it, without a protective stop."""
    down_to(twin, (0.45, 0.20), 0.0, 0.02)
    twin.sleep(0.2)
    _, peak, part = twin.robot_contacts()["table"]
    assert part == "gripper" and 5.0 < peak < 60.0 and twin.controller.protective_stop_reason == ""


def test_pushing_the_cube_logs_the_cube_and_moves_it(twin):
    p = twin.receive.getActualTCPPose()
    twin.control.moveL([0.45, -0.10, 0.03, *p[3:]], 0.25, 1.2)
    twin.control.moveL([0.45, 0.03, 0.03, *p[3:]], 0.1, 1.2)
    first, peak, part = twin.robot_contacts()["cube"]
    assert part == "gripper" and peak > 3.0 and first > 0
    pos, _ = twin.object_pose("cube")
    assert np.hypot(pos[0] - 0.45, pos[1]) > 0.05


def test_object_speed_from_the_free_joint(twin):
    assert twin.object_speed("cube") == pytest.approx((0.0, 0.0), abs=1e-6)
    twin.set_object_pose("cube", (0.45, 0.0, 0.30))     # dropped from 28 cm above its rest height
    twin.sleep(0.1)
    v, w = twin.object_speed("cube")
    assert v == pytest.approx(9.81 * 0.1, rel=0.02) and w < 1e-6
    with pytest.raises(ValueError, match="no object named"):
        twin.object_speed("table")
