"""Client scenarios with the real ur_rtde package against a twin-server, one JSON line out.

``.venv/bin/python tests/support/rtde_clients.py SCENARIO --host H`` runs one
scenario and prints its measurements as one JSON object. Tests and ``bench/rtde.py`` run
these in subprocesses under a timeout, because ur_rtde's ``RTDEReceiveInterface``
constructor waits forever for the first data package.

Every ur_rtde return value is recorded, never assumed: a scenario reports what happened
and the caller decides whether that is right. Interactive scenarios (teach, teach_servo,
arm_teach) stop at named steps for the driving test (``_pause``; ``support.twin_server.
InteractiveClient`` drives them), which acts on the twin of its in-process server meanwhile.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time

from reconvla_ur5.robot import ur5
from reconvla_ur5.twin.constants import HOME_Q_RAD

SCENARIOS: dict[str, object] = {}

# Every motion scenario starts at the twin's home (TCP over the table, gripper down).
START_Q = list(HOME_Q_RAD)


def scenario(fn):
    SCENARIOS[fn.__name__] = fn
    return fn


def _dist(a, b) -> float:
    return math.dist(a[:3], b[:3])


def _connect(host: str, unlock_delay_s: float = 5.0):
    """Receive and control interfaces, after clearing a protective stop a previous client
    left behind (as an operator would: wait out the unlock delay, unlock on the dashboard)."""
    import dashboard_client
    import rtde_control
    import rtde_receive

    dash = dashboard_client.DashboardClient(host)
    dash.connect()
    if "PROTECTIVE_STOP" in dash.safetymode():
        time.sleep(unlock_delay_s)
        dash.unlockProtectiveStop()
    dash.disconnect()
    receive = rtde_receive.RTDEReceiveInterface(host)
    control = rtde_control.RTDEControlInterface(host)
    return control, receive


def _wait(predicate, timeout_s: float, period_s: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return bool(predicate())


def _pause(step: str) -> None:
    """An interactive scenario's step: one JSON line ``{"pause": step}`` tells the driving test
    where the client stands, then the client waits for its go-ahead (a line on stdin) while the
    test acts on the twin (pushes the arm of its in-process twin-server)."""
    print(json.dumps({"pause": step}), flush=True)
    if not sys.stdin.readline():
        raise RuntimeError(f"{step}: the driving test closed stdin")


def _peak_speed(receive, duration_s: float) -> float:
    """The highest TCP speed (m/s) seen over ``duration_s`` (a cruise speed, robust to when
    the sampling starts)."""
    peak = 0.0
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        peak = max(peak, math.hypot(*receive.getActualTCPSpeed()[:3]))
        time.sleep(0.005)
    return peak


def _stream_period_s(receive, duration_s: float) -> dict:
    """Distinct timestamps the receive interface saw over ``duration_s``: their rate and steps."""
    stamps = []
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        t = receive.getTimestamp()
        if not stamps or t != stamps[-1]:
            stamps.append(t)
        time.sleep(0.0002)
    steps = [b - a for a, b in zip(stamps, stamps[1:])]
    return {"packages": len(stamps), "rate_hz": len(stamps) / duration_s,
            "median_step_s": statistics.median(steps) if steps else None}


@scenario
def connect(host: str, args) -> dict:
    """All four ur_rtde clients connect; what the controller says about itself."""
    import dashboard_client
    import rtde_io

    dash = dashboard_client.DashboardClient(host)
    dash.connect()
    out = {"polyscope": dash.polyscopeVersion(), "robotmode": dash.robotmode(),
           "safetystatus": dash.safetymode(), "robot_model": dash.getRobotModel()}
    control, receive = _connect(host, args.unlock_delay_s)
    io = rtde_io.RTDEIOInterface(host)
    out.update(program_running=control.isProgramRunning(), control_connected=control.isConnected(),
               receive_connected=receive.isConnected(), io_connected=io.isConnected(),
               tcp_pose=receive.getActualTCPPose(), q=receive.getActualQ(),
               robot_mode=receive.getRobotMode(), safety_mode=receive.getSafetyMode(),
               runtime_state=receive.getRuntimeState(), stream=_stream_period_s(receive, args.duration_s))
    io.disconnect()
    control.stopScript()
    control.disconnect()
    receive.disconnect()
    dash.disconnect()
    return out


@scenario
def home(host: str, args) -> dict:
    """Back to the twin's home, a protective stop a previous client left cleared first:
    moveJ, then stopScript (tests that share one twin-server start each run there)."""
    control, receive = _connect(host, args.unlock_delay_s)
    out = {"home_ok": control.moveJ(START_Q, 1.0, 1.4)}
    out["q_err_rad"] = max(abs(a - b) for a, b in zip(receive.getActualQ(), START_Q, strict=True))
    control.stopScript()
    control.disconnect()
    receive.disconnect()
    return out


@scenario
def moves(host: str, args) -> dict:
    """moveJ home then to a joint target, then moveL 5 cm down and 5 cm sideways: errors on
    arrival; FK / IK; setTcp moves the reported TCP."""
    control, receive = _connect(host, args.unlock_delay_s)
    out: dict = {"home_ok": control.moveJ(START_Q, 1.0, 1.4)}
    q_target = list(START_Q)
    q_target[0] += 0.15
    q_target[5] += 0.3
    t0 = time.monotonic()
    out["movej_ok"] = control.moveJ(q_target, 1.0, 1.4)
    out["movej_s"] = time.monotonic() - t0
    out["movej_err_rad"] = max(abs(a - b) for a, b in zip(receive.getActualQ(), q_target))
    out["movej_tcp_err_m"] = _dist(receive.getActualTCPPose(),
                                   control.getForwardKinematics(q_target, control.getTCPOffset()))
    start = receive.getActualTCPPose()
    target = list(start)
    target[2] -= 0.05
    target[1] += 0.05
    t0 = time.monotonic()
    out["movel_ok"] = control.moveL(target, 0.25, 1.2)
    out["movel_s"] = time.monotonic() - t0
    arrived = receive.getActualTCPPose()
    out["movel_err_m"] = _dist(arrived, target)
    out["movel_travel_m"] = _dist(start, arrived)
    out["fk"] = control.getForwardKinematics()
    out["fk_vs_receive_m"] = _dist(out["fk"], arrived)
    q_ik = control.getInverseKinematics(start)
    out["ik_ok"] = len(q_ik) == 6
    out["fk_of_ik_err_m"] = _dist(control.getForwardKinematics(q_ik, control.getTCPOffset()), start) if q_ik else None
    tcp = control.getTCPOffset()
    longer = list(tcp)
    longer[2] += 0.05
    before = receive.getActualTCPPose()
    out["set_tcp_ok"] = control.setTcp(longer)
    time.sleep(0.05)
    out["tcp_shift_m"] = _dist(receive.getActualTCPPose(), before)
    out["tcp_offset_before"], out["tcp_offset_after"] = tcp, control.getTCPOffset()
    out["restore_tcp_ok"] = control.setTcp(tcp)
    control.stopScript()
    control.disconnect()
    receive.disconnect()
    return out


@scenario
def servol(host: str, args) -> dict:
    """Stream servoL at the controller's rate along a 4 cm line, then hold the last target for
    0.3 s (the servo filter lags a moving target); how well the arm followed."""
    control, receive = _connect(host, args.unlock_delay_s)
    ok = control.moveJ(START_Q, 1.0, 1.4)
    start = receive.getActualTCPPose()
    dt = 1.0 / args.rate_hz
    n = int(args.duration_s / dt)
    n_hold = int(0.3 / dt)
    calls_ok = 0
    lags = []
    periods = []
    t_prev = None
    target = list(start)
    for i in range(n + n_hold):
        t_start = control.initPeriod()
        now = time.perf_counter()
        if t_prev is not None:
            periods.append(now - t_prev)
        t_prev = now
        target = list(start)
        target[0] += 0.04 * min(i + 1, n) / n
        calls_ok += bool(control.servoL(target, 0.5, 0.5, dt, 0.1, 300))
        if i % 25 == 0:
            lags.append(_dist(receive.getActualTCPPose(), target))
        control.waitPeriod(t_start)
    final = receive.getActualTCPPose()
    stop_ok = control.servoStop()
    out = {"movej_ok": ok, "calls": n + n_hold, "calls_ok": calls_ok, "servo_stop_ok": stop_ok,
           "final_err_m": _dist(final, target), "max_lag_m": max(lags), "travel_m": _dist(start, final),
           "loop_rate_hz": 1.0 / statistics.mean(periods) if periods else None,
           "late_periods": sum(p > 1.5 * dt for p in periods)}
    control.stopScript()
    control.disconnect()
    receive.disconnect()
    return out


@scenario
def joint_streams(host: str, args) -> dict:
    """servoJ toward a joint target for 0.6 s, then speedJ on the wrist for 0.4 s and speedStop."""
    control, receive = _connect(host, args.unlock_delay_s)
    ok = control.moveJ(START_Q, 1.0, 1.4)
    q_target = list(START_Q)
    q_target[0] += 0.05
    dt = 1.0 / args.rate_hz
    servo_ok = True
    for _ in range(int(0.6 / dt)):
        t_start = control.initPeriod()
        servo_ok &= control.servoJ(q_target, 0.5, 0.5, dt, 0.1, 300)
        control.waitPeriod(t_start)
    out = {"movej_ok": ok, "servoj_ok": servo_ok, "servo_stop_ok": control.servoStop(),
           "servoj_err_rad": max(abs(a - b) for a, b in zip(receive.getActualQ(), q_target))}
    q0 = receive.getActualQ()
    out["speedj_ok"] = control.speedJ([0.0, 0.0, 0.0, 0.0, 0.0, 0.2], 1.0, 0.0)
    time.sleep(0.4)
    out["speed_stop_ok"] = control.speedStop(5.0)
    _wait(lambda: max(abs(v) for v in receive.getActualQd()) < 1e-3, 2.0)
    dq = [b - a for a, b in zip(q0, receive.getActualQ())]
    out["speedj_dq_wrist3_rad"] = dq[5]
    out["speedj_dq_others_rad"] = max(abs(v) for v in dq[:5])
    control.stopScript()
    control.disconnect()
    receive.disconnect()
    return out


@scenario
def speedl(host: str, args) -> dict:
    """speedL down at 5 cm/s for 0.6 s, then speedStop: distance travelled and peak speed; then
    speedL up, stopped by stopScript (the program's end stops the arm)."""
    control, receive = _connect(host, args.unlock_delay_s)
    ok = control.moveJ(START_Q, 1.0, 1.4)
    start = receive.getActualTCPPose()
    speed_ok = control.speedL([0.0, 0.0, -0.05, 0.0, 0.0, 0.0], 0.5, 0.0)
    peak = _peak_speed(receive, 0.6)
    stop_ok = control.speedStop(2.0)
    _wait(lambda: math.hypot(*receive.getActualTCPSpeed()[:3]) < 1e-3, 2.0)
    final = receive.getActualTCPPose()
    out = {"movej_ok": ok, "speed_ok": speed_ok, "stop_ok": stop_ok, "peak_speed_mps": peak,
           "dz_m": final[2] - start[2], "dxy_m": math.hypot(final[0] - start[0], final[1] - start[1]),
           "final_speed_mps": math.hypot(*receive.getActualTCPSpeed()[:3])}
    out["speed_up_ok"] = control.speedL([0.0, 0.0, 0.05, 0.0, 0.0, 0.0], 0.5, 0.0)
    out["speed_up_peak_mps"] = _peak_speed(receive, 0.3)
    control.stopScript()
    out["stop_script_stops"] = _wait(lambda: math.hypot(*receive.getActualTCPSpeed()[:3]) < 1e-3, 2.0)
    control.disconnect()
    receive.disconnect()
    return out


@scenario
def async_stop(host: str, args) -> dict:
    """An async moveL reports progress while it runs; stopL halts it short of its target."""
    control, receive = _connect(host, args.unlock_delay_s)
    ok = control.moveJ(START_Q, 1.0, 1.4)
    start = receive.getActualTCPPose()
    target = list(start)
    target[1] += 0.20
    before = control.getAsyncOperationProgressEx()
    out = {"movej_ok": ok, "idle_progress": control.getAsyncOperationProgress(),
           "idle_running": before.isAsyncOperationRunning()}
    out["async_ok"] = control.moveL(target, 0.1, 0.5, True)
    _wait(lambda: control.getAsyncOperationProgressEx().isAsyncOperationRunning(), 1.0)
    status = control.getAsyncOperationProgressEx()
    out.update(running=status.isAsyncOperationRunning(), progress=control.getAsyncOperationProgress(),
               op_id_before=before.operationId(), op_id_running=status.operationId())
    out["moving_speed_mps"] = _peak_speed(receive, 0.5)
    t0 = time.monotonic()
    out["stopl_ok"] = control.stopL(1.0)
    out["stopl_s"] = time.monotonic() - t0
    _wait(lambda: math.hypot(*receive.getActualTCPSpeed()[:3]) < 1e-3, 2.0)
    final = receive.getActualTCPPose()
    out.update(after_progress=control.getAsyncOperationProgress(),
               after_running=control.getAsyncOperationProgressEx().isAsyncOperationRunning(),
               travel_m=_dist(start, final), left_m=_dist(final, target),
               final_speed_mps=math.hypot(*receive.getActualTCPSpeed()[:3]))
    # A second async move that runs to its end: progress must turn negative by itself.
    back = list(final)
    back[1] -= 0.02
    out["async2_ok"] = control.moveL(back, 0.25, 1.2, True)
    out["async2_finished"] = _wait(lambda: control.getAsyncOperationProgress() < 0, 5.0)
    out["async2_err_m"] = _dist(receive.getActualTCPPose(), back)
    control.stopScript()
    control.disconnect()
    receive.disconnect()
    return out


@scenario
def protective_stop(host: str, args) -> dict:
    """triggerProtectiveStop: commands return False; dashboard unlock and reuploadScript recover."""
    import dashboard_client

    control, receive = _connect(host, args.unlock_delay_s)
    dash = dashboard_client.DashboardClient(host)
    dash.connect()
    pose = receive.getActualTCPPose()
    out = {"trigger_ok": control.triggerProtectiveStop()}
    out["stopped_seen"] = _wait(receive.isProtectiveStopped, 2.0)
    out["safety_mode"] = receive.getSafetyMode()
    out["dashboard_safety"] = dash.safetymode()
    target = list(pose)
    target[2] -= 0.01
    out["movel_while_stopped"] = control.moveL(target, 0.25, 1.2)
    out["program_running_while_stopped"] = control.isProgramRunning()
    try:
        dash.unlockProtectiveStop()
        out["early_unlock"] = "accepted"
    except Exception as exc:  # ur_rtde throws logic_error on any reply but "releasing"
        out["early_unlock"] = str(exc)
    time.sleep(args.unlock_delay_s + 0.1)
    dash.unlockProtectiveStop()
    out["unlocked"] = _wait(lambda: not receive.isProtectiveStopped(), 2.0)
    out["movel_after_unlock"] = control.moveL(target, 0.25, 1.2)
    out["reupload_ok"] = control.reuploadScript()
    out["program_running_after_reupload"] = _wait(control.isProgramRunning, 5.0)
    out["movel_after_reupload"] = control.moveL(target, 0.25, 1.2)
    out["movel_err_m"] = _dist(receive.getActualTCPPose(), target)
    dash.disconnect()
    control.stopScript()
    control.disconnect()
    receive.disconnect()
    return out


@scenario
def second_control(host: str, args) -> dict:
    """A second RTDEControlInterface while one holds the command registers: refused."""
    import rtde_control

    control, receive = _connect(host, args.unlock_delay_s)
    out = {"first_running": control.isProgramRunning()}
    try:
        rtde_control.RTDEControlInterface(host)
        out["second"] = "connected"
    except Exception as exc:
        out["second"] = f"{type(exc).__name__}: {exc}"
    out["first_still_running"] = control.isProgramRunning()
    out["first_fk_ok"] = len(control.getForwardKinematics()) == 6
    control.stopScript()
    control.disconnect()
    receive.disconnect()
    return out


@scenario
def reconnect(host: str, args) -> dict:
    """A control client that leaves without stopScript: the program keeps running (as on the
    arm), the next RTDEControlInterface stops it, uploads its own and drives the arm."""
    import rtde_control

    control, receive = _connect(host, args.unlock_delay_s)
    control.disconnect()
    out = {"running_after_disconnect": receive.getRuntimeState() == 2}
    again = rtde_control.RTDEControlInterface(host)
    out["second_running"] = again.isProgramRunning()
    target = receive.getActualTCPPose()
    target[2] += 0.01
    out["movel_ok"] = again.moveL(target, 0.25, 1.2)
    out["movel_err_m"] = _dist(receive.getActualTCPPose(), target)
    again.stopScript()
    again.disconnect()
    receive.disconnect()
    return out


@scenario
def io(host: str, args) -> dict:
    """RTDEIOInterface outputs and the speed slider, as the receive stream reflects them."""
    import rtde_io
    import rtde_receive

    receive = rtde_receive.RTDEReceiveInterface(host)
    io_if = rtde_io.RTDEIOInterface(host)
    out = {"std3": io_if.setStandardDigitalOut(3, True), "tool1": io_if.setToolDigitalOut(1, True),
           "conf2": io_if.setConfigurableDigitalOut(2, True),
           "aout0": io_if.setAnalogOutputVoltage(0, 0.25), "aout1": io_if.setAnalogOutputCurrent(1, 0.5),
           "slider": io_if.setSpeedSlider(0.4)}
    time.sleep(0.1)
    out.update(bits=receive.getActualDigitalOutputBits(), std3_state=receive.getDigitalOutState(3),
               analog0=receive.getStandardAnalogOutput0(), analog1=receive.getStandardAnalogOutput1(),
               speed_fraction=receive.getTargetSpeedFraction())
    out["std3_off"] = io_if.setStandardDigitalOut(3, False)
    time.sleep(0.1)
    out["bits_after_off"] = receive.getActualDigitalOutputBits()
    try:
        rtde_io.RTDEIOInterface(host)
        out["second_io"] = "connected"
    except Exception as exc:
        out["second_io"] = f"{type(exc).__name__}: {exc}"
    # The slider slows the moves a program starts: an async moveL at 0.1 m/s runs at 0.04.
    import rtde_control

    control = rtde_control.RTDEControlInterface(host)
    target = receive.getActualTCPPose()
    target[1] += 0.03
    out["slow_move_ok"] = control.moveL(target, 0.1, 1.0, True)
    out["slow_speed_mps"] = _peak_speed(receive, 0.6)
    _wait(lambda: control.getAsyncOperationProgress() < 0, 5.0)
    io_if.setSpeedSlider(1.0)
    control.stopScript()
    control.disconnect()
    io_if.disconnect()
    receive.disconnect()
    return out


@scenario
def gripper(host: str, args) -> dict:
    """The Robotiq URCap socket (63352) through the project's client: activate, close, open."""
    from reconvla_ur5.robot.robotiq import RobotiqGripper

    grip = RobotiqGripper(host)
    grip.connect()
    grip.activate()
    out = {"active": grip.is_active(), "close_ok": grip.move(255, 255, 100)}
    _wait(lambda: grip.get_current_position() > 250, 3.0)
    out["closed_position"] = grip.get_current_position()
    out["open_ok"] = grip.move(0, 255, 100)
    _wait(lambda: grip.get_current_position() < 5, 3.0)
    out["open_position"] = grip.get_current_position()
    grip.disconnect()
    return out


@scenario
def watchdog(host: str, args) -> dict:
    """setWatchdog: kicked, the program runs; not kicked, the controller stops it."""
    control, receive = _connect(host, args.unlock_delay_s)
    # 2 Hz: a 0.5 s window, wider than the stalls a loaded shared machine produces.
    out = {"set_ok": control.setWatchdog(2.0)}
    kicks = True
    end = time.monotonic() + 0.3
    while time.monotonic() < end:
        kicks &= control.kickWatchdog()
        time.sleep(0.02)
    out["kicks_ok"] = kicks
    out["running_while_kicked"] = control.isProgramRunning()
    out["stopped_without_kicks"] = _wait(lambda: not control.isProgramRunning(), 2.0)
    out["reupload_ok"] = control.reuploadScript()
    out["running_after_reupload"] = _wait(control.isProgramRunning, 5.0)
    control.stopScript()
    control.disconnect()
    receive.disconnect()
    return out


@scenario
def round_trip(host: str, args) -> dict:
    """Command round trips (getForwardKinematics: a non-motion command through the full
    handshake) and the receive stream's rate and jitter, for the benchmark."""
    control, receive = _connect(host, args.unlock_delay_s)
    rtts = []
    for _ in range(args.count):
        t0 = time.perf_counter()
        fk = control.getForwardKinematics()
        rtts.append(time.perf_counter() - t0)
        if len(fk) != 6:
            raise RuntimeError("getForwardKinematics returned no pose")
    stamps = []
    arrivals = []
    end = time.monotonic() + args.duration_s
    while time.monotonic() < end:
        t = receive.getTimestamp()
        if not stamps or t != stamps[-1]:
            stamps.append(t)
            arrivals.append(time.perf_counter())
        time.sleep(0.0001)
    control.stopScript()
    control.disconnect()
    receive.disconnect()
    return {"rtt_s": rtts, "server_steps_s": [b - a for a, b in zip(stamps, stamps[1:])],
            "arrival_steps_s": [b - a for a, b in zip(arrivals, arrivals[1:])], "duration_s": args.duration_s}


@scenario
def teach(host: str, args) -> dict:
    """Teach mode, interactive (``_pause``; the test pushes the arm at every pause and lets it
    come to rest): the arm yields, endTeachMode holds it, teachMode again, then stopScript."""
    control, receive = _connect(host, args.unlock_delay_s)
    out: dict = {"teach_ok": control.teachMode(), "start": receive.getActualTCPPose()}
    _pause("teaching")
    out["pushed"] = receive.getActualTCPPose()
    out["end_ok"] = control.endTeachMode()
    out["ended"] = receive.getActualTCPPose()
    _pause("ended")
    out["held"] = receive.getActualTCPPose()
    out["teach_again_ok"] = control.teachMode()
    control.stopScript()
    out["running_after_stop"] = control.isProgramRunning()
    out["end_after_stop_ok"] = control.endTeachMode()   # no script to take it
    out["stopped"] = receive.getActualTCPPose()
    _pause("stopped")
    out["after_stop"] = receive.getActualTCPPose()
    control.disconnect()
    receive.disconnect()
    return out


@scenario
def teach_servo(host: str, args) -> dict:
    """A servoL in teach mode: the twin refuses it and the program stops, ending teach mode
    (interactive: the test pushes the arm at the pause)."""
    control, receive = _connect(host, args.unlock_delay_s)
    out: dict = {"teach_ok": control.teachMode()}
    pose = receive.getActualTCPPose()
    out["servo_sent"] = control.servoL(pose, 0.5, 0.5, 1.0 / args.rate_hz, 0.1, 300)
    out["program_stopped"] = _wait(lambda: not control.isProgramRunning(), 2.0)
    out["stopped"] = receive.getActualTCPPose()
    _pause("stopped")
    out["after_stop"] = receive.getActualTCPPose()
    control.disconnect()
    receive.disconnect()
    return out


@scenario
def arm_teach(host: str, args) -> dict:
    """``Arm.teach_mode`` through the ur_rtde backend, interactive (the test pushes the arm at
    each pause): motion refused in teach mode, a step from where the hand left the arm after
    ``end_teach_mode``, ``close()`` in teach mode ending it."""
    from reconvla_ur5.control.config import load_config
    from reconvla_ur5.robot.arm import RobotFault, make_arm
    from reconvla_ur5.robot.ur_rtde_backend import URRTDEBackend

    backend = URRTDEBackend(host)
    arm = make_arm(load_config(), backend)
    arm.start()
    arm.teach_mode()
    out: dict = {"start": arm.read().tcp_pose_base.tolist()}
    _pause("teaching")
    state = arm.read()
    out["pushed"] = state.tcp_pose_base.tolist()
    try:
        arm.hold(state, 2)
        out["hold_in_teach"] = None
    except RobotFault as err:
        out["hold_in_teach"] = str(err)
    arm.end_teach_mode()
    sent = arm.send_action([0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.0], arm.read(), ticks=13)
    for _ in range(3):
        arm.hold(arm.read(), 13)
    out["target"] = sent.target_pose.tolist()
    out["stepped"] = arm.read().tcp_pose_base.tolist()
    arm.teach_mode()
    out["close_problem"] = arm.close()
    out["running_after_close"] = backend.control.isProgramRunning()
    out["closed"] = backend.receive.getActualTCPPose()
    _pause("closed")
    out["after_close"] = backend.receive.getActualTCPPose()
    backend.disconnect()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tests/support/rtde_clients.py",
                                     description="Run one ur_rtde client scenario against a twin-server.")
    parser.add_argument("scenario", choices=sorted(SCENARIOS))
    parser.add_argument("--host", required=True)
    parser.add_argument("--duration-s", type=float, default=1.0)
    parser.add_argument("--rate-hz", type=float, default=ur5.CONTROL_RATE_HZ["e"])
    parser.add_argument("--count", type=int, default=200)
    parser.add_argument("--unlock-delay-s", type=float, default=5.0)
    args = parser.parse_args(argv)
    result = SCENARIOS[args.scenario](args.host, args)
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
