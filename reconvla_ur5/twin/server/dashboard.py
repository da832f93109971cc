"""The dashboard server (29999): one text command per line, one reply line each.

Replies are PolyScope's own wording where ur_rtde's ``DashboardClient`` checks them
(``Starting program``, ``Stopped``, ``Protective stop releasing``, ``Loading program: …``)
and where operators' scripts usually grep them (``Robotmode: RUNNING``). Commands are
matched case-insensitively, as on the controller.
"""

from __future__ import annotations

import logging
import time

from reconvla_ur5.robot.interface import ROBOT_MODE_NAMES, RUNTIME_STATE_PLAYING, SAFETY_MODE_NAMES
from reconvla_ur5.twin.constants import POLYSCOPE_VERSION_TEXT
from reconvla_ur5.twin.server.control_box import ControlBox
from reconvla_ur5.twin.server.net import Connection

log = logging.getLogger(__name__)

WELCOME = "Connected: Universal Robots Dashboard Server"
MAX_LINE_BYTES = 4096


class DashboardServer:
    """Answers dashboard commands against one control box."""

    def __init__(self, box: ControlBox, serial_number: str = "20235500001", remote_control: bool = True):
        self.box = box
        self.serial_number = serial_number
        self.remote_control = remote_control

    def answer(self, line: str) -> str:  # noqa: C901 - one branch per command
        """The reply to one command line (without its newline)."""
        box, twin = self.box, self.box.twin
        cmd = line.strip()
        low = cmd.lower()
        e_series = box.series == "e"
        with box.lock:
            box.refresh_safety()  # the tick may not have seen a stop that just happened
            if low == "polyscopeversion":
                return POLYSCOPE_VERSION_TEXT[box.series]
            if low == "get serial number" and e_series:
                return self.serial_number
            if low == "get robot model":
                return "UR5"
            if low == "is in remote control" and e_series:
                return "true" if self.remote_control else "false"
            if low == "robotmode":
                return f"Robotmode: {ROBOT_MODE_NAMES.get(twin.robot_mode(), 'NO_CONTROLLER')}"
            if low == "safetymode":
                return f"Safetymode: {SAFETY_MODE_NAMES.get(twin.safety_mode(), 'UNDEFINED_SAFETY_MODE')}"
            if low == "safetystatus":  # e-series 5.4+ and CB3 3.11+: both emulated versions have it
                return f"Safetystatus: {SAFETY_MODE_NAMES.get(twin.safety_mode(), 'UNDEFINED_SAFETY_MODE')}"
            if low == "power on":
                twin.power_on()
                return "Powering on"
            if low == "power off":
                box.stop_program("power off")
                twin.power_off()
                return "Powering off"
            if low == "brake release":
                twin.brake_release()
                return "Brake releasing"
            if low == "unlock protective stop":
                since = box.protective_stop_since
                if since is not None and time.monotonic() - since < box.unlock_delay_s:
                    return (f"Cannot unlock protective stop until {box.unlock_delay_s:g}s after occurrence. "
                            "Always inspect cause of protective stop before unlocking")
                twin.unlock_protective_stop()
                box.protective_stop_since = None
                return "Protective stop releasing"
            if low == "close safety popup":
                twin.close_safety_popup()
                return "closing safety popup"
            if low == "restart safety":
                box.stop_program("restart safety")
                twin.power_off()
                twin.unlock_protective_stop()
                return "Restarting safety"
            if low.startswith("load "):
                name = cmd[5:].strip()
                if not name.endswith(".urp"):
                    return f"File not found: {name}"
                box.stop_program("load")
                box.loaded_program = name if name.startswith("/") else f"/programs/{name}"
                return f"Loading program: {box.loaded_program}"
            if low == "get loaded program":
                return f"Loaded program: {box.loaded_program}" if box.loaded_program else "No program loaded"
            if low == "play":
                ok, _ = box.can_run_program()
                if box.loaded_program is None or not ok:
                    return "Failed to execute: play"
                box.stop_program("play")
                if not twin.program_started():
                    return "Failed to execute: play"
                box.urp_playing = True
                return "Starting program"
            if low == "stop":
                # Idempotent: ur_rtde's constructor sends stopScript, then "stop", and throws on
                # any reply but "Stopped" — by then the script has already ended.
                box.stop_program("dashboard stop")
                return "Stopped"
            if low == "pause":
                return "Failed to execute: pause"
            if low == "programstate":
                state = "PLAYING" if box.runtime_state == RUNTIME_STATE_PLAYING else "STOPPED"
                name = (box.loaded_program or "null").rsplit("/", 1)[-1]
                return f"{state} {name}"
            if low == "running":
                return f"Program running: {str(box.runtime_state == RUNTIME_STATE_PLAYING).lower()}"
            if low == "isprogramsaved":
                return f"true {(box.loaded_program or 'null').rsplit('/', 1)[-1]}"
            if low.startswith("popup "):
                return "showing popup"
            if low == "close popup":
                return "closing popup"
            if low.startswith("addtolog "):
                return "Added log message"
            if low.startswith("setuserrole "):
                return f"Setting user role: {cmd.split(None, 1)[1]}"
            if low == "get operational mode" and e_series:
                return "NONE"
            if low == "quit":
                return "Disconnected"
        return f"could not understand: '{cmd}'"


def handle(dashboard: DashboardServer, conn: Connection) -> None:
    """Serve one dashboard client until it disconnects or sends ``quit``."""
    conn.send((WELCOME + "\n").encode())
    buffer = bytearray()
    while True:
        chunk = conn.recv_some(MAX_LINE_BYTES)
        buffer += chunk
        while b"\n" in buffer:
            raw, _, rest = bytes(buffer).partition(b"\n")
            buffer = bytearray(rest)
            line = raw.decode("utf-8", "replace").rstrip("\r")
            reply = dashboard.answer(line)
            conn.send((reply + "\n").encode())
            if reply == "Disconnected":
                return
        if len(buffer) > MAX_LINE_BYTES:
            conn.send(b"could not understand: line too long\n")
            return
