"""Fuzzing the twin-server's ports (``twin/server/rtde.py`` + ``protocol.py``, ``dashboard.py``,
``script.py``): random and mutated-valid RTDE frames, dashboard lines and script text, sent to
the parsing functions directly and over real sockets to one ``reconvla-ur5 twin-server``
subprocess (``tests/support/twin_server.py``).

Property: the server answers or closes that connection, never crashes, and a fresh client
keeps working afterwards (the dashboard answers ``robotmode``, RTDE negotiates its version,
and — after the register fuzz with ur_rtde's control script running — the RTDE stream keeps
ticking).
"""

from __future__ import annotations

import math
import socket
import struct
import time

import pytest
from fuzz.common import examples
from hypothesis import given, settings
from hypothesis import strategies as st
from support.twin_server import free_loopback_host, start_twin_server

from reconvla_ur5.twin.server import protocol as P
from reconvla_ur5.twin.server import registers as R
from reconvla_ur5.twin.server.script import register_offset, script_function_name

RTDE, DASHBOARD, SCRIPT = 30004, 29999, 30003
OUTPUT_NAMES = sorted(P.OUTPUT_TYPES)
INPUT_NAMES = sorted(P.INPUT_TYPES)
names = st.lists(st.one_of(st.sampled_from(OUTPUT_NAMES + INPUT_NAMES), st.sampled_from(("", "x", "NOT_FOUND", " ")),
                           st.text(max_size=8)), max_size=6)
doubles = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                    st.sampled_from((math.nan, math.inf, -math.inf, 0.0, 1e300, -1e300, 0.5, 125.0, 500.0)))


# --------------------------------------------------------------------------- parsers, in process
@given(payload=st.binary(max_size=200))
def test_parse_names(payload):
    try:
        out = P.parse_names(payload)
    except P.ProtocolError:
        return
    assert all(isinstance(n, str) and n == n.strip() and n for n in out)


@given(chosen=st.lists(st.sampled_from(OUTPUT_NAMES), min_size=1, max_size=5), payload=st.binary(max_size=120))
def test_recipe_unpack(chosen, payload):
    recipe = P.Recipe(1, chosen, [P.OUTPUT_TYPES[n] for n in chosen])
    try:
        values = recipe.unpack(payload)
    except P.ProtocolError:
        return
    assert set(values) == set(chosen)


@given(text=st.one_of(st.text(max_size=200), st.builds(
    lambda pre, n, post: f"{pre}def rtde_control():\n  global reg_offset_int = # int register offset\n{n}  {post}\nend",
    st.text(max_size=10), st.one_of(st.integers(-5, 10**6).map(str), st.text(max_size=6), st.just("9" * 5000)),
    st.text(max_size=10))))
def test_script_parsers(text):
    name = script_function_name(text)
    assert name is None or name.isidentifier()
    try:
        assert register_offset(text) in (0, 24)
    except ValueError:
        pass


# --------------------------------------------------------------------------- over sockets
@pytest.fixture(scope="module")
def server():
    with start_twin_server(free_loopback_host(), unlock_delay_s=0.0) as srv:
        yield srv


# Generous: on a loaded 2-core machine (load 8 in the long run) the accept and the first reply
# of a healthy server took over a second; a dead or wedged one still fails the check.
def _connect(host, port, timeout=10.0) -> socket.socket:
    return socket.create_connection((host, port), timeout=timeout)


def _drain(sock: socket.socket, quiet_s: float = 0.15, limit_s: float = 5.0, first_s: float = 5.0) -> bytes:
    """What the server sends until it closes, or is quiet for ``quiet_s`` (``first_s`` for the
    first bytes, for a reply that is due)."""
    out, deadline = b"", time.monotonic() + limit_s
    sock.settimeout(first_s)
    while time.monotonic() < deadline:
        try:
            chunk = sock.recv(65536)
        except TimeoutError:
            break
        except OSError:  # reset by the server: it closed the connection
            break
        if not chunk:
            break
        out += chunk
        sock.settimeout(quiet_s)
    return out


def _frame(msg_type: int, payload: bytes = b"") -> bytes:
    return struct.pack(">HB", 3 + len(payload), msg_type) + payload


def _read_frame(sock: socket.socket) -> tuple[int, bytes]:
    head = _recv_exact(sock, 3)
    size, msg_type = struct.unpack(">HB", head)
    return msg_type, _recv_exact(sock, size - 3)


def _recv_exact(sock, n) -> bytes:
    out = b""
    while len(out) < n:
        chunk = sock.recv(n - len(out))
        assert chunk, "server closed the connection"
        out += chunk
    return out


def assert_server_works(server, stream: bool = False) -> None:
    """A fresh dashboard client and a fresh RTDE client are served (with ``stream``: an
    output recipe's packages arrive with advancing timestamps — the tick is alive)."""
    assert server.process.poll() is None, "twin-server exited:\n" + "\n".join(server.output[-30:])
    with _connect(server.host, DASHBOARD) as dash:
        f = dash.makefile("rb")
        assert f.readline().startswith(b"Connected: Universal Robots Dashboard Server")
        dash.sendall(b"robotmode\n")
        assert f.readline().startswith(b"Robotmode: ")
    with _connect(server.host, RTDE) as rtde:
        rtde.sendall(_frame(P.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2)))
        assert _read_frame(rtde) == (P.REQUEST_PROTOCOL_VERSION, b"\x01")
        if stream:
            rtde.sendall(_frame(P.CONTROL_PACKAGE_SETUP_OUTPUTS, struct.pack(">d", 125.0) + b"timestamp"))
            msg_type, reply = _read_frame(rtde)
            assert msg_type == P.CONTROL_PACKAGE_SETUP_OUTPUTS and reply[0] >= 1, reply
            rtde.sendall(_frame(P.CONTROL_PACKAGE_START))
            assert _read_frame(rtde) == (P.CONTROL_PACKAGE_START, b"\x01")
            stamps = []
            while len(stamps) < 3:
                msg_type, body = _read_frame(rtde)
                if msg_type == P.DATA_PACKAGE:
                    stamps.append(struct.unpack(">d", body[1:9])[0])
            assert stamps[0] < stamps[-1], f"the tick stopped: timestamps {stamps}"


@st.composite
def rtde_frames(draw) -> bytes:
    """Mutated-valid RTDE conversations, or raw bytes."""
    if draw(st.integers(0, 4)) == 0:
        return draw(st.binary(max_size=300))
    out = b""
    for _ in range(draw(st.integers(1, 6))):
        kind = draw(st.sampled_from(("V", "v", "O", "O1", "I", "S", "P", "U", "other", "size")))
        if kind == "V":
            out += _frame(P.REQUEST_PROTOCOL_VERSION, draw(st.binary(max_size=4)))
        elif kind == "v":
            out += _frame(P.GET_URCONTROL_VERSION, draw(st.binary(max_size=4)))
        elif kind in ("O", "O1"):
            body = ",".join(draw(names)).encode("utf-8", "replace")
            out += _frame(P.CONTROL_PACKAGE_SETUP_OUTPUTS, (struct.pack(">d", draw(doubles)) if kind == "O" else b"")
                          + body)
        elif kind == "I":
            out += _frame(P.CONTROL_PACKAGE_SETUP_INPUTS, ",".join(draw(names)).encode("utf-8", "replace"))
        elif kind == "S":
            out += _frame(P.CONTROL_PACKAGE_START, draw(st.binary(max_size=2)))
        elif kind == "P":
            out += _frame(P.CONTROL_PACKAGE_PAUSE)
        elif kind == "U":
            out += _frame(P.DATA_PACKAGE, bytes([draw(st.integers(0, 255))]) + draw(st.binary(max_size=60)))
        elif kind == "other":
            out += _frame(draw(st.integers(0, 255)), draw(st.binary(max_size=20)))
        else:  # a header announcing a size other than what follows
            out += struct.pack(">HB", draw(st.sampled_from((0, 1, 2, 3, 65535))), draw(st.integers(0, 255)))
    return out


@settings(max_examples=examples(25))
@given(data=rtde_frames())
def test_rtde_port(server, data):
    with _connect(server.host, RTDE) as sock:
        sock.sendall(data)
        _drain(sock, first_s=0.3)  # garbage may get no reply: the server waits for the rest of a frame
    assert_server_works(server)


KNOWN_LINES = ("robotmode", "safetymode", "safetystatus", "polyscopeVersion", "get robot model", "get serial number",
               "is in remote control", "power on", "brake release", "unlock protective stop", "close safety popup",
               "load x.urp", "load /programs/y.urp", "load x", "get loaded program", "play", "stop", "pause",
               "programState", "running", "isProgramSaved", "popup hi", "close popup", "addToLog hi",
               "setUserRole operator", "setUserRole", "get operational mode", "quit", "restart safety", "power off")


@st.composite
def dashboard_bytes(draw) -> bytes:
    lines = []
    for _ in range(draw(st.integers(1, 6))):
        kind = draw(st.sampled_from(("known", "known", "mutated", "text", "binary", "long")))
        if kind == "known":
            lines.append(draw(st.sampled_from(KNOWN_LINES)).encode())
        elif kind == "mutated":
            line = draw(st.sampled_from(KNOWN_LINES))
            line = draw(st.sampled_from((line.upper(), f"  {line}\t", line + " " + draw(st.text(max_size=8)),
                                         line.replace(" ", "\u00a0"), line + "\r", "\u212a" + line)))
            lines.append(line.encode("utf-8"))
        elif kind == "text":
            lines.append(draw(st.text(max_size=40)).encode("utf-8"))
        elif kind == "binary":
            lines.append(draw(st.binary(max_size=40)).replace(b"\n", b""))
        else:
            lines.append(b"x" * draw(st.sampled_from((4095, 4097, 9000))))
    return b"\n".join(lines) + (b"\n" if draw(st.booleans()) else b"")


@settings(max_examples=examples(25))
@given(data=dashboard_bytes())
def test_dashboard_port(server, data):
    with _connect(server.host, DASHBOARD) as sock:
        sock.sendall(data)
        reply = _drain(sock)
    assert reply.startswith(b"Connected: Universal Robots Dashboard Server\n")
    assert_server_works(server)


CONTROL_SCRIPT = "def rtde_control():\n  global reg_offset_int = # int register offset\n{offset}  global x = 2\n{body}end\n"


@st.composite
def script_bytes(draw) -> bytes:
    kind = draw(st.sampled_from(("control", "other_def", "line", "binary", "unterminated")))
    if kind == "control":
        offset = draw(st.sampled_from(("0", "24", "12", "-1", "99999999999", "", "x")))
        return CONTROL_SCRIPT.format(offset=offset, body=draw(st.text(max_size=30))).encode()
    if kind == "other_def":
        return f"def {draw(st.sampled_from(('prog', 'rtde_control2', '1x')))}():\n  textmsg(1)\nend\n".encode()
    if kind == "line":
        return draw(st.text(max_size=60)).encode() + b"\n"
    if kind == "binary":
        return draw(st.binary(max_size=200))
    return b"def rtde_control():\n" + draw(st.binary(max_size=100))  # no end: waits for the rest


@settings(max_examples=examples(20))
@given(data=script_bytes())
def test_script_port(server, data):
    with _connect(server.host, SCRIPT) as sock:
        sock.sendall(data)
        time.sleep(0.02)
    assert_server_works(server)


N_INTS, N_DOUBLES = 3, 12
REGISTERS = [f"input_int_register_{i}" for i in range(N_INTS)] + [f"input_double_register_{i}" for i in range(N_DOUBLES)]
COMMANDS = sorted({R.MOVEJ, R.MOVEJ_IK, R.MOVEL, R.MOVEL_FK, R.SPEEDJ, R.SPEEDL, R.SERVOJ, R.SPEED_STOP, R.SERVO_STOP,
                   R.SERVOL, R.GET_TARGET_WAYPOINT, R.SET_TCP, R.GET_INVERSE_KINEMATICS_ARGS, R.PROTECTIVE_STOP,
                   R.STOPL, R.STOPJ, R.SET_WATCHDOG, R.IS_POSE_WITHIN_SAFETY_LIMITS, R.IS_JOINTS_WITHIN_SAFETY_LIMITS,
                   R.GET_FORWARD_KINEMATICS_ARGS, R.GET_INVERSE_KINEMATICS_DEFAULT, R.STOP_SCRIPT, R.NO_CMD, 5, 70, 200})


@settings(max_examples=examples(10))
@given(packages=st.lists(st.tuples(st.one_of(st.sampled_from(COMMANDS), st.integers(-(2**31), 2**31 - 1)),
                                   st.lists(st.integers(-(2**31), 2**31 - 1), min_size=N_INTS - 1,
                                            max_size=N_INTS - 1),
                                   st.lists(doubles, min_size=N_DOUBLES, max_size=N_DOUBLES)),
                         min_size=1, max_size=4))
def test_control_script_registers(server, packages):
    """ur_rtde's control script running (offset 0), then random command ids and arguments —
    NaN, infinite, huge — in its input registers, as a broken or hostile client could write."""
    with _connect(server.host, SCRIPT) as script:
        script.sendall(CONTROL_SCRIPT.format(offset="0", body="").encode())
        time.sleep(0.05)
    with _connect(server.host, RTDE) as rtde:
        rtde.sendall(_frame(P.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2)))
        _read_frame(rtde)
        rtde.sendall(_frame(P.CONTROL_PACKAGE_SETUP_INPUTS, ",".join(REGISTERS).encode()))
        msg_type, reply = _read_frame(rtde)
        assert msg_type == P.CONTROL_PACKAGE_SETUP_INPUTS
        recipe = reply[0]
        if recipe:  # 0: another (earlier) connection still owns the registers — nothing to fuzz through
            pack = struct.Struct(">" + "i" * N_INTS + "d" * N_DOUBLES)
            for cmd, ints, ds in packages:
                rtde.sendall(_frame(P.DATA_PACKAGE, bytes([recipe]) + pack.pack(cmd, *ints, *ds)))
                time.sleep(0.01)
            rtde.sendall(_frame(P.DATA_PACKAGE, bytes([recipe]) + pack.pack(R.STOP_SCRIPT, *[0] * (N_INTS - 1),
                                                                             *[0.0] * N_DOUBLES)))
            time.sleep(0.02)
    assert_server_works(server, stream=True)
    with _connect(server.host, DASHBOARD) as dash:  # clear a protective stop the commands may have caused
        dash.sendall(b"unlock protective stop\npower on\nbrake release\nquit\n")
        _drain(dash)


def test_no_handler_or_tick_failed(server):
    """Runs last in this module: the fuzzing above left no traceback in the server's log (a
    handler's or the tick's exception is caught and logged there: the connection closes, the
    server lives, but it is a bug)."""
    time.sleep(0.2)
    failures = [line for line in server.output if "failed" in line and ("handler" in line or "tick" in line)
                or line.startswith("Traceback")]
    assert not failures, "\n".join(server.output[-40:])
