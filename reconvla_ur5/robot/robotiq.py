"""A Robotiq 2F-85 through its URCap socket (port 63352 on the robot controller).

The protocol is ASCII, one request per line: ``SET VAR n [VAR n …]`` answered ``ack``,
``GET VAR`` answered ``VAR n``. Variables used: ``ACT`` (activate), ``GTO`` (go to
requested position), ``POS`` (requested / actual position 0..255, 0 open), ``SPE`` (speed
0..255), ``FOR`` (force 0..255), ``STA`` (0 reset, 1 activating, 3 active), ``OBJ``
(0 moving, 1/2 stopped on an object while opening/closing, 3 at the requested position),
``ATR`` (auto-release, cleared on reset). Satisfies ``reconvla_ur5.robot.interface.Gripper``.
"""

from __future__ import annotations

import socket
import time

PORT = 63352
STA_ACTIVE = 3
OBJ_DETECTED = (1, 2)


class GripperError(RuntimeError):
    """The gripper did not answer, or answered something other than the protocol says."""


def _byte(value: int, name: str) -> int:
    v = int(value)
    if not 0 <= v <= 255:
        raise ValueError(f"{name}: expected an integer in 0..255, got {value!r}")
    return v


class RobotiqGripper:
    """Client of the Robotiq URCap socket. ``connect()`` before use; one request at a time."""

    def __init__(self, host: str, port: int = PORT, timeout_s: float = 2.0):
        self.host, self.port, self.timeout_s = host, port, timeout_s
        self._sock: socket.socket | None = None

    def connect(self) -> None:
        self._sock = socket.create_connection((self.host, self.port), timeout=self.timeout_s)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def disconnect(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _request(self, line: str) -> str:
        if self._sock is None:
            raise GripperError(f"gripper {self.host}:{self.port}: not connected")
        self._sock.sendall(line.encode("ascii") + b"\n")
        # The URCap answers one short token; read until a newline, or briefly after the first
        # bytes when it omits one.
        data = b""
        self._sock.settimeout(self.timeout_s)
        try:
            while not data.endswith(b"\n"):
                chunk = self._sock.recv(1024)
                if not chunk:
                    raise GripperError(f"gripper {self.host}:{self.port}: connection closed after {line!r}")
                data += chunk
                self._sock.settimeout(0.05)
        except socket.timeout:
            if not data:
                raise GripperError(f"gripper {self.host}:{self.port}: no answer to {line!r} "
                                   f"within {self.timeout_s} s") from None
        return data.decode("ascii", errors="replace").strip()

    def _set(self, **variables: int) -> bool:
        reply = self._request("SET " + " ".join(f"{k} {v}" for k, v in variables.items()))
        return reply == "ack"

    def _get(self, variable: str) -> int:
        reply = self._request(f"GET {variable}")
        parts = reply.split()
        if len(parts) != 2 or parts[0] != variable or not parts[1].lstrip("-").isdigit():
            raise GripperError(f"gripper: expected '{variable} <int>' for GET {variable}, got {reply!r}")
        return int(parts[1])

    def activate(self, timeout_s: float = 5.0) -> None:
        """Reset (ACT 0, ATR 0) then activate (ACT 1) and wait until STA reports active."""
        if not (self._set(ACT=0) and self._set(ATR=0)):
            raise GripperError("gripper: reset (SET ACT 0 / SET ATR 0) not acknowledged")
        if not self._set(ACT=1):
            raise GripperError("gripper: SET ACT 1 not acknowledged")
        deadline = time.monotonic() + timeout_s
        while not self.is_active():
            if time.monotonic() > deadline:
                raise GripperError(f"gripper: not active {timeout_s} s after SET ACT 1")
            time.sleep(0.01)

    def is_active(self) -> bool:
        return self._get("STA") == STA_ACTIVE

    def move(self, position: int, speed: int = 255, force: int = 100) -> bool:
        """Request ``position`` (0 open .. 255 closed); True when the gripper acknowledged."""
        pos, spe, frc = _byte(position, "position"), _byte(speed, "speed"), _byte(force, "force")
        return self._set(POS=pos, SPE=spe, FOR=frc, GTO=1)

    def get_current_position(self) -> int:
        return self._get("POS")

    def object_detected(self) -> bool:
        return self._get("OBJ") in OBJ_DETECTED


class URCapServer:
    """The URCap socket protocol served over any ``interface.Gripper`` (the twin's, typically),
    so the unmodified :class:`RobotiqGripper` client — and the real-arm backend — can drive a
    simulated gripper. One client at a time, on a loopback address.

    ``SET`` accumulates POS/SPE/FOR and moves on ``GTO 1``; ``ACT 1`` activates; ``GET``
    answers ``POS`` (the current position), ``STA`` (3 active, else 0), ``OBJ`` (2 when an
    object stopped the fingers, else 3), ``ACT``, ``GTO``, ``SPE``, ``FOR``, ``ATR``.
    """

    def __init__(self, gripper, host: str = "127.0.0.1", port: int = PORT):
        import threading

        if not host.startswith("127."):
            raise ValueError(f"URCapServer: host must be a loopback address 127.x.x.x, got {host!r}")
        self.gripper = gripper
        self.vars = {"ACT": 0, "GTO": 0, "POS": 0, "SPE": 255, "FOR": 100, "ATR": 0}
        self._sock = socket.socket()
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind((host, port))
        self._sock.listen(1)
        self.address = self._sock.getsockname()
        self._thread = threading.Thread(target=self._serve, name="urcap-server", daemon=True)
        self._thread.start()

    def _answer(self, line: str) -> str:
        parts = line.split()
        if len(parts) >= 3 and parts[0] == "SET" and len(parts) % 2 == 1:
            try:
                values = {k: int(v) for k, v in zip(parts[1::2], parts[2::2])}
            except ValueError:
                return "nack"
            self.vars.update(values)
            if values.get("ACT") == 1:
                self.gripper.activate()
            if self.vars["GTO"] == 1 and ("GTO" in values or "POS" in values):
                if not self.gripper.move(self.vars["POS"], self.vars["SPE"], self.vars["FOR"]):
                    return "nack"
            return "ack"
        if len(parts) == 2 and parts[0] == "GET":
            name = parts[1]
            if name == "POS":
                return f"POS {int(self.gripper.get_current_position())}"
            if name == "STA":
                return f"STA {STA_ACTIVE if self.gripper.is_active() else 0}"
            if name == "OBJ":
                return f"OBJ {2 if self.gripper.object_detected() else 3}"
            if name in self.vars:
                return f"{name} {self.vars[name]}"
        return "nack"

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self._sock.accept()
            except OSError:
                return  # closed
            with conn:
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                buf = b""
                while True:
                    try:
                        data = conn.recv(1024)
                        if not data:
                            break
                        buf += data
                        while b"\n" in buf:
                            line, buf = buf.split(b"\n", 1)
                            reply = self._answer(line.decode("ascii", errors="replace").strip())
                            conn.sendall(reply.encode("ascii") + b"\n")
                    except OSError:  # the client reset the link (mid-reply too): serve the next one
                        break

    def close(self) -> None:
        try:
            self._sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self._sock.close()
        self._thread.join(timeout=2.0)
