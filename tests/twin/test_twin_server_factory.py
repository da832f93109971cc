"""twin-server as a factory-default UR5: generic ur_rtde programs run unchanged; the cell's
safety only when asked; every protective stop logged with its cause and shown by the status
queries; one client's oversized or failing output recipe never starves the others.

Servers run in subprocesses (``support.twin_server``), ur_rtde clients in their own
subprocesses under a timeout (the receive constructor waits forever for data).
"""

from __future__ import annotations

import json
import logging
import math
import socket
import struct
import subprocess
import sys
import time

import pytest
from support.twin_server import free_loopback_host, start_twin_server

from reconvla_ur5.files import REPO_ROOT
from reconvla_ur5.jobs.twin_server import main, resolve_safety
from reconvla_ur5.twin import constants as C
from reconvla_ur5.twin.controller import ProtectiveStopLimits
from reconvla_ur5.twin.server import protocol as P
from reconvla_ur5.twin.server.control_box import ControlBox, Session
from reconvla_ur5.twin.server.dashboard import DashboardServer
from reconvla_ur5.twin.server.safety_config import factory_safety
from reconvla_ur5.twin.server.twin_port import TwinPort
from reconvla_ur5.twin.twin import Twin

UNLOCK_DELAY_S = 1.0
CLIENT_TIMEOUT_S = 90.0
SIM_CELL = REPO_ROOT / "configs" / "sim.toml"
UPRIGHT_Q = [0.0, -math.pi / 2, 0.0, -math.pi / 2, 0.0, 0.0]  # UR's zero pose: the TCP ≈ 1.0 m up

# A generic ur_rtde program for a factory-default UR5: nothing from this project, no safety
# set-up. Joint configurations in free space (no link near the table), then a moveL.
GENERIC_PROGRAM = r"""
import json, sys
import rtde_control, rtde_receive

host = sys.argv[1]
rtde_c = rtde_control.RTDEControlInterface(host)
rtde_r = rtde_receive.RTDEReceiveInterface(host)
waypoints = [[0.0, -1.5708, 0.0, -1.5708, 0.0, 0.0],
             [0.0, -1.2, 1.0, -1.4, -1.5708, 0.0],
             [0.6, -1.0, 1.2, -1.8, -1.5708, 0.4],
             [-0.6, -1.8, 1.4, -1.2, -1.5708, -0.3]]
out = {"movej": [], "q_err": [], "safety_modes": []}
for q in waypoints:
    out["movej"].append(rtde_c.moveJ(q, 1.05, 1.4))
    out["q_err"].append(max(abs(a - b) for a, b in zip(rtde_r.getActualQ(), q)))
    out["safety_modes"].append(rtde_r.getSafetyMode())
target = rtde_r.getActualTCPPose()
target[1] += 0.05
target[2] -= 0.10
out["movel"] = rtde_c.moveL(target, 0.25, 1.2)
out["movel_err"] = max(abs(a - b) for a, b in zip(rtde_r.getActualTCPPose()[:3], target[:3]))
rtde_c.servoStop()
rtde_c.stopScript()
out["protective_stopped"] = rtde_r.isProtectiveStopped()
out["safety_mode"] = rtde_r.getSafetyMode()
print(json.dumps(out))
"""

# moveJ past a joint limit (the base to 6.5 rad > 2π), then what a client can see of it.
PROTECTIVE_STOP_PROGRAM = r"""
import json, sys, time
import dashboard_client, rtde_control, rtde_receive

host, unlock_delay_s = sys.argv[1], float(sys.argv[2])
dash = dashboard_client.DashboardClient(host)
dash.connect()
if "PROTECTIVE_STOP" in dash.safetymode():  # one an earlier client left behind
    time.sleep(unlock_delay_s)
    dash.unlockProtectiveStop()
rtde_r = rtde_receive.RTDEReceiveInterface(host)
rtde_c = rtde_control.RTDEControlInterface(host)
q = rtde_r.getActualQ()
q[0] = 6.5
out = {"movej": rtde_c.moveJ(q, 3.0, 5.0)}
time.sleep(0.05)
out.update(safety_mode=rtde_r.getSafetyMode(), bits=rtde_r.getSafetyStatusBits(),
           stopped=rtde_r.isProtectiveStopped(), safetystatus=dash.safetystatus(),
           safetymode=dash.safetymode())
rtde_c.disconnect()
try:
    rtde_control.RTDEControlInterface(host)
    out["second_control"] = "started"
except RuntimeError as exc:
    out["second_control"] = str(exc)
out["safetystatus_after"] = dash.safetystatus()
time.sleep(unlock_delay_s + 0.1)
dash.unlockProtectiveStop()
out["released"] = dash.safetystatus()
print(json.dumps(out))
"""


def run_program(program: str, *args: str) -> dict:
    done = subprocess.run([sys.executable, "-c", program, *args], capture_output=True, text=True,
                          timeout=CLIENT_TIMEOUT_S, check=False)
    assert done.returncode == 0, f"client failed:\n{done.stdout}\n{done.stderr}"
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def factory_server():
    with start_twin_server(free_loopback_host(), unlock_delay_s=UNLOCK_DELAY_S) as srv:
        yield srv


def _server_log(server, text: str, timeout_s: float = 2.0) -> list[str]:
    """The server's output lines holding ``text`` (waiting a little: stderr is drained by a thread)."""
    deadline = time.monotonic() + timeout_s
    while True:
        lines = [line for line in server.output if text in line]
        if lines or time.monotonic() > deadline:
            return lines
        time.sleep(0.05)


# --- acceptance: a generic program on the default twin-server --------------------------------

def test_a_generic_ur_rtde_program_moves_the_default_twin_server_without_a_protective_stop(factory_server):
    out = run_program(GENERIC_PROGRAM, factory_server.host)
    assert out["movej"] == [True] * 4 and max(out["q_err"]) < 1e-3
    assert out["movel"] and out["movel_err"] < 1e-3
    assert out["safety_modes"] == [1] * 4 and out["safety_mode"] == 1 and not out["protective_stopped"]
    assert not _server_log(factory_server, "Protective stop", timeout_s=0.2)


def test_the_cell_safety_is_applied_when_asked():
    with start_twin_server(free_loopback_host(), unlock_delay_s=UNLOCK_DELAY_S,
                           extra_args=("--config", str(SIM_CELL))) as server:
        assert any("cell safety" in line for line in server.output)
        out = run_program(GENERIC_PROGRAM, server.host)
        # The upright pose puts the TCP above the sim cell's safety box (z <= 0.90 m).
        assert out["movej"][0] is False and out["safety_modes"][0] == 3
        assert _server_log(server, "Protective stop: TCP outside the safety boundary")


# --- protective stops: logged with their cause, shown by the status queries ------------------

def test_a_protective_stop_is_logged_with_its_cause_and_shown_to_clients(factory_server):
    out = run_program(PROTECTIVE_STOP_PROGRAM, factory_server.host, str(UNLOCK_DELAY_S))
    assert out["movej"] is False and out["stopped"]
    assert out["safety_mode"] == 3 and out["bits"] & (1 << 2)
    assert out["safetystatus"] == "Safetystatus: PROTECTIVE_STOP"
    assert out["safetymode"] == "Safetymode: PROTECTIVE_STOP"
    assert "Failed to start control script" in out["second_control"]
    assert out["safetystatus_after"] == "Safetystatus: PROTECTIVE_STOP"  # why the script did not start
    assert out["released"] == "Safetystatus: NORMAL"
    assert _server_log(factory_server, "Protective stop: joint position limit")
    refused = _server_log(factory_server, "control script not started")
    assert refused and "protective stop (joint position limit)" in refused[-1]


def test_the_protective_stop_log_names_the_cause(caplog):
    with Twin(clock="sim", limits=factory_safety()) as twin:
        box = ControlBox(TwinPort(twin), series="e")
        q = twin.receive.getActualQ()
        q[0] = 6.5
        assert not twin.control.moveJ(q, 3.0, 5.0)
        with caplog.at_level(logging.WARNING, logger="reconvla_ur5.twin.server.control_box"):
            box.tick()
            box.tick()
            assert not box.run_control_script(offset=0)
    messages = [r.getMessage() for r in caplog.records]
    assert messages.count("Protective stop: joint position limit") == 1  # once per stop, not per tick
    assert any("control script not started" in m and "joint position limit" in m for m in messages)


def test_cb_series_answers_safetystatus_as_polyscope_3_15_does():
    # ur_rtde's safetystatus() runs on CB3 from 3.11 on; PolyScope 3.15 answers it.
    with Twin(clock="sim") as twin:
        dash = DashboardServer(ControlBox(TwinPort(twin), series="cb"))
        assert dash.answer("safetystatus") == "Safetystatus: NORMAL"
        twin.control.triggerProtectiveStop()
        assert dash.answer("safetystatus") == "Safetystatus: PROTECTIVE_STOP"


# --- output recipes: an oversized one is refused; one client's failure stays its own ---------

class RawRTDE:
    """A bare RTDE client (protocol version 2) on a socket with a timeout."""

    def __init__(self, host: str):
        self.sock = socket.create_connection((host, 30004), timeout=3.0)
        assert self.request("V", struct.pack(">H", 2)) == b"\x01"

    def send(self, msg_type: str, payload: bytes = b"") -> None:
        self.sock.sendall(struct.pack(">HB", 3 + len(payload), ord(msg_type)) + payload)

    def read(self) -> tuple[str, bytes]:
        size, msg_type = struct.unpack(">HB", self._exact(3))
        return chr(msg_type), self._exact(size - 3)

    def _exact(self, n: int) -> bytes:
        data = b""
        while len(data) < n:
            chunk = self.sock.recv(n - len(data))
            if not chunk:
                raise ConnectionError("server closed")
            data += chunk
        return data

    def request(self, msg_type: str, payload: bytes = b"") -> bytes:
        self.send(msg_type, payload)
        while True:
            reply_type, body = self.read()
            if reply_type == msg_type:
                return body
            assert reply_type == "U"  # a data package already in flight


def test_an_oversized_output_recipe_is_refused_and_other_clients_keep_streaming(factory_server):
    big, small = RawRTDE(factory_server.host), RawRTDE(factory_server.host)
    try:
        # 1500 × VECTOR6D = 72 kB in one package: more than an RTDE frame holds (64 kB).
        reply = big.request("O", struct.pack(">d", 125.0) + b"actual_q," * 1500)
        assert reply[0] == 0 and reply[1:].split(b",")[0] == b"VECTOR6D"  # not accepted
        assert big.request("S") == b"\x00"  # nothing to start
        assert small.request("O", struct.pack(">d", 125.0) + b"timestamp") == b"\x01DOUBLE"
        assert small.request("S") == b"\x01"
        stamps = []
        for _ in range(20):
            msg_type, body = small.read()
            assert msg_type == "U" and body[0] == 1
            stamps.append(struct.unpack(">d", body[1:])[0])
        assert stamps == sorted(stamps) and stamps[-1] > stamps[0]
    finally:
        big.sock.close()
        small.sock.close()
    assert not _server_log(factory_server, "tick failed", timeout_s=0.2)


class RecordingConn:
    """Stands in for a client connection: keeps the frames offered to it."""

    def __init__(self, port: int):
        self.peer = ("127.0.0.1", port)
        self.frames: list[bytes] = []
        self.closed = False

    def offer(self, data: bytes) -> bool:
        self.frames.append(data)
        return True

    def close(self) -> None:
        self.closed = True


def test_a_failing_output_recipe_costs_only_its_own_client(caplog):
    with Twin(clock="sim") as twin:
        box = ControlBox(TwinPort(twin), series="e")
        good, bad = Session(RecordingConn(1)), Session(RecordingConn(2))
        assert box.setup_outputs(good, ["timestamp"], 500.0)[0] == 1
        assert box.setup_outputs(bad, ["actual_TCP_force"], 500.0)[0] == 1

        def broken(cache):
            raise RuntimeError("a getter bug")

        box._getters["actual_TCP_force"] = broken
        assert box.start_session(good) and box.start_session(bad)
        with caplog.at_level(logging.ERROR, logger="reconvla_ur5.twin.server.control_box"):
            for _ in range(3):
                box.tick()
    assert len(good.conn.frames) == 3 and not good.conn.closed
    assert bad.conn.frames == [] and bad.conn.closed  # dropped at its first failure, once
    assert sum("output recipe" in r.getMessage() for r in caplog.records) == 1


def test_setup_refuses_a_recipe_whose_package_exceeds_a_frame():
    with Twin(clock="sim") as twin:
        box = ControlBox(TwinPort(twin), series="e")
        session = Session(RecordingConn(1))
        fits = (P.MAX_FRAME_BYTES - P.HEADER.size - 1) // 8  # DOUBLEs filling one frame exactly
        assert box.setup_outputs(session, ["timestamp"] * fits, 125.0)[0] == 1
        recipe_id, types = box.setup_outputs(session, ["timestamp"] * (fits + 1), 125.0)
        assert recipe_id == 0 and types == ["DOUBLE"] * (fits + 1)


# --- the safety configuration: factory by default, the cell's or a file's when asked ---------

def test_the_default_is_a_factory_default_ur5():
    safety = resolve_safety(None, None)
    assert safety.boundary_violation_m([0.0, 0.0, 5.0]) == 0.0  # no TCP box, no planes
    assert safety.joint_upper_rad == C.URDF_JOINT_LIMIT_RAD
    assert safety.force_limit_n == C.FACTORY_FORCE_LIMIT_N


def test_the_cell_config_gives_the_sim_cells_safety():
    assert resolve_safety(SIM_CELL, None) == ProtectiveStopLimits()  # what the in-process sim cell runs


def test_a_safety_config_file_overrides_the_defaults(tmp_path):
    path = tmp_path / "safety.toml"
    path.write_text("tcp_box_max_m = [1.0, 1.0, 0.5]\nforce_limit_n = 100.0\n"
                    "planes = [{normal = [0.0, -1.0, 0.0], offset_m = -0.2}]\n")
    safety = resolve_safety(None, path)
    assert safety.force_limit_n == 100.0 and safety.box_max_m == (1.0, 1.0, 0.5)
    assert safety.boundary_violation_m([0.0, 0.0, 0.6]) == pytest.approx(0.1)
    assert safety.boundary_violation_m([0.0, 0.3, 0.0]) == pytest.approx(0.1)  # keep y <= 0.2
    assert safety.boundary_violation_m([0.0, 0.0, -5.0]) == 0.0  # the factory default has no floor
    on_cell = resolve_safety(SIM_CELL, path)
    assert on_cell.box_min_m == C.SAFETY_BOX_MIN_M and on_cell.force_limit_n == 100.0


@pytest.mark.parametrize("text, match", [
    ("tcp_box_max = [1, 1, 1]\n", "unknown key"),
    ("tcp_box_max_m = [1, 1]\n", "tcp_box_max_m: expected 3 finite numbers"),
    ("planes = [{normal = [0, 0, 0], offset_m = 0}]\n", "planes"),
    ("tcp_box_min_m = [2, 2, 2]\ntcp_box_max_m = [1, 1, 1]\n", "lower bound"),
    ("force_limit_n = -1\n", "force_limit_n"),
])
def test_a_bad_safety_config_is_a_one_line_error_naming_the_file(tmp_path, text, match):
    path = tmp_path / "safety.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as err:
        resolve_safety(None, path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_a_real_cells_config_or_a_bad_file_stops_the_server_before_it_listens(tmp_path, capsys):
    assert main(["--host", "127.0.0.1", "--config", str(REPO_ROOT / "configs" / "ur5.toml")]) == 2
    assert "kind" in capsys.readouterr().err
    assert main(["--host", "127.0.0.1", "--safety-config", str(tmp_path / "missing.toml")]) == 2
    assert "not found" in capsys.readouterr().err


def test_a_failing_control_script_command_ends_the_program_not_the_streams(caplog):
    with Twin(clock="sim") as twin:
        box = ControlBox(TwinPort(twin), series="e")
        viewer = Session(RecordingConn(1))
        assert box.setup_outputs(viewer, ["timestamp"], 500.0)[0] == 1 and box.start_session(viewer)
        assert box.run_control_script(offset=0)

        def broken():
            raise RuntimeError("a command bug")

        box.program.cycle = broken
        with caplog.at_level(logging.ERROR, logger="reconvla_ur5.twin.server.control_box"):
            box.tick()
            box.tick()
    assert box.program is None and box.runtime_state == 1
    assert len(viewer.conn.frames) == 2


def test_safety_limit_queries_follow_the_safety_configuration():
    with Twin(clock="sim", limits=factory_safety(), q0=UPRIGHT_Q) as factory, Twin(clock="sim", q0=UPRIGHT_Q) as cell:
        above_the_box = cell.control.getForwardKinematics()  # z ≈ 1.0 m
        assert TwinPort(factory).pose_within_limits(above_the_box)
        assert not TwinPort(cell).pose_within_limits(above_the_box)
        assert TwinPort(cell).joints_within_limits(UPRIGHT_Q)
        assert not TwinPort(cell).joints_within_limits([0.0, 0.0, 3.3, 0.0, 0.0, 0.0])  # elbow beyond ±π
