"""ur_rtde's control script, executed: the register protocol driving the twin's controller.

ur_rtde uploads ``def rtde_control(): …`` (≈42 kB of URScript) on port 30003. This module does
not interpret URScript; it recognises that script, reads its register offset, and then does
what the script's main loop does, one cycle per controller tick (the script's ``sync()``):
read the command id, run the command on the twin, write "ready"/"done", results and async
progress to the output registers. Any other script stops the running program (as a real
controller replaces it) and is reported as unsupported.
"""

from __future__ import annotations

import logging
import re
from typing import TYPE_CHECKING, Callable

from reconvla_ur5.twin.server import registers as R

if TYPE_CHECKING:
    from reconvla_ur5.twin.server.control_box import ControlBox

log = logging.getLogger(__name__)

MIN_SPEED_FRACTION = 0.01

SCRIPT_NAME = "rtde_control"
# ur_rtde injects the value after the line's comment, so it lands at the start of the next line:
# "global reg_offset_int = # int register offset\n0    global force_mode_type = 2".
_OFFSET_RE = re.compile(r"global\s+reg_offset_int\s*=\s*(?:#[^\n]*\n)?\s*(\d+)")
_DEF_RE = re.compile(r"^def\s+([A-Za-z_]\w*)\s*\(\s*\)\s*:", re.MULTILINE)


def script_function_name(text: str) -> str | None:
    """The name of the top-level ``def name():`` a URScript program defines, if any."""
    match = _DEF_RE.search(text)
    return match.group(1) if match else None


def register_offset(text: str) -> int:
    """The register offset ur_rtde injected (0, or 24 with FLAG_UPPER_RANGE_REGISTERS)."""
    match = _OFFSET_RE.search(text)
    if match is None:
        raise ValueError("control script: no 'global reg_offset_int = N' line (not ur_rtde's script?)")
    offset = int(match.group(1))
    if offset not in (0, 24):
        raise ValueError(f"control script: register offset {offset}, expected 0 or 24")
    return offset


class ControlScript:
    """One running instance of ur_rtde's control script (a program on the controller).

    ``cycle()`` is called once per controller tick with the box's lock held. A command that
    blocks in URScript (a synchronous move or stop) leaves ``_blocking`` set: the main loop
    does not read registers until it reports completion, exactly as the script's thread
    would sit in ``movel``.
    """

    def __init__(self, box: "ControlBox", offset: int):
        self.box = box
        self.twin = box.twin
        self.offset = offset
        self.running = True
        self._executing = False
        self._blocking: Callable[[], bool] | None = None
        self._async_done: Callable[[], bool] | None = None
        self._progress = R.AsyncProgress()
        self._speed_joint = False  # which stop speedStop uses: stopj after speedJ, else stopl
        self._write_progress(-1)  # reset_async_progress()
        self._set_out_int(0, R.SCRIPT_READY)

    # Register access with the script's offset.
    def _in_int(self, i: int) -> int:
        return self.box.in_int[i + self.offset]

    def _in_double(self, i: int) -> float:
        return self.box.in_double[i + self.offset]

    def _in_vec6(self, first: int) -> list[float]:
        return [self._in_double(first + k) for k in range(6)]

    def _set_out_int(self, i: int, value: int) -> None:
        self.box.out_int[i + self.offset] = int(value)

    def _set_out_vec6(self, first: int, values) -> None:
        for k, v in enumerate(values):
            self.box.out_double[first + k + self.offset] = float(v)

    def _write_progress(self, value: int) -> None:
        self._set_out_int(2, self._progress.encode(value))

    def _finish_async(self) -> None:
        """stop_async_move(): a running async operation ends (signalled finished)."""
        if self._async_done is not None:
            self._async_done = None
            self._write_progress(-1)

    def halt(self, reason: str) -> None:
        """The program stops (stopScript, a runtime error, a protective stop, the watchdog)."""
        if not self.running:
            return
        self.running = False
        self._blocking = None
        self._finish_async()
        log.info("control script stopped: %s", reason)

    def cycle(self) -> None:
        """One pass of the script's main loop."""
        if not self.running:
            return
        if self._async_done is not None and self._async_done():
            self._finish_async()
        if self._blocking is not None:
            if not self._blocking():
                return
            self._blocking = None
            self._set_out_int(0, R.SCRIPT_DONE)
        cmd = self._in_int(0)
        if cmd in R.REALTIME:
            self._process(cmd)
            if self.running:
                self._set_out_int(0, R.SCRIPT_READY)
        elif cmd == R.NO_CMD:
            self._executing = False
            self._set_out_int(0, R.SCRIPT_READY)
        elif not self._executing:
            self._executing = True
            self._process(cmd)
            if self.running and self._blocking is None and cmd != R.STOP_SCRIPT:
                self._set_out_int(0, R.SCRIPT_DONE)

    # --- commands -------------------------------------------------------------------------

    def _require(self, ok: bool, what: str) -> bool:
        """A twin call that returned False stops the program, like a URScript runtime error."""
        if not ok:
            self.halt(f"{what} was refused by the controller")
        return ok

    def _slider(self) -> float:
        """The speed slider as a time scale: the controller slows programmed motion with it
        (velocities × f, accelerations × f²). Floored so that 0 crawls rather than fails."""
        return max(self.box.speed_fraction, MIN_SPEED_FRACTION)

    def _start_move(self, kind: str, target, velocity: float, acceleration: float, asynchronous: bool) -> None:
        self._finish_async()
        f = self._slider()
        if not self._require(self.twin.move(kind, target, velocity * f, acceleration * f * f), kind):
            return
        if asynchronous:
            self._write_progress(0)  # signal_async_operation_started()
            self._async_done = self.twin.async_progress_check()
        else:
            self._blocking = self.twin.motion_done_check()

    def _process(self, cmd: int) -> None:
        try:
            self._run_command(cmd)
        except ValueError as exc:
            # Arguments the twin rejects (NaN, wrong ranges): a URScript runtime error.
            self.halt(f"command id {cmd}: {exc}")

    def _run_command(self, cmd: int) -> None:  # noqa: C901 - one branch per script command
        twin = self.twin
        if cmd in (R.MOVEJ, R.MOVEJ_IK, R.MOVEL, R.MOVEL_FK):
            target = self._in_vec6(0)
            velocity, acceleration = self._in_double(6), self._in_double(7)
            asynchronous = self._in_int(1) == 1
            if cmd == R.MOVEJ_IK:
                target = twin.inverse_kinematics(target, None)
                if not self._require(target is not None, "get_inverse_kin"):
                    return
            kind = "movej" if cmd in (R.MOVEJ, R.MOVEJ_IK) else ("movel" if cmd == R.MOVEL else "movel_q")
            self._start_move(kind, target, velocity, acceleration, asynchronous)
        elif cmd in (R.SERVOL, R.SERVOJ):
            self._finish_async()
            ok = twin.servo("servol" if cmd == R.SERVOL else "servoj", self._in_vec6(0),
                            self._in_double(6), self._in_double(7), self._in_double(8),
                            self._in_double(9), self._in_double(10))
            self._require(ok, "servo")
        elif cmd in (R.SPEEDL, R.SPEEDJ):
            self._finish_async()
            self._speed_joint = cmd == R.SPEEDJ
            f = self._slider()
            ok = twin.speed("speedj" if cmd == R.SPEEDJ else "speedl", [v * f for v in self._in_vec6(0)],
                            self._in_double(6) * f * f, self._in_double(7))
            self._require(ok, "speed")
        elif cmd == R.SPEED_STOP:
            self._require(twin.stop("stopj" if self._speed_joint else "stopl", self._in_double(0)), "speed_stop")
        elif cmd == R.SERVO_STOP:
            self._require(twin.stop("stopl", self._in_double(0)), "servo_stop")
        elif cmd in (R.STOPL, R.STOPJ):
            self._finish_async()
            kind = "stopl" if cmd == R.STOPL else "stopj"
            if not self._require(twin.stop(kind, self._in_double(0)), kind):
                return
            if self._in_int(1) == 1:
                self._write_progress(0)
                self._async_done = twin.async_progress_check()
            else:
                self._blocking = twin.motion_done_check()
        elif cmd == R.TEACH_MODE:
            self._require(twin.teach_mode(), "teach_mode")
        elif cmd == R.END_TEACH_MODE:
            self._require(twin.end_teach_mode(), "end_teach_mode")
        elif cmd == R.SET_TCP:
            self._require(twin.set_tcp(self._in_vec6(0)), "set_tcp")
        elif cmd == R.GET_TCP_OFFSET:
            self._set_out_vec6(0, twin.tcp_offset())
        elif cmd == R.GET_FORWARD_KINEMATICS_DEFAULT:
            self._set_out_vec6(0, twin.forward_kinematics(None, None))
        elif cmd == R.GET_FORWARD_KINEMATICS_ARGS:
            self._set_out_vec6(0, twin.forward_kinematics(self._in_vec6(0), self._in_vec6(6)))
        elif cmd in (R.GET_INVERSE_KINEMATICS_DEFAULT, R.GET_INVERSE_KINEMATICS_ARGS):
            qnear = self._in_vec6(6) if cmd == R.GET_INVERSE_KINEMATICS_ARGS else None
            q = twin.inverse_kinematics(self._in_vec6(0), qnear)
            # URScript's get_inverse_kin raises when there is no solution: the program stops.
            if self._require(q is not None, "get_inverse_kin"):
                self._set_out_vec6(0, q)
        elif cmd in (R.GET_INVERSE_KINEMATICS_HAS_SOLUTION_DEFAULT, R.GET_INVERSE_KINEMATICS_HAS_SOLUTION_ARGS):
            qnear = self._in_vec6(6) if cmd == R.GET_INVERSE_KINEMATICS_HAS_SOLUTION_ARGS else None
            self._set_out_int(1, int(twin.inverse_kinematics(self._in_vec6(0), qnear) is not None))
        elif cmd == R.GET_ACTUAL_TOOL_FLANGE_POSE:
            self._set_out_vec6(0, twin.flange_pose())
        elif cmd == R.GET_TARGET_WAYPOINT:
            self._set_out_vec6(0, twin.target_waypoint())
        elif cmd == R.IS_STEADY:
            self._set_out_int(1, int(twin.is_steady()))
        elif cmd == R.IS_POSE_WITHIN_SAFETY_LIMITS:
            self._set_out_int(1, int(twin.pose_within_limits(self._in_vec6(0))))
        elif cmd == R.IS_JOINTS_WITHIN_SAFETY_LIMITS:
            self._set_out_int(1, int(twin.joints_within_limits(self._in_vec6(0))))
        elif cmd == R.PROTECTIVE_STOP:
            # protective_stop() halts the program on the spot: it never signals "done", so
            # ur_rtde's triggerProtectiveStop sees the stop and returns False, as on the arm.
            twin.protective_stop()
            self.box.refresh_safety()
        elif cmd == R.SET_WATCHDOG:
            field = f"input_int_register_{self.offset}"
            self.box.set_watchdog(field, self._in_double(0))
        elif cmd == R.WATCHDOG or cmd in R.DUMMY_OPS:
            pass  # the package itself fed the watchdog; 66-71 are dummy ops in the script
        elif cmd == R.STOP_SCRIPT:
            self.halt("stopScript")
        else:
            # A command this twin does not implement: a real script would run it; failing
            # loudly here beats pretending. The program stops and the client gets False.
            self.halt(f"command id {cmd} is not implemented by the twin")


MAX_SCRIPT_BYTES = 1 << 20
_END_RE = re.compile(rb"^end[ \t]*\r?$", re.MULTILINE)


def handle(box: "ControlBox", conn) -> None:
    """Serve one client of the script port: each whole program it sends replaces the running one.

    ur_rtde sends its control script and never reads this port, so nothing is written back.
    """
    buffer = bytearray()
    while True:
        buffer += conn.recv_some(65536)
        while True:
            text = bytes(buffer).lstrip()
            if not text:
                buffer.clear()
                break
            if text.startswith((b"def ", b"sec ")):
                end = _END_RE.search(text)
                if end is None:
                    break  # the rest of the program is still on its way
                program, rest = text[:end.end()], text[end.end():]
                _run_program(box, program.decode("utf-8", "replace"))
            else:
                line, sep, rest = text.partition(b"\n")
                if not sep:
                    break
                _run_program(box, line.decode("utf-8", "replace"))
            buffer = bytearray(rest)
        if len(buffer) > MAX_SCRIPT_BYTES:
            log.warning("%s: script larger than %d bytes, closing", conn.peer, MAX_SCRIPT_BYTES)
            return


def _run_program(box: "ControlBox", text: str) -> None:
    if script_function_name(text) == SCRIPT_NAME:
        try:
            offset = register_offset(text)
        except ValueError as exc:
            log.warning("%s", exc)
            box.stop_program("unusable control script")
            return
        box.run_control_script(offset)
    else:
        # A real controller would run it; this twin only executes ur_rtde's control script.
        log.warning("unsupported URScript program (only ur_rtde's rtde_control runs): %.60r", text)
        box.stop_program("replaced by an unsupported script")
