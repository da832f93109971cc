"""The real UR5 through ur_rtde 1.6.5, plus the Robotiq gripper on the URCap socket.

ur_rtde's constructors take no port arguments: they connect to 29999 (dashboard), 30004
(RTDE) and 30003 (script) on ``host``; the gripper is on 63352. The twin's RTDE server binds
the same ports on a 127.x address, so ``--robot ur5 --host 127.0.0.2`` drives it through
this very module, unchanged.

The objects are ur_rtde's own; :class:`reconvla_ur5.robot.arm.Arm` checks every return
value (ur_rtde returns ``False`` on a protective stop, a stopped script or a timeout).

Where ur_rtde 1.6.5 would wait for ever, this module bounds the wait:

* once the controller is gone, ur_rtde's commands either raise from its reconnect attempt or,
  those that wait for the controller's answer (servoStop, stopL, stopScript, ...), block for
  ever. The control interface is wrapped (:class:`BoundedControl`): its commands answer
  ``False`` (ur_rtde's own answer for a timeout) when the connection is down, and the waiting
  ones run with a deadline;
* ``RTDEReceiveInterface``'s constructor waits for ever, holding the GIL, on a port that
  accepts but never answers; the RTDE port is asked for its protocol version first, with a
  deadline (:func:`probe_rtde`);
* on a stalled link or a frozen controller the sockets stay up and ur_rtde repeats the last
  state for ever, ``isConnected()`` true: the receive interface is wrapped
  (:class:`FreshReceive`) so that a controller timestamp that stops advancing for
  :data:`STALE_AFTER_S` counts as a lost connection (tests/faults: the loop ran blind otherwise).

Connection failures raise ``ConnectionError("cannot connect to the UR controller at HOST: ...")``.
"""

from __future__ import annotations

import functools
import socket
import struct
import threading
import time

from reconvla_ur5.robot.robotiq import PORT as GRIPPER_PORT
from reconvla_ur5.robot.robotiq import RobotiqGripper

DASHBOARD_PORT, RTDE_PORT = 29999, 30004
# The control interface's commands that go to the controller (those the arm sends): the ones
# that only send, and the ones that wait for its answer with how long each may (s). Stops take
# well under a second; reuploadScript waits up to 5 s for the script to run.
SEND_ONLY = ("servoL", "kickWatchdog")
ANSWER_TIMEOUT_S = {"servoStop": 5.0, "stopL": 5.0, "stopScript": 5.0, "setWatchdog": 5.0, "reuploadScript": 10.0,
                    "teachMode": 5.0, "endTeachMode": 5.0}
# The controller streams its state at 125 / 500 Hz: no new package for this long means the link
# or the controller is gone (its watchdog, when armed, has stopped the arm by then).
STALE_AFTER_S = 1.0
_RTDE_REQUEST_PROTOCOL_VERSION = ord("V")  # UR's RTDE guide: >HB header, then >H version


def probe_rtde(host: str, timeout_s: float) -> None:
    """Ask the RTDE server on ``host`` for protocol version 2 within ``timeout_s``;
    ``ConnectionError`` when it does not answer."""
    where = f"RTDE interface (port {RTDE_PORT})"
    reply = b""
    try:
        with socket.create_connection((host, RTDE_PORT), timeout=timeout_s) as sock:
            sock.sendall(struct.pack(">HBH", 5, _RTDE_REQUEST_PROTOCOL_VERSION, 2))
            while len(reply) < 4 and (chunk := sock.recv(4 - len(reply))):  # header + "accepted"
                reply += chunk
    except TimeoutError:
        raise ConnectionError(f"{where} did not answer within {timeout_s:g} s") from None
    except OSError as err:
        raise ConnectionError(f"{where}: {err.strerror or err}") from None
    if len(reply) < 4 or reply[2] != _RTDE_REQUEST_PROTOCOL_VERSION:
        raise ConnectionError(f"{where} closed the connection without an RTDE answer")


class BoundedControl:
    """ur_rtde's ``RTDEControlInterface`` whose commands (:data:`SEND_ONLY`,
    :data:`ANSWER_TIMEOUT_S`) return ``False`` once the connection is down: not sent when it
    is down already, and when it drops during one (ur_rtde's reconnect then raises). A command
    that waits for the answer runs in a worker thread (ur_rtde releases the GIL in it) with its
    deadline; past it the interface counts as disconnected. A worker left waiting is a daemon
    thread, so it never keeps the process alive. Every other call (the periods, the getters
    of the state already received, disconnect) passes through.
    """

    def __init__(self, control):
        self._control = control
        self._lost = False
        self._worker: threading.Thread | None = None

    def isConnected(self) -> bool:
        return not self._lost and self._control.isConnected()

    def __getattr__(self, name: str):
        call = getattr(self._control, name)
        if name in ANSWER_TIMEOUT_S:
            return functools.partial(self._bounded, ANSWER_TIMEOUT_S[name], call)
        if name in SEND_ONLY:
            return functools.partial(self._send, call)
        return call

    def _send(self, call, *args):
        if not self.isConnected():
            return False
        try:
            return call(*args)
        except RuntimeError:
            if self._control.isConnected():
                raise
            return False

    def _bounded(self, timeout_s: float, call, *args):
        # One at a time: a command interrupted by a signal may still be waiting.
        if self._worker is not None:
            self._worker.join(timeout_s)
            self._lost |= self._worker.is_alive()
        outcome: list = []

        def run() -> None:
            try:
                outcome.append((True, self._send(call, *args)))
            except BaseException as err:  # noqa: BLE001 — re-raised in the caller's thread
                outcome.append((False, err))

        self._worker = threading.Thread(target=run, name="ur_rtde-command", daemon=True)
        self._worker.start()
        self._worker.join(timeout_s)
        if not outcome:
            self._lost = True
            return False
        self._worker = None
        returned, value = outcome[0]
        if not returned:
            raise value
        return value


class FreshReceive:
    """ur_rtde's ``RTDEReceiveInterface`` whose ``isConnected()`` is also false once the
    controller's timestamp has not advanced for ``stale_after_s`` (latched: the episode that
    saw it ends as a lost controller). Everything else passes through."""

    def __init__(self, receive, stale_after_s: float = STALE_AFTER_S):
        self._receive, self.stale_after_s = receive, stale_after_s
        self._stamp: float | None = None
        self._since = time.monotonic()
        self._stale = False

    def isConnected(self) -> bool:
        if self._stale or not self._receive.isConnected():
            return False
        stamp, now = self._receive.getTimestamp(), time.monotonic()
        if stamp != self._stamp:
            self._stamp, self._since = stamp, now
        elif now - self._since > self.stale_after_s:
            self._stale = True
        return not self._stale

    def __getattr__(self, name: str):
        return getattr(self._receive, name)


class URRTDEBackend:
    """``.control`` / ``.receive`` / ``.dashboard`` / ``.gripper`` on a real controller.

    ``frequency_hz`` is the RTDE rate (−1: ur_rtde picks 500 Hz on e-series, 125 Hz on CB).
    ``rt_priority`` is passed to both RTDE interfaces. On a real-time kernel ur_rtde's own
    default (0) makes the *constructing* thread SCHED_FIFO at the highest priority, and every
    thread started after it inherits that: the policy's, the panel's, the camera readers'.
    Real-time Python threads contending for one interpreter lock starve each other (a test
    run hung that way after SVT-AV1 did the same, see ``policy/dataset.py``), so the default
    here (−1) leaves scheduling to the OS.
    """

    def __init__(self, host: str, frequency_hz: float = -1.0, gripper_port: int = GRIPPER_PORT,
                 connect_timeout_ms: int = 2000, rt_priority: int = -1):
        # Imported here so that the twin-only paths never load the native extension.
        import dashboard_client
        import rtde_control
        import rtde_receive

        self.host = host
        cannot = f"cannot connect to the UR controller at {host}"
        self.dashboard = dashboard_client.DashboardClient(host)
        try:
            self.dashboard.connect(connect_timeout_ms)
        except RuntimeError as err:
            raise ConnectionError(f"{cannot}: dashboard server (port {DASHBOARD_PORT}): {err}") from err
        opened = [self.dashboard]
        try:
            probe_rtde(host, connect_timeout_ms / 1000)
            self.receive = FreshReceive(rtde_receive.RTDEReceiveInterface(host, frequency_hz, rt_priority=rt_priority))
            opened.append(self.receive)
            self.control = BoundedControl(rtde_control.RTDEControlInterface(host, frequency_hz,
                                                                            rt_priority=rt_priority))
        except (ConnectionError, RuntimeError) as err:
            for client in opened:
                client.disconnect()
            raise ConnectionError(f"{cannot}: {err}") from err
        self.gripper = RobotiqGripper(host, gripper_port)
        try:
            self.gripper.connect()
        except OSError as err:
            self.control.disconnect()
            self.receive.disconnect()
            self.dashboard.disconnect()
            raise ConnectionError(f"Robotiq URCap socket {host}:{gripper_port}: {err} (is the URCap installed "
                                  f"and the gripper powered?)") from err

    def disconnect(self) -> None:
        """Close every connection; each step runs even when an earlier one fails."""
        try:
            self.gripper.disconnect()
        finally:
            try:
                self.control.disconnect()
            finally:
                try:
                    self.receive.disconnect()
                finally:
                    self.dashboard.disconnect()
