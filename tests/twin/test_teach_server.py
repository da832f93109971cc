"""Teach mode on the twin-server, driven by the real ur_rtde client: the server runs in this
process (``serve_in_process``) so that the test pushes its twin's arm at the client's pauses;
ur_rtde and the Arm run in a subprocess (``InteractiveClient``). Positions are read back through
RTDE (``getActualTCPPose``)."""

import numpy as np
import pytest
from support.twin_server import InteractiveClient, free_loopback_host, serve_in_process

PUSH_N = (0.0, 20.0, 0.0)
PUSH_S = 0.5
HELD_M = 2e-3      # the servos hold against the push: under this
YIELDED_M = 0.03   # teach mode: the same push moves the TCP further than this along it


@pytest.fixture(scope="module")
def served():
    host = free_loopback_host()
    with serve_in_process(host) as twin:
        yield host, twin


def push_and_let_go(twin) -> None:
    """A hand on the tool for ``PUSH_S`` s of the twin's clock, then let go; returns once the arm
    is at rest (the twin's own state, before the client reads it through RTDE)."""
    twin.apply_external_wrench(PUSH_N)
    twin.sleep(PUSH_S)
    twin.clear_external_wrench()
    assert twin.wait_for(twin.controller.settled, 3.0)


def moved(a, b) -> np.ndarray:
    return np.asarray(b[:3]) - np.asarray(a[:3])


def test_teach_mode_through_ur_rtde_yields_to_the_push_then_holds_and_stop_script_ends_it(served):
    host, twin = served
    with InteractiveClient("teach", host) as client:
        client.wait("teaching")
        assert twin.controller.teaching
        push_and_let_go(twin)
        client.go()
        client.wait("ended")
        assert not twin.controller.teaching
        push_and_let_go(twin)
        client.go()
        client.wait("stopped")
        assert not twin.controller.teaching
        push_and_let_go(twin)
        client.go()
    out = client.result
    assert out["teach_ok"] is True and out["end_ok"] is True and out["teach_again_ok"] is True
    assert moved(out["start"], out["pushed"])[1] > YIELDED_M
    assert np.linalg.norm(moved(out["pushed"], out["ended"])) < 1e-3      # endTeachMode: no jump
    assert np.linalg.norm(moved(out["ended"], out["held"])) < HELD_M
    assert out["running_after_stop"] is False and out["end_after_stop_ok"] is False
    assert np.linalg.norm(moved(out["stopped"], out["after_stop"])) < HELD_M   # stopScript ended it


def test_a_servo_command_in_teach_mode_stops_the_program_and_ends_teach_mode(served):
    host, twin = served
    with InteractiveClient("teach_servo", host) as client:
        client.wait("stopped")
        assert not twin.controller.teaching and not twin.controller.program_running
        push_and_let_go(twin)
        client.go()
    out = client.result
    assert out["teach_ok"] is True and out["servo_sent"] is True and out["program_stopped"] is True
    assert np.linalg.norm(moved(out["stopped"], out["after_stop"])) < HELD_M


def test_arm_teach_mode_through_the_ur_rtde_backend(served):
    host, twin = served
    with InteractiveClient("arm_teach", host) as client:
        client.wait("teaching")
        assert twin.controller.teaching
        push_and_let_go(twin)
        client.go()
        client.wait("closed")
        assert not twin.controller.teaching and not twin.controller.program_running
        push_and_let_go(twin)
        client.go()
    out = client.result
    assert moved(out["start"], out["pushed"])[1] > YIELDED_M
    assert out["hold_in_teach"] == "motion requested in teach mode (end_teach_mode first)"
    # After end_teach_mode the servo stream starts where the hand left the arm: 1 cm up from there.
    np.testing.assert_allclose(out["target"][:3], np.add(out["pushed"][:3], [0.0, 0.0, 0.01]), atol=1e-3)
    np.testing.assert_allclose(out["stepped"][:3], out["target"][:3], atol=2e-3)
    assert out["close_problem"] is None and out["running_after_close"] is False
    assert np.linalg.norm(moved(out["closed"], out["after_close"])) < HELD_M
