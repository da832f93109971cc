"""twin-server's layers in-process: RTDE framing and types, recipes and input ownership, the
dashboard's replies, the control script's register protocol on a sim-clock twin."""

from __future__ import annotations

import struct

import pytest
import rtde_control

from reconvla_ur5.jobs.twin_server import main
from reconvla_ur5.twin.server import protocol as P
from reconvla_ur5.twin.server import registers as R
from reconvla_ur5.twin.server.control_box import ControlBox, Session
from reconvla_ur5.twin.server.dashboard import DashboardServer
from reconvla_ur5.twin.server.net import loopback_host
from reconvla_ur5.twin.server.script import register_offset, script_function_name
from reconvla_ur5.twin.server.twin_port import TwinPort
from reconvla_ur5.twin.twin import Twin


@pytest.fixture(scope="module")
def twin():
    with Twin(clock="sim") as t:
        yield t


@pytest.fixture
def box(twin):
    twin.reset()
    return ControlBox(TwinPort(twin), series="e", unlock_delay_s=5.0)


class FakeConn:
    """Stands in for a socket where only identity matters (sessions key on it)."""

    peer = ("127.0.0.1", 0)


# --- framing and types ----------------------------------------------------------------------

def test_frame_header_counts_itself():
    data = P.frame(P.CONTROL_PACKAGE_START, b"\x01")
    assert struct.unpack(">HB", data[:3]) == (4, ord("S"))


def test_every_type_round_trips_through_a_recipe():
    names = ["actual_q", "actual_tool_accelerometer", "joint_mode", "timestamp", "actual_digital_input_bits",
             "runtime_state", "robot_mode", "tool_output_mode", "output_bit_register_64"]
    types = [P.OUTPUT_TYPES[n] for n in names]
    assert set(types) == {"VECTOR6D", "VECTOR3D", "VECTOR6INT32", "DOUBLE", "UINT64", "UINT32", "INT32",
                          "UINT8", "BOOL"}
    values = [[0.5] * 6, [1.0, 2.0, 3.0], [253] * 6, 12.25, 2**40 + 3, 2, -1, 7, True]
    recipe = P.Recipe(3, names, types)
    payload = recipe.pack(values)
    assert payload[0] == 3 and len(payload) == 1 + 48 + 24 + 24 + 8 + 8 + 4 + 4 + 1 + 1
    assert list(recipe.unpack(payload[1:]).values()) == values


def test_a_data_package_of_the_wrong_size_is_a_protocol_error():
    recipe = P.Recipe(1, ["input_int_register_0"], ["INT32"])
    with pytest.raises(P.ProtocolError, match="needs 4"):
        recipe.unpack(b"\x00\x00")


def test_names_parse_with_ur_rtde_trailing_comma():
    assert P.parse_names(b"timestamp,actual_q,") == ["timestamp", "actual_q"]


def test_register_names_cover_both_ranges():
    for i in (0, 23, 24, 47):
        assert P.OUTPUT_TYPES[f"output_int_register_{i}"] == "INT32"
        assert P.INPUT_TYPES[f"input_double_register_{i}"] == "DOUBLE"
    assert "input_int_register_48" not in P.INPUT_TYPES


# --- recipes, ownership, IO ---------------------------------------------------------------

def test_input_fields_belong_to_the_first_connection_until_it_closes(box):
    first, second = Session(FakeConn()), Session(FakeConn())
    assert box.setup_inputs(first, ["input_int_register_0", "input_double_register_0"]) == (1, ["INT32", "DOUBLE"])
    # The same connection may reuse its fields in further recipes (ur_rtde's 23 all hold int 0).
    assert box.setup_inputs(first, ["input_int_register_0"])[0] == 2
    recipe_id, types = box.setup_inputs(second, ["input_int_register_1", "input_int_register_0"])
    assert recipe_id == 0 and types == ["INT32", P.IN_USE]
    box.end_session(first)
    assert box.setup_inputs(second, ["input_int_register_0"])[0] == 1


def test_unknown_names_and_bad_frequencies_are_refused(box):
    session = Session(FakeConn())
    assert box.setup_inputs(session, ["no_such_input"]) == (0, [P.NOT_FOUND])
    assert box.setup_outputs(session, ["timestamp", "nope"], 500.0) == (0, ["DOUBLE", P.NOT_FOUND])
    assert box.setup_outputs(session, ["timestamp"], 1000.0)[0] == 0
    assert box.setup_outputs(session, ["timestamp"], 125.0) == (1, ["DOUBLE"])


def test_masked_outputs_change_only_the_masked_bits(box):
    session = Session(FakeConn())
    rid, _ = box.setup_inputs(session, ["input_int_register_23", "standard_digital_output_mask",
                                        "standard_digital_output"])
    recipe = session.inputs[rid]
    box.write_inputs(session, rid, recipe.pack([0, 0b1010, 0b1010])[1:])
    box.write_inputs(session, rid, recipe.pack([0, 0b0010, 0b0000])[1:])
    assert box.standard_do == 0b1000
    assert box.values(["actual_digital_output_bits"]) == {"actual_digital_output_bits": 0b1000}


def test_loopback_only():
    assert loopback_host("127.3.2.1") == "127.3.2.1"
    for bad in ("0.0.0.0", "192.168.1.5", "localhost", "::1", ""):
        with pytest.raises(ValueError, match="loopback"):
            loopback_host(bad)
    assert main(["--host", "0.0.0.0"]) == 2


# --- dashboard ------------------------------------------------------------------------------

def test_dashboard_replies_as_polyscope(box):
    dash = DashboardServer(box, serial_number="20235500001")
    assert dash.answer("PolyscopeVersion") == "URSoftware 5.11.1.108318 (Mar 23 2021)"
    assert dash.answer("get serial number") == "20235500001"
    assert dash.answer("robotmode") == "Robotmode: RUNNING"
    assert dash.answer("safetystatus") == "Safetystatus: NORMAL"
    assert dash.answer("is in remote control") == "true"
    assert dash.answer("stop") == "Stopped"  # nothing runs: still "Stopped" (ur_rtde throws on anything else)
    assert dash.answer("play") == "Failed to execute: play"  # nothing loaded
    assert dash.answer("load pick.urp") == "Loading program: /programs/pick.urp"
    assert dash.answer("play") == "Starting program"
    assert dash.answer("programState") == "PLAYING pick.urp"
    assert dash.answer("stop") == "Stopped"
    assert dash.answer("power off") == "Powering off"
    assert dash.answer("robotmode") == "Robotmode: POWER_OFF"
    assert dash.answer("power on") == "Powering on"
    assert dash.answer("robotmode") == "Robotmode: IDLE"
    assert dash.answer("brake release") == "Brake releasing"
    assert dash.answer("robotmode") == "Robotmode: RUNNING"
    assert dash.answer("close safety popup") == "closing safety popup"
    assert dash.answer("frobnicate") == "could not understand: 'frobnicate'"


def test_local_control_mode_says_so(box):
    assert DashboardServer(box, remote_control=False).answer("is in remote control") == "false"


def test_dashboard_unlock_waits_out_the_delay(box, twin):
    dash = DashboardServer(box)
    assert twin.control.triggerProtectiveStop()
    assert dash.answer("safetymode") == "Safetymode: PROTECTIVE_STOP"
    assert box.protective_stop_since is not None
    assert dash.answer("unlock protective stop").startswith("Cannot unlock protective stop until 5s")
    box.protective_stop_since -= 6.0  # as if six seconds had passed
    assert dash.answer("unlock protective stop") == "Protective stop releasing"
    assert dash.answer("safetymode") == "Safetymode: NORMAL"


def test_cb_series_claims_polyscope_3_and_lacks_e_series_commands(twin):
    box = ControlBox(TwinPort(twin), series="cb")
    dash = DashboardServer(box)
    assert box.rate_hz == 125.0 and box.controller_version[0] == 3
    assert dash.answer("PolyscopeVersion").startswith("URSoftware 3.15")
    assert dash.answer("get serial number").startswith("could not understand")


# --- the control script's register protocol ------------------------------------------------

UR_RTDE_HEADER = ("def rtde_control():\n# HEADER_BEGIN\n    global reg_offset_float = # float register offset\n"
                  "24    global reg_offset_int = # int register offset\n24    global force_mode_type = 2\n")


def test_script_recognised_with_ur_rtde_offset_injection():
    assert script_function_name(UR_RTDE_HEADER) == "rtde_control"
    assert register_offset(UR_RTDE_HEADER) == 24
    with pytest.raises(ValueError, match="reg_offset_int"):
        register_offset("def rtde_control():\n  textmsg(1)\nend\n")


def test_async_progress_register_decodes_with_ur_rtde():
    progress = R.AsyncProgress()
    started = rtde_control.AsyncOperationStatus(progress.encode(0))
    assert started.isAsyncOperationRunning() and started.progress() == 0 and started.operationId() == 1
    finished = rtde_control.AsyncOperationStatus(progress.encode(-1))
    assert not finished.isAsyncOperationRunning() and finished.operationId() == 1
    assert finished.changeCount() == started.changeCount() + 1


def _command(box, cmd, doubles=(), async_flag=0):
    box.in_int[0] = cmd
    box.in_int[1] = async_flag
    for i, v in enumerate(doubles):
        box.in_double[i] = v


def test_movel_through_the_registers_handshakes_like_the_script(box, twin):
    assert box.run_control_script(offset=0)
    box.tick()
    assert box.out_int[0] == R.SCRIPT_READY
    target = twin.receive.getActualTCPPose()
    target[2] -= 0.03
    _command(box, R.MOVEL, [*target, 0.25, 1.2])
    box.tick()
    assert box.out_int[0] == R.SCRIPT_READY  # blocked in movel: no "done" yet
    twin.sleep(0.6)
    box.tick()
    assert box.out_int[0] == R.SCRIPT_DONE
    _command(box, R.NO_CMD)
    box.tick()
    assert box.out_int[0] == R.SCRIPT_READY
    pose = twin.receive.getActualTCPPose()
    assert max(abs(a - b) for a, b in zip(pose[:3], target[:3])) < 1e-3


def test_forward_kinematics_lands_in_the_output_registers(box, twin):
    assert box.run_control_script(offset=24)
    _command(box, 0)
    box.in_int[24] = R.GET_FORWARD_KINEMATICS_DEFAULT
    box.tick()
    assert box.out_int[24] == R.SCRIPT_DONE
    assert box.out_double[24:30] == pytest.approx(twin.control.getForwardKinematics(), abs=1e-9)


def test_stop_script_ends_the_program_and_an_unknown_command_stops_it(box):
    assert box.run_control_script(offset=0)
    _command(box, R.STOP_SCRIPT)
    box.tick()
    assert box.runtime_state == 1 and box.program is None
    assert box.run_control_script(offset=0)
    _command(box, 7)  # force_mode_stop: not implemented by the twin
    box.tick()
    assert box.runtime_state == 1


def test_arguments_the_twin_rejects_stop_the_program_instead_of_hanging(box):
    assert box.run_control_script(offset=0)
    _command(box, R.GET_FORWARD_KINEMATICS_ARGS, [float("nan")] * 12)
    box.tick()
    assert box.runtime_state == 1  # ur_rtde sees the program stop and returns False at once
