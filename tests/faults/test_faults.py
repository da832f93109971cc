"""Every fault ends safe and recorded: one fault injected into a real ``reconvla-ur5 run
--robot ur5`` subprocess driving a real twin-server subprocess over ur_rtde 1.6.5.

Each test checks (a) the arm stops, read by a separate ur_rtde ``RTDEReceiveInterface``;
(b) the process ends within a bound with its exit code (``jobs/run.py``) and one line of
ours on stderr where the contract has one; (c) ``summary.json`` / ``episode.json`` /
``steps.jsonl`` say what happened. What each fault is and the bounds measured:
docs/reliability.md, "Fault injection".
"""

import json
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from support.policy_server import PolicyServerProcess, free_port
from support.runs import (
    exit_code,
    recorded,
    run_process,
    stderr_line,
    steps_recorded,
    wait_for_steps,
)
from support.tcp_proxy import LoopbackProxy
from support.twin_server import free_loopback_host, start_twin_server
from support.video import PipeCamera

from reconvla_ur5.robot.arm import CONTROLLER_LOST

# Bounds, on this 2-core machine under the other test load (docs/reliability.md):
# the loop stops the arm itself (servoStop at 10 m/s²) after it notices the fault;
# a dead or frozen loop leaves it to the controller's watchdog (2 Hz in the cell: 0.5 s) and its stop.
STOP_BY_LOOP_S = 0.5
# One control period (the cell's [loop] decision_dt_s): the controller is commanded to stop
# (target joint speeds at rest) within it when the loop or the controller itself sees the fault.
CONTROL_PERIOD_S = 0.1
STOP_BY_WATCHDOG_S = 1.5
# A link that goes silent: ≈1 s to notice (ur_rtde_backend.STALE_AFTER_S), then ur_rtde's
# RTDEControlInterface.disconnect tries to reconnect for ≈4.5 s; measured 8–9 s in all.
SILENT_LINK_EXIT_S = 15.0
FAULT_EXIT = 3  # jobs/run.py: an episode ended in a robot fault
LOOP_FAULT_EXIT = 4  # jobs/run.py: the loop could not act (policy, camera, no valid candidate)
MAX_STEPS = 400
EXTRA_SERVER_ARGS = ("--gripper",)
FAULTY_POLICY_SERVER = Path(__file__).resolve().parents[1] / "support" / "faulty_policy_server.py"


def measured(name: str, **values) -> None:
    """Append what was measured to ``$FAULTS_LOG`` (``bench/faults.py`` reads it)."""
    if os.environ.get("FAULTS_LOG"):
        with open(os.environ["FAULTS_LOG"], "a") as f:
            f.write(json.dumps({"fault": name, **values}) + "\n")


def fault_step(out) -> dict:
    """The last line of ``steps.jsonl``: the loop's ``fault`` record, when it wrote one."""
    return steps_recorded(out)[-1]


def assert_recorded(out, reason_start: str, fault_line: bool = True) -> dict:
    episode, entry = recorded(out)
    assert episode["end_reason"] == entry["end_reason"] and "\n" not in entry["end_reason"]
    assert entry["end_reason"].startswith(reason_start), entry["end_reason"]
    if fault_line:
        last = fault_step(out)
        assert last["event"] == "fault" and entry["end_reason"].startswith(last["detail"])
    return entry


# ---------------------------------------------------------------- the controller


def test_controller_killed(cell, tmp_path, fault_run):
    out = tmp_path / "out"
    with (start_twin_server(free_loopback_host(), series="cb", extra_args=EXTRA_SERVER_ARGS) as srv,
          run_process(cell, srv.host, out, MAX_STEPS) as proc):
        wait_for_steps(proc, out, 3)
        srv.process.kill()  # no goodbye on any socket; its arm goes with it (a real one brakes)
        t0 = time.monotonic()
        assert exit_code(proc) == FAULT_EXIT
        measured("controller killed", exit_s=time.monotonic() - t0)
    entry = assert_recorded(out, "robot_fault: ")
    assert CONTROLLER_LOST in entry["end_reason"]
    assert "ended in a robot fault: robot_fault: " in stderr_line(out)


def test_controller_restarted(cell, tmp_path, monitor, fault_run):
    out, host = tmp_path / "out", free_loopback_host()
    with (start_twin_server(host, series="cb", extra_args=EXTRA_SERVER_ARGS) as srv,
          run_process(cell, host, out, MAX_STEPS) as proc):
        wait_for_steps(proc, out, 3)
        srv.process.kill()
        srv.process.wait()
        t0 = time.monotonic()
        with start_twin_server(host, series="cb", extra_args=EXTRA_SERVER_ARGS):  # a fresh controller, same address
            arm = monitor(host)
            assert exit_code(proc) == FAULT_EXIT
            measured("controller restarted", exit_s=time.monotonic() - t0)
            # The loop never drives the new controller: no program of ours on it, the arm at rest.
            time.sleep(0.3)
            assert arm.program_stopped() and arm.at_rest() and not arm.moved_between(t0, time.monotonic())
    entry = assert_recorded(out, "robot_fault: ")
    assert CONTROLLER_LOST in entry["end_reason"]
    assert "ended in a robot fault" in stderr_line(out)


def test_controller_frozen(cell, tmp_path, monitor, fault_run):
    out = tmp_path / "out"
    with (start_twin_server(free_loopback_host(), series="cb", extra_args=EXTRA_SERVER_ARGS) as srv,
          run_process(cell, srv.host, out, MAX_STEPS) as proc):
        wait_for_steps(proc, out, 3)
        srv.process.send_signal(signal.SIGSTOP)  # the controller hangs: sockets up, nothing answers
        t0 = time.monotonic()
        try:
            code = exit_code(proc, SILENT_LINK_EXIT_S)  # the loop gives up on the still stream
            exit_s = time.monotonic() - t0
        finally:
            srv.process.send_signal(signal.SIGCONT)
        t_cont = time.monotonic()
        arm = monitor(srv.host)  # the first one's ur_rtde gave up during the freeze
        time.sleep(STOP_BY_WATCHDOG_S)  # the thawed controller's watchdog stops what the loop left playing
        stop_s = arm.stopped_after(t_cont)
        measured("controller frozen", exit_s=exit_s, stop_after_thaw_s=stop_s)
        assert code == FAULT_EXIT and stop_s <= STOP_BY_WATCHDOG_S and arm.program_stopped()
    entry = assert_recorded(out, "robot_fault: ")
    assert CONTROLLER_LOST in entry["end_reason"]
    assert "ended in a robot fault" in stderr_line(out)


def test_protective_stop(cell, tmp_path, monitor, fault_run):
    # The controller's safety: a TCP box of ±5 mm around home (0.45, 0, 0.30); the first steps leave it.
    box = tmp_path / "box.toml"
    box.write_text("tcp_box_min_m = [0.445, -0.005, 0.295]\ntcp_box_max_m = [0.455, 0.005, 0.305]\n")
    out = tmp_path / "out"
    with (start_twin_server(free_loopback_host(), series="cb", extra_args=(*EXTRA_SERVER_ARGS, "--safety-config",
                                                                           str(box))) as srv,
          run_process(cell, srv.host, out, MAX_STEPS) as proc):
        arm = monitor(srv.host)
        assert exit_code(proc, within_s=60.0) == FAULT_EXIT  # start-up included
        stops = [s[0] for s in arm.samples if s[4]]
        assert stops, "the monitor never saw the protective stop"
        stop_s = arm.stopped_after(stops[0])
        command_stop_s = arm.commanded_stop_after(stops[0])
        measured("protective stop", stop_s=stop_s, command_stop_s=command_stop_s)
        assert stop_s <= STOP_BY_LOOP_S and command_stop_s <= CONTROL_PERIOD_S
    # Seen at a read ("protective_stop") or by the servoL it refused ("robot_fault: servoL() returned False ...").
    episode, entry = recorded(out)
    assert episode["end_reason"] == entry["end_reason"] and entry["protective_stop"] and entry["steps"] < MAX_STEPS
    assert entry["end_reason"].startswith(("protective_stop", "robot_fault: ")), entry["end_reason"]
    assert "protective_stop" in entry["end_reason"] or "protective_stopped=True" in entry["end_reason"]
    assert f"ended in a robot fault: {entry['end_reason']}" in stderr_line(out)


def test_power_off(cell, server, tmp_path, monitor, fault_run):
    import dashboard_client

    out = tmp_path / "out"
    dash = dashboard_client.DashboardClient(server.host)
    dash.connect()
    try:
        with run_process(cell, server.host, out, MAX_STEPS) as proc:
            arm = monitor(server.host)
            wait_for_steps(proc, out, 3)
            dash.powerOff()  # the operator's dashboard, from outside the loop
            t0 = time.monotonic()
            assert exit_code(proc) == FAULT_EXIT
            stop_s, command_stop_s = arm.stopped_after(t0), arm.commanded_stop_after(t0)
            measured("power off", exit_s=time.monotonic() - t0, stop_s=stop_s, command_stop_s=command_stop_s)
            assert stop_s <= STOP_BY_LOOP_S and command_stop_s <= CONTROL_PERIOD_S and arm.program_stopped()
    finally:
        dash.powerOn()
        dash.brakeRelease()
        dash.disconnect()
    assert_recorded(out, "robot_fault: ")
    assert "ended in a robot fault" in stderr_line(out)


def test_emergency_stop(cell, tmp_path, monitor, fault_run):
    # The button is the controller's own input: SIGUSR1 to the twin-server presses it (its own
    # server, so the shared one is never left stopped).
    import dashboard_client

    out = tmp_path / "out"
    with (start_twin_server(free_loopback_host(), series="cb", extra_args=EXTRA_SERVER_ARGS) as srv,
          run_process(cell, srv.host, out, MAX_STEPS) as proc):
        arm = monitor(srv.host)
        wait_for_steps(proc, out, 3)
        srv.process.send_signal(signal.SIGUSR1)
        t0 = time.monotonic()
        assert exit_code(proc) == FAULT_EXIT
        exit_s = time.monotonic() - t0
        stop_s = arm.stopped_after(t0)
        command_stop_s = arm.commanded_stop_after(t0)
        measured("emergency stop", exit_s=exit_s, stop_s=stop_s, command_stop_s=command_stop_s)
        assert stop_s <= STOP_BY_LOOP_S and command_stop_s <= CONTROL_PERIOD_S and arm.program_stopped() and arm.receive.isEmergencyStopped()
        dash = dashboard_client.DashboardClient(srv.host)
        dash.connect()
        try:  # as PolyScope shows it, and logged with its cause
            assert dash.safetystatus() == "Safetystatus: ROBOT_EMERGENCY_STOP"
        finally:
            dash.disconnect()
        assert any("Emergency stop: the robot's emergency stop button is pressed" in line for line in srv.output)
    # Seen at a read ("emergency_stop") or by the servoL it refused ("robot_fault: servoL() returned False ...").
    episode, entry = recorded(out)
    assert episode["end_reason"] == entry["end_reason"] and 3 <= entry["steps"] < MAX_STEPS
    assert entry["end_reason"].startswith(("emergency_stop", "robot_fault: ")), entry["end_reason"]
    assert "emergency_stop" in entry["end_reason"] or "(ROBOT_EMERGENCY_STOP)" in entry["end_reason"]
    assert f"ended in a robot fault: {entry['end_reason']}" in stderr_line(out)


# ---------------------------------------------------------------- the network


@pytest.mark.parametrize("how", ["stall", "cut"])
def test_network_fault(cell, server, tmp_path, monitor, how, fault_run):
    # stall: nothing flows, the connections stay up (a pulled cable); cut: every connection reset.
    out = tmp_path / "out"
    with (LoopbackProxy(free_loopback_host(), server.host) as proxy,
          run_process(cell, proxy.front_host, out, MAX_STEPS) as proc):
        arm = monitor(server.host)  # beside the proxy: the monitor's link stays up
        wait_for_steps(proc, out, 3)
        getattr(proxy, how)()
        t0 = time.monotonic()
        code = exit_code(proc, SILENT_LINK_EXIT_S)
        exit_s = time.monotonic() - t0
        time.sleep(max(0.0, STOP_BY_WATCHDOG_S - exit_s))
        stop_s = arm.stopped_after(t0)
        measured(f"network {how}", exit_s=exit_s, stop_s=stop_s, command_stop_s=arm.commanded_stop_after(t0))
        assert code == FAULT_EXIT and stop_s <= STOP_BY_WATCHDOG_S and arm.program_stopped()
    entry = assert_recorded(out, "robot_fault: ")
    assert CONTROLLER_LOST in entry["end_reason"]
    assert "ended in a robot fault" in stderr_line(out)


# ---------------------------------------------------------------- the cameras


def test_camera_dies(cell, server, tmp_path, monitor, fault_run):
    # The scene camera's file ends after 2 s (ur5-camera-dies.toml): its last frame grows old,
    # the loop holds, then ends the episode.
    out = tmp_path / "out"
    with run_process(cell, server.host, out, MAX_STEPS, config="ur5-camera-dies.toml") as proc:
        arm = monitor(server.host)
        code = exit_code(proc, within_s=60.0)
        assert code == LOOP_FAULT_EXIT and "ended in a fault of the policy, a camera or the loop" in stderr_line(out)
        steps = steps_recorded(out)
        stale = [s for s in steps if s["event"] == "hold:stale_frame"]
        assert stale, steps[-3:]
        assert arm.at_rest() and arm.program_stopped()
    entry = assert_recorded(out, "held 5 steps in a row: hold:stale_frame (camera 'scene' frame is", fault_line=False)
    assert entry["steps"] < MAX_STEPS
    # While held, the target did not move: the arm was brought to rest at the last commanded pose.
    targets = np.array([s["command"]["target_pose"] for s in stale])
    assert np.abs(targets - targets[0]).max() < 1e-9, targets


CAMERA_STALL_S = 1.0


def test_camera_stalls(cell, server, tmp_path, monitor, pipe_camera_config, fault_run):
    # The scene camera is a capture pipeline writing into a named pipe. It stalls for 1 s
    # mid-episode, then delivers again: the loop holds while its frames are stale (> 0.3 s old)
    # and acts again after, within its hold budget (30 steps here).
    fifo = tmp_path / "scene.fifo"
    feed = PipeCamera(fifo, size=(64, 64), fps=30.0)
    name = pipe_camera_config(fifo, f"ur5-camera-stalls-{fault_run}.toml")
    out = tmp_path / "out"
    try:
        with run_process(cell, server.host, out, 60, config=name) as proc:
            arm = monitor(server.host)
            wait_for_steps(proc, out, 5)
            feed.stall(CAMERA_STALL_S)
            assert exit_code(proc, within_s=60.0) == 0, out.with_suffix(".stderr").read_text()
            assert arm.at_rest() and arm.program_stopped()
    finally:
        feed.close()
    steps = steps_recorded(out)
    events = [s["event"] for s in steps]
    stale = [i for i, e in enumerate(events) if e == "hold:stale_frame"]
    assert stale and stale == list(range(stale[0], stale[-1] + 1)), events  # one hold, while it lasted
    # 1 s of stall less the 0.3 s a frame may age: ≈ 7 steps of 0.1 s (more on a loaded machine)
    assert 4 <= len(stale) <= 20, events
    assert events[stale[-1] + 1:] and all(e is None for e in events[stale[-1] + 1:]), events  # it acted again
    targets = np.array([steps[i]["command"]["target_pose"] for i in stale])
    assert np.abs(targets - targets[0]).max() < 1e-9, targets  # held the last target meanwhile
    assert_recorded(out, "max_steps", fault_line=False)


# ---------------------------------------------------------------- the policy


@pytest.mark.parametrize("fault", ["killed", "nan", "raises"])
def test_policy_fault(cell, server, tmp_path, monitor, remote_config, fault, fault_run):
    port = free_port()
    # killed: serve-policy itself, SIGKILLed mid-episode; nan / raises: a server whose policy goes wrong after 3 decisions
    faulty = {} if fault == "killed" else {"program": (sys.executable, str(FAULTY_POLICY_SERVER)),
                                           "extra_args": ("--fault", fault.rstrip("s"), "--after", "3")}
    policy = PolicyServerProcess(cell / "ur5.toml", port=port, **faulty)
    out = tmp_path / "out"
    try:
        policy.wait_ready()
        with run_process(cell, server.host, out, MAX_STEPS, config=remote_config(port)) as proc:
            arm = monitor(server.host)
            wait_for_steps(proc, out, 3)
            if fault == "killed":
                policy.kill()
            t0 = time.monotonic()
            code = exit_code(proc)
            measured(f"policy {fault}", exit_s=time.monotonic() - t0)
            assert code == LOOP_FAULT_EXIT and "ended in a fault of the policy" in stderr_line(out)
            assert arm.at_rest() and arm.program_stopped()
    finally:
        policy.stop()
    expect = {"killed": "policy_error: PolicyUnavailable: ", "raises": "policy_error: RemotePolicyError: ",
              "nan": "held 5 steps in a row: hold:no_valid_candidate"}[fault]
    assert_recorded(out, expect, fault_line=fault != "nan")


def test_nan_checkpoint_is_refused_at_load(cell, server, tmp_path, monitor, fault_run):
    out = tmp_path / "out"
    arm = monitor(server.host)
    with run_process(cell, server.host, out, MAX_STEPS, config="ur5-nan-ckpt.toml") as proc:
        assert exit_code(proc, within_s=60.0) == 2
    assert "hold NaN or infinite values" in stderr_line(out)
    assert not arm.samples or not arm.moved_between(0, time.monotonic())
    assert not out.exists() or not list(out.glob("episodes/*"))


# ---------------------------------------------------------------- the loop process


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT", "SIGKILL", "SIGSTOP"])
def test_loop_signalled(cell, server, tmp_path, monitor, sig, fault_run):
    signum = signal.Signals[sig]
    out = tmp_path / "out"
    with run_process(cell, server.host, out, MAX_STEPS) as proc:
        arm = monitor(server.host)
        wait_for_steps(proc, out, 3)
        before = len(steps_recorded(out))
        proc.send_signal(signum)
        t0 = time.monotonic()
        if signum == signal.SIGSTOP:
            # A frozen loop: only the controller's watchdog can stop the arm; then it is let go on.
            time.sleep(STOP_BY_WATCHDOG_S)
            stop_s = arm.stopped_after(t0)
            assert arm.program_stopped()
            proc.send_signal(signal.SIGCONT)
            code = exit_code(proc)
            exit_s = time.monotonic() - t0
        else:
            code = exit_code(proc)
            exit_s = time.monotonic() - t0
            # KILL: the program goes on until the controller's watchdog stops it (servoL creeps on to its last target).
            time.sleep(STOP_BY_WATCHDOG_S if signum == signal.SIGKILL else 0.2)
            stop_s = arm.stopped_after(t0)
        command_stop_s = arm.commanded_stop_after(t0)
        measured(f"loop {sig}", exit_s=exit_s, stop_s=stop_s, command_stop_s=command_stop_s)
        if signum in (signal.SIGKILL, signal.SIGSTOP):  # a dead or frozen loop: the controller's watchdog
            assert stop_s <= STOP_BY_WATCHDOG_S and arm.program_stopped()
        else:  # the loop's own ending
            assert stop_s <= STOP_BY_LOOP_S and command_stop_s <= CONTROL_PERIOD_S and arm.program_stopped()
    if signum == signal.SIGKILL:
        # No record can be written: the steps written so far are whole lines, nothing else is claimed.
        assert code == -signal.SIGKILL
        assert len(steps_recorded(out)) >= before and not (out / "summary.json").exists()
        return
    if signum == signal.SIGSTOP:
        assert code == FAULT_EXIT
        assert_recorded(out, "robot_fault: ")
        assert "ended in a robot fault" in stderr_line(out)
        return
    assert code == 128 + signum
    assert_recorded(out, f"interrupted by signal {sig}", fault_line=False)
    assert stderr_line(out).startswith(f"reconvla-ur5 run: interrupted by signal {sig}; the arm is stopped")
