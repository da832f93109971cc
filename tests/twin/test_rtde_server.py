"""twin-server against the real ur_rtde 1.6.5 client (pinned in constraints.txt).

Each ur_rtde client runs in a subprocess under a timeout (``clients.py`` prints one JSON
object): ur_rtde's RTDEReceiveInterface constructor waits forever for data, so an in-process
client could hang the suite. One server per module; a second one for the two-twin test.
Servers listen on random free 127.x addresses so concurrent runs on one machine coexist.
"""

from __future__ import annotations

import json
import os
import socket
import struct
import subprocess
from pathlib import Path

import pytest

from support.twin_server import client_command, free_loopback_host, start_twin_server

UNLOCK_DELAY_S = 1.0
CLIENT_TIMEOUT_S = 60.0


def run_client(scenario: str, host: str, *extra: str, timeout_s: float = CLIENT_TIMEOUT_S) -> dict:
    cmd = client_command(scenario, host, "--unlock-delay-s", str(UNLOCK_DELAY_S), *extra)
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    assert done.returncode == 0, f"{scenario} failed:\n{done.stdout}\n{done.stderr}"
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def server():
    with start_twin_server(free_loopback_host(), unlock_delay_s=UNLOCK_DELAY_S, extra_args=("--gripper",)) as srv:
        yield srv


def _listening_addresses(pid: int) -> set[tuple[str, int]]:
    """(IPv4 address, port) of the TCP sockets process ``pid`` listens on (from /proc)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = set()
    for line in Path(f"/proc/{pid}/net/tcp").read_text().splitlines()[1:]:
        fields = line.split()
        local, state, inode = fields[1], fields[3], fields[9]
        if state == "0A" and inode in inodes:  # 0A: LISTEN
            ip_hex, port_hex = local.split(":")
            out.add((socket.inet_ntoa(struct.pack("<I", int(ip_hex, 16))), int(port_hex, 16)))
    return out


def test_server_listens_only_on_its_loopback_address(server):
    assert _listening_addresses(server.process.pid) == {(server.host, p) for p in (29999, 30003, 30004, 63352)}


def test_clients_connect_and_stream_at_500_hz(server):
    out = run_client("connect", server.host)
    assert out["polyscope"] == "5.11.1.108318"
    assert out["robotmode"] == "Robotmode: RUNNING" and out["safetystatus"] == "Safetymode: NORMAL"
    assert out["program_running"] and out["control_connected"] and out["receive_connected"] and out["io_connected"]
    assert (out["robot_mode"], out["safety_mode"], out["runtime_state"]) == (7, 1, 2)
    assert len(out["tcp_pose"]) == 6 and len(out["q"]) == 6
    # e-series: ur_rtde asks for 500 Hz; the server stamps every 2 ms tick.
    assert out["stream"]["median_step_s"] == pytest.approx(0.002, rel=0.25)


def test_movej_and_movel_reach_their_targets(server):
    out = run_client("moves", server.host)
    assert out["home_ok"] and out["movej_ok"] and out["movel_ok"]
    assert out["movej_err_rad"] < 1e-3 and out["movej_tcp_err_m"] < 1e-3
    assert out["movel_err_m"] < 1e-3
    assert out["movel_travel_m"] == pytest.approx(0.0707, abs=1e-3)
    assert out["fk_vs_receive_m"] < 1e-3
    assert out["ik_ok"] and out["fk_of_ik_err_m"] < 1e-4
    assert out["set_tcp_ok"] and out["restore_tcp_ok"]
    assert out["tcp_shift_m"] == pytest.approx(0.05, abs=1e-4)
    assert out["tcp_offset_after"][2] == pytest.approx(out["tcp_offset_before"][2] + 0.05, abs=1e-9)


def test_servol_streams_at_500_hz_and_the_arm_follows(server):
    out = run_client("servol", server.host, "--rate-hz", "500", "--duration-s", "1.0")
    assert out["movej_ok"]
    assert out["calls_ok"] == out["calls"] == 650
    assert out["final_err_m"] < 1e-3
    assert out["travel_m"] == pytest.approx(0.04, abs=1e-3)
    assert out["max_lag_m"] < 0.01
    assert out["servo_stop_ok"]


def test_servoj_and_speedj_drive_the_joints(server):
    out = run_client("joint_streams", server.host)
    assert out["movej_ok"] and out["servoj_ok"] and out["servo_stop_ok"]
    assert out["servoj_err_rad"] < 1e-3
    assert out["speedj_ok"] and out["speed_stop_ok"]
    assert 0.03 < out["speedj_dq_wrist3_rad"] < 0.15  # 0.2 rad/s for ≈0.4 s, with the ramps
    assert out["speedj_dq_others_rad"] < 1e-3


def test_speedl_moves_at_the_commanded_speed_and_speed_stop_or_stop_script_halts(server):
    out = run_client("speedl", server.host)
    assert out["movej_ok"] and out["speed_ok"] and out["stop_ok"]
    assert out["peak_speed_mps"] == pytest.approx(0.05, rel=0.1)
    assert -0.06 < out["dz_m"] < -0.015
    assert out["dxy_m"] < 1e-3
    assert out["final_speed_mps"] < 2e-3
    assert out["speed_up_ok"] and out["speed_up_peak_mps"] > 0.03
    assert out["stop_script_stops"]   # the program's end stops the twin's arm too


def test_async_move_reports_progress_and_stopl_halts_it(server):
    out = run_client("async_stop", server.host)
    assert out["movej_ok"] and out["async_ok"]
    assert out["idle_progress"] < 0 and not out["idle_running"]
    assert out["running"] and out["progress"] == 0
    assert out["op_id_running"] == (out["op_id_before"] + 1) % 128
    assert out["moving_speed_mps"] == pytest.approx(0.1, rel=0.1)
    assert out["after_progress"] < 0 and not out["after_running"]
    assert out["left_m"] > 0.05 and out["final_speed_mps"] < 2e-3
    assert out["async2_ok"] and out["async2_finished"] and out["async2_err_m"] < 1e-3


def test_protective_stop_refuses_commands_until_unlock_and_reupload(server):
    out = run_client("protective_stop", server.host)
    # protective_stop() halts the script before it signals "done": ur_rtde returns False.
    assert out["trigger_ok"] is False
    assert out["stopped_seen"] and out["safety_mode"] == 3
    assert out["dashboard_safety"] == "Safetymode: PROTECTIVE_STOP"
    assert out["movel_while_stopped"] is False and out["program_running_while_stopped"] is False
    assert "Cannot unlock protective stop" in out["early_unlock"]
    assert out["unlocked"]
    assert out["movel_after_unlock"] is False  # the program is gone until the script is re-uploaded
    assert out["reupload_ok"] and out["program_running_after_reupload"]
    assert out["movel_after_reupload"] and out["movel_err_m"] < 1e-3


def test_second_control_client_is_refused(server):
    out = run_client("second_control", server.host)
    assert out["first_running"]
    assert "already in use" in out["second"]
    assert out["first_still_running"] and out["first_fk_ok"]


def test_a_new_control_client_takes_over_a_script_left_running(server):
    out = run_client("reconnect", server.host)
    assert out["running_after_disconnect"]
    assert out["second_running"] and out["movel_ok"] and out["movel_err_m"] < 1e-3


def test_io_interface_outputs_are_reflected_in_the_receive_stream(server):
    out = run_client("io", server.host)
    assert all(out[k] for k in ("std3", "tool1", "conf2", "aout0", "aout1", "slider", "std3_off"))
    assert out["bits"] == (1 << 3) | (1 << (8 + 2)) | (1 << (16 + 1))
    assert out["std3_state"] is True
    assert out["analog0"] == pytest.approx(0.25) and out["analog1"] == pytest.approx(0.5)
    assert out["speed_fraction"] == pytest.approx(0.4)
    assert out["bits_after_off"] == (1 << (8 + 2)) | (1 << (16 + 1))
    assert "already in use" in out["second_io"]
    assert out["slow_move_ok"] and out["slow_speed_mps"] == pytest.approx(0.04, rel=0.1)


def test_gripper_answers_on_the_urcap_port(server):
    out = run_client("gripper", server.host)
    assert out["active"] and out["close_ok"] and out["open_ok"]
    assert out["closed_position"] > 250 and out["open_position"] < 5


def test_watchdog_stops_the_program_when_not_kicked(server):
    out = run_client("watchdog", server.host)
    assert out["set_ok"] and out["kicks_ok"] and out["running_while_kicked"]
    assert out["stopped_without_kicks"]
    assert out["reupload_ok"] and out["running_after_reupload"]


def test_two_twins_on_two_loopback_addresses(server):
    with start_twin_server(free_loopback_host(), series="cb", unlock_delay_s=UNLOCK_DELAY_S) as other:
        before = run_client("connect", other.host)
        procs = [subprocess.Popen(client_command(scenario, host), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                 for scenario, host in (("moves", server.host), ("connect", other.host))]
        results = []
        for proc in procs:
            stdout, stderr = proc.communicate(timeout=CLIENT_TIMEOUT_S)
            assert proc.returncode == 0, stderr
            results.append(json.loads(stdout.strip().splitlines()[-1]))
        cb_servo = run_client("servol", other.host, "--rate-hz", "125", "--duration-s", "0.8")
    moved, still = results
    assert cb_servo["calls_ok"] == cb_servo["calls"] == 100 + 37 and cb_servo["final_err_m"] < 1e-3
    assert moved["movel_ok"] and moved["movel_err_m"] < 1e-3
    # The CB-series twin: PolyScope 3.15, so ur_rtde streams at 125 Hz; it did not move.
    assert still["polyscope"] == "3.15.7.106331"
    assert still["stream"]["median_step_s"] == pytest.approx(0.008, rel=0.25)
    assert max(abs(a - b) for a, b in zip(still["tcp_pose"][:3], before["tcp_pose"][:3])) < 1e-4


class RawRTDE:
    """A bare RTDE client on a socket with a timeout, for what ur_rtde never sends."""

    def __init__(self, host: str):
        self.sock = socket.create_connection((host, 30004), timeout=2.0)

    def send(self, msg_type: str, payload: bytes = b"") -> None:
        self.sock.sendall(struct.pack(">HB", 3 + len(payload), ord(msg_type)) + payload)

    def read(self) -> tuple[str, bytes]:
        head = self._exact(3)
        size, msg_type = struct.unpack(">HB", head)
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
        reply_type, body = self.read()
        assert reply_type == msg_type
        return body


def test_raw_rtde_two_output_recipes_at_their_own_rates_and_pause(server):
    rtde = RawRTDE(server.host)
    assert rtde.request("V", struct.pack(">H", 2)) == b"\x01"
    assert struct.unpack(">IIII", rtde.request("v"))[:2] == (5, 11)
    assert rtde.request("O", struct.pack(">d", 1000.0) + b"timestamp") == b"\x00DOUBLE"
    assert rtde.request("O", struct.pack(">d", 500.0) + b"timestamp,no_such_variable") == b"\x00DOUBLE,NOT_FOUND"
    assert rtde.request("O", struct.pack(">d", 125.0) + b"timestamp,actual_q,joint_mode") == \
        b"\x01DOUBLE,VECTOR6D,VECTOR6INT32"
    assert rtde.request("O", struct.pack(">d", 500.0) + b"timestamp") == b"\x02DOUBLE"
    assert rtde.request("S") == b"\x01"
    counts = {1: 0, 2: 0}
    while sum(counts.values()) < 250:
        msg_type, body = rtde.read()
        assert msg_type == "U" and len(body) == (1 + 8 + 48 + 24 if body[0] == 1 else 1 + 8)
        counts[body[0]] += 1
    assert 2.5 < counts[2] / counts[1] < 6  # 500 Hz vs 125 Hz: four to one
    rtde.send("P")
    while True:  # packages already in flight, then the pause reply
        msg_type, body = rtde.read()
        if msg_type == "P":
            assert body == b"\x01"
            break
        assert msg_type == "U"
    rtde.sock.settimeout(0.2)
    with pytest.raises(TimeoutError):
        rtde.read()  # paused: nothing more arrives
    # A data package that does not match its recipe: the server closes the connection.
    rtde.sock.settimeout(2.0)
    assert rtde.request("I", b"input_int_register_30") == b"\x01INT32"
    rtde.send("U", b"\x01\x00")
    with pytest.raises(ConnectionError):
        rtde.read()
