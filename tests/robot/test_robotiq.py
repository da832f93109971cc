"""The Robotiq URCap client against a small loopback server speaking the same ASCII protocol."""

import socket
import threading

import pytest

from reconvla_ur5.robot.robotiq import GripperError, RobotiqGripper


class URCapServer:
    """Implements SET/GET on 127.0.0.1 like the URCap: 'ack' / 'VAR n', one line per request.

    The actual position moves 100 counts toward the request per GET POS, and stops at 200 when
    closing (an object), so OBJ reports 2 there.
    """

    def __init__(self, garbage_reply: str | None = None):
        self.vars = {"ACT": 0, "GTO": 0, "POS": 0, "SPE": 0, "FOR": 0, "STA": 0, "OBJ": 3, "ATR": 0}
        self.actual = 0
        self.lines: list[str] = []
        self.garbage_reply = garbage_reply
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(1)
        self.port = self.sock.getsockname()[1]
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _answer(self, line: str) -> str:
        parts = line.split()
        if self.garbage_reply is not None:
            return self.garbage_reply
        if parts[0] == "SET":
            for name, value in zip(parts[1::2], parts[2::2]):
                self.vars[name] = int(value)
            self.vars["STA"] = 3 if self.vars["ACT"] else 0
            return "ack"
        name = parts[1]
        if name == "POS":
            goal = min(self.vars["POS"], 200) if self.vars["GTO"] else self.actual
            step = max(-100, min(100, goal - self.actual))
            self.actual += step
            self.vars["OBJ"] = 2 if self.actual == 200 and self.vars["POS"] > 200 else (3 if self.actual == goal else 0)
            return f"POS {self.actual}"
        return f"{name} {self.vars[name]}"

    def _serve(self):
        conn, _ = self.sock.accept()
        buf = b""
        with conn:
            while True:
                data = conn.recv(1024)
                if not data:
                    return
                buf += data
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    self.lines.append(line.decode())
                    conn.sendall(self._answer(line.decode()).encode() + b"\n")

    def close(self):
        self.sock.close()


@pytest.fixture
def server():
    s = URCapServer()
    yield s
    s.close()


def test_activate_move_and_read_back(server):
    g = RobotiqGripper("127.0.0.1", server.port)
    g.connect()
    try:
        g.activate()
        assert g.is_active()
        assert server.lines[:3] == ["SET ACT 0", "SET ATR 0", "SET ACT 1"]
        assert g.move(120, speed=50, force=10)
        assert server.lines[-1] == "SET POS 120 SPE 50 FOR 10 GTO 1"
        assert [g.get_current_position() for _ in range(3)] == [100, 120, 120]
        assert not g.object_detected()
        assert g.move(255)
        for _ in range(3):
            g.get_current_position()
        assert g.get_current_position() == 200
        assert g.object_detected()
    finally:
        g.disconnect()


def test_out_of_range_command_is_refused_before_sending(server):
    g = RobotiqGripper("127.0.0.1", server.port)
    g.connect()
    try:
        with pytest.raises(ValueError, match="position"):
            g.move(256)
        with pytest.raises(ValueError, match="force"):
            g.move(10, force=-1)
        assert server.lines == []
    finally:
        g.disconnect()


def test_unexpected_reply_raises_and_nack_is_false():
    s = URCapServer(garbage_reply="nack")
    g = RobotiqGripper("127.0.0.1", s.port)
    g.connect()
    try:
        assert g.move(10) is False
        with pytest.raises(GripperError, match="GET POS"):
            g.get_current_position()
        with pytest.raises(GripperError, match="SET ACT 0"):
            g.activate()
    finally:
        g.disconnect()
        s.close()


def test_urcap_server_serves_the_twins_gripper_to_the_client():
    """The package's URCap server over the twin's gripper, driven by the client."""
    from reconvla_ur5.robot.robotiq import URCapServer
    from reconvla_ur5.twin.twin import Twin

    with Twin() as twin:
        server = URCapServer(twin.gripper, "127.0.0.1", 0)
        g = RobotiqGripper("127.0.0.1", server.address[1])
        g.connect()
        try:
            g.activate()
            assert g.is_active() and g.get_current_position() == 0
            assert g.move(200, speed=255, force=50)
            twin.sleep(1.5)  # the fingers travel on the twin's clock
            assert abs(g.get_current_position() - 200) <= 3
            assert not g.object_detected()
            with pytest.raises(GripperError, match="GET XYZ"):
                g._get("XYZ")
        finally:
            g.disconnect()
            server.close()


def test_urcap_server_only_binds_loopback():
    from reconvla_ur5.robot.robotiq import URCapServer

    with pytest.raises(ValueError, match="loopback"):
        URCapServer(object(), "0.0.0.0", 0)


def test_urcap_server_outlives_a_client_reset_mid_reply():
    """A client reset while its replies are being sent (a cut link, tests/faults) must not end
    the serving thread: the next client is answered."""
    import socket
    import struct

    from reconvla_ur5.robot.robotiq import URCapServer

    class Idle:
        def is_active(self):
            return True

    server = URCapServer(Idle(), "127.0.0.1", 0)
    try:
        for _ in range(3):  # one reset may land between two replies; a few make a failed send certain
            sock = socket.create_connection(server.address)
            sock.sendall(b"GET STA\n" * 20000)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            sock.close()  # RST, replies unread
        g = RobotiqGripper(*server.address)
        g.connect()
        try:
            assert g.is_active()
        finally:
            g.disconnect()
    finally:
        server.close()
