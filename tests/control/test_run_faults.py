"""``reconvla-ur5 run --robot ur5`` when things go wrong, over loopback with the real ur_rtde
client against the twin-server: the controller disappears or never answers, a protective
stop, SIGINT / SIGTERM, a refused servoStop, bad flags. Each ends within a bound, with its
exit code, one line of ours on stderr and the episode's record (``episode.json``, ``summary.json``)."""

import contextlib
import signal
import socket
import threading
import time

import numpy as np
import pytest
import rtde_receive
from support.cells import make_cell, ur5_config
from support.policy_server import free_port
from support.runs import exit_code, recorded, run_process, stderr_line, wait_for_steps
from support.twin_server import free_loopback_host, start_twin_server
from support.video import write_video

from reconvla_ur5 import cli
from reconvla_ur5.control.config import MAX_K, load_config
from reconvla_ur5.robot import interface as ur
from reconvla_ur5.robot.arm import CONTROLLER_LOST, RobotFault, make_arm
from reconvla_ur5.robot.ur_rtde_backend import URRTDEBackend


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    """The small random cell of ``support.cells`` as a ur5 configuration, cameras from video files."""
    root = make_cell(tmp_path_factory.mktemp("cell"))
    for cam in ("scene", "wrist"):
        write_video(root / f"{cam}.avi", n_frames=20, size=(64, 64), fps=30.0)
    config = ur5_config()
    (root / "ur5.toml").write_text(config)
    # Halts at the first step on SMD and waits for an operator who never answers.
    (root / "ur5-halt.toml").write_text(config.replace('smd = "smd"\n', 'smd = "smd"\nsmd_threshold = 1e-6\n')
                                        .replace("[loop]\n", '[loop]\non_halt = "wait"\n'))
    return root


@pytest.fixture(scope="module")
def server():
    """One twin-server for the tests that leave it running (each run reuploads its script)."""
    with start_twin_server(free_loopback_host(), series="cb", extra_args=("--gripper",)) as srv:
        yield srv


@pytest.mark.parametrize("config, steps", [("ur5.toml", 3), ("ur5-halt.toml", 1)],
                         ids=["moving", "halted-for-the-operator"])
def test_lost_controller_ends_the_episode_as_a_fault(cell, tmp_path, config, steps):
    out = tmp_path / "out"
    with (start_twin_server(free_loopback_host(), series="cb", extra_args=("--gripper",)) as srv,
          run_process(cell, srv.host, out, max_steps=400, config=config) as proc):
        wait_for_steps(proc, out, steps)
        srv.process.kill()  # kill -9: no goodbye on any socket
        assert exit_code(proc) == 3
    episode, entry = recorded(out)
    assert episode["end_reason"] == entry["end_reason"]
    # Whichever call met the lost connection first (a read, servoL, the gripper) says so.
    assert entry["end_reason"].startswith("robot_fault: ") and CONTROLLER_LOST in entry["end_reason"]
    assert "\n" not in entry["end_reason"] and steps <= entry["steps"] < 400
    assert entry["halted_by_smd"] is False and entry["halts"] == (config == "ur5-halt.toml")
    assert "ended in a robot fault: robot_fault: " in stderr_line(out)


def test_protective_stop_exits_with_the_fault_code(cell, tmp_path):
    # A safety box of ±5 mm around the home TCP (0.45, 0, 0.30): the first steps leave it.
    box = tmp_path / "box.toml"
    box.write_text("tcp_box_min_m = [0.445, -0.005, 0.295]\ntcp_box_max_m = [0.455, 0.005, 0.305]\n")
    out = tmp_path / "out"
    with (start_twin_server(free_loopback_host(), series="cb", extra_args=("--gripper", "--safety-config", str(box)))
          as srv, run_process(cell, srv.host, out, max_steps=40) as proc):
        assert exit_code(proc, within_s=60.0) == 3  # start-up included
    episode, entry = recorded(out)
    assert entry["protective_stop"] and episode["end_reason"] == entry["end_reason"]
    assert "ended in a robot fault" in stderr_line(out)


@pytest.mark.parametrize("panel", [False, True], ids=["", "panel"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_stops_the_arm_and_keeps_the_record(cell, server, tmp_path, sig, panel):
    # With --panel the loop runs on the panel's thread: the signal reaches it through the channel.
    out = tmp_path / "out"
    extra = ("--panel", "--panel-port", str(free_port()), "--panel-autostart") if panel else ()
    with run_process(cell, server.host, out, max_steps=400, extra_args=extra) as proc:
        wait_for_steps(proc, out, 3)
        proc.send_signal(sig)
        assert exit_code(proc) == 128 + sig
    episode, entry = recorded(out)
    name = signal.Signals(sig).name
    assert episode["end_reason"] == entry["end_reason"] == f"interrupted by signal {name}"
    assert 3 <= entry["steps"] < 400
    kept = "the arm is stopped" if panel else f"the arm is stopped; summary: {out / 'summary.json'}"
    assert stderr_line(out) == f"reconvla-ur5 run: interrupted by signal {name}; {kept}"
    # The loop's ending ran: stopScript stopped the program (a client that only goes away leaves it playing).
    receive = rtde_receive.RTDEReceiveInterface(server.host)
    try:
        assert receive.getRuntimeState() == ur.RUNTIME_STATE_STOPPED
        assert np.linalg.norm(receive.getActualTCPSpeed()[:3]) < 1e-3
    finally:
        receive.disconnect()


@contextlib.contextmanager
def silent_controller(host: str, dashboard_welcome: bool):
    """The controller's three ports accept and then say nothing (the dashboard, when asked,
    greets as UR's does and then says nothing either)."""
    listeners, accepted = [], []

    def serve(sock: socket.socket, greet: bool) -> None:
        with contextlib.suppress(OSError):  # closed on leaving
            while True:
                conn, _ = sock.accept()
                accepted.append(conn)
                if greet:
                    conn.sendall(b"Connected: Universal Robots Dashboard Server\n")

    for port in (29999, 30003, 30004):
        sock = socket.create_server((host, port))
        listeners.append(sock)
        threading.Thread(target=serve, args=(sock, dashboard_welcome and port == 29999), daemon=True).start()
    try:
        yield
    finally:
        for sock in listeners + accepted:
            sock.close()


@pytest.mark.parametrize("listening, welcome, what", [
    (False, False, "dashboard server (port 29999)"),
    (True, False, "dashboard server (port 29999)"),
    (True, True, "RTDE interface (port 30004) did not answer within 2 s"),
], ids=["nothing-listening", "silent-ports", "silent-rtde"])
def test_no_answer_at_connect_is_one_line(cell, tmp_path, listening, welcome, what):
    host, out = free_loopback_host(), tmp_path / "out"
    with (silent_controller(host, welcome) if listening else contextlib.nullcontext(),
          run_process(cell, host, out, max_steps=3) as proc):
        assert exit_code(proc, within_s=30.0) == 2  # start-up included
    line = stderr_line(out)
    assert line.startswith(f"reconvla-ur5 run: cannot connect to the UR controller at {host}: {what}"), line


@pytest.fixture
def ur_rtde_arm(cell, server):
    """An arm on the twin-server through the ur_rtde backend, started (its script running)."""
    backend = URRTDEBackend(server.host)
    arm = make_arm(load_config(cell / "ur5.toml"), backend)
    arm.start()
    yield arm
    backend.control.stopL(1.0)
    arm.close()
    backend.disconnect()


class RefusingServoStop:
    """Fault injection: ur_rtde's control interface whose servoStop is refused (and whose
    stopL, with ``stopl_stops=False``, returns as ur_rtde's does but stops nothing)."""

    def __init__(self, control, stopl_stops: bool = True):
        self._control, self._stopl_stops = control, stopl_stops

    def servoStop(self, a: float = 10.0) -> bool:
        return False

    def stopL(self, a: float = 10.0, asynchronous: bool = False):
        return self._control.stopL(a, asynchronous) if self._stopl_stops else None

    def __getattr__(self, name):
        return getattr(self._control, name)


def test_halt_falls_back_to_stopl_and_reads_the_arm_at_rest(ur_rtde_arm):
    arm = ur_rtde_arm
    arm.hold(arm.read(), 5)
    arm.control = RefusingServoStop(arm.control)
    assert arm.control.stopL() is None  # ur_rtde 1.6.5: no status
    arm.halt()  # stopL's None is no failure: the controller reports the TCP at rest
    assert arm.halted and np.linalg.norm(arm.receive.getActualTCPSpeed()[:3]) < 1e-3


def test_halt_fallback_that_leaves_the_arm_moving_is_a_fault(ur_rtde_arm):
    arm = ur_rtde_arm
    assert arm.control.speedL([0.05, 0, 0, 0, 0, 0], 0.5) is True
    time.sleep(0.3)
    arm.control = RefusingServoStop(arm.control, stopl_stops=False)
    with pytest.raises(RobotFault, match="stopL.* not reported at rest"):
        arm.halt()


@pytest.mark.parametrize("flags, match", [
    (["--k", "10000"], f"--k: expected an integer in 1..{MAX_K}, got 10000"),
    (["--max-steps", "0"], "--max-steps: expected a positive integer, got 0"),
    (["--max-steps", "-5"], "--max-steps: expected a positive integer, got -5"),
], ids=["k", "max-steps-0", "max-steps-negative"])
def test_bad_numbers_are_one_line_errors(cell, tmp_path, capsys, flags, match):
    out = tmp_path / "out"
    assert cli.main(["run", "--config", str(cell / "sim.toml"), "--out", str(out), "--quiet", *flags]) == 2
    err = capsys.readouterr().err
    assert err == f"reconvla-ur5 run: {match}\n" and not out.exists()


def test_out_naming_a_file_is_a_one_line_error(cell, tmp_path, capsys):
    out = tmp_path / "results.json"
    out.write_text("keep me")
    assert cli.main(["run", "--config", str(cell / "sim.toml"), "--out", str(out), "--max-steps", "1",
                     "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err == f"reconvla-ur5 run: --out {out}: {out} exists and is not a folder\n"
    assert out.read_text() == "keep me"
