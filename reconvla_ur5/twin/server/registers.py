"""The register protocol of ur_rtde 1.6.5's control script (``rtde_control.script``).

ur_rtde writes a command id to ``input_int_register_0`` and the arguments to the input
double registers (``input_int_register_1`` holds the async flag or a count); the script
answers in ``output_int_register_0`` (1 ready for a command, 2 done with it),
``output_int_register_1`` (a boolean/int result), ``output_int_register_2`` (async progress)
and ``output_double_register_0..5`` (FK, IK results). With ur_rtde's
``FLAG_UPPER_RANGE_REGISTERS`` every index is shifted by 24.
"""

from __future__ import annotations

# Command ids (the script's process_cmd branches).
NO_CMD = 0
MOVEJ = 1
MOVEJ_IK = 2
MOVEL = 3
MOVEL_FK = 4
SPEEDJ = 9
SPEEDL = 10
SERVOJ = 11
SPEED_STOP = 15
SERVO_STOP = 16
TEACH_MODE = 18
END_TEACH_MODE = 19
SERVOL = 24
GET_TARGET_WAYPOINT = 28
SET_TCP = 29
GET_INVERSE_KINEMATICS_ARGS = 30
PROTECTIVE_STOP = 31
STOPL = 33
STOPJ = 34
SET_WATCHDOG = 35
IS_POSE_WITHIN_SAFETY_LIMITS = 36
IS_JOINTS_WITHIN_SAFETY_LIMITS = 37
GET_TCP_OFFSET = 40
GET_FORWARD_KINEMATICS_DEFAULT = 43
GET_FORWARD_KINEMATICS_ARGS = 44
GET_INVERSE_KINEMATICS_DEFAULT = 46
IS_STEADY = 47
GET_ACTUAL_TOOL_FLANGE_POSE = 58
GET_INVERSE_KINEMATICS_HAS_SOLUTION_DEFAULT = 60
GET_INVERSE_KINEMATICS_HAS_SOLUTION_ARGS = 61
WATCHDOG = 99  # ur_rtde's enum value; on the wire kickWatchdog sends NO_CMD
DUMMY_OPS = frozenset(range(66, 72))  # direct torque, mass matrix…: no-ops in 1.6.5's script too
STOP_SCRIPT = 255

# Realtime commands: processed every cycle, answered with "ready" at once; the client does not
# wait for "done" (the script's main loop lists them explicitly).
REALTIME = frozenset({SERVOL, SERVOJ, SPEEDJ, SPEEDL, WATCHDOG, 6, 25, 26, 27, 38,
                      GET_ACTUAL_TOOL_FLANGE_POSE}) | DUMMY_OPS

# output_int_register_0 values.
SCRIPT_READY = 1
SCRIPT_DONE = 2

# output_int_register_2 (async progress) layout, as write_async_progress_register builds it.
ASYNC_RUNNING_BIT = 1 << 15
ASYNC_PROGRESS_MASK = 0x7FFF
ASYNC_COUNTER_SHIFT = 16
ASYNC_OP_ID_SHIFT = 24
ASYNC_FIELD_MAX = 127


class AsyncProgress:
    """The script's async progress register: a write counter and an operation id (7 bits
    each), a running bit and a 15-bit progress value."""

    def __init__(self):
        self.write_count = 0
        self.op_id = 0

    def encode(self, value: int) -> int:
        """Register value after one write of ``value``: ``0`` starts an operation, ``>0`` is
        progress, ``<0`` marks it finished."""
        self.write_count = 0 if self.write_count >= ASYNC_FIELD_MAX else self.write_count + 1
        if value == 0:
            self.op_id = 0 if self.op_id >= ASYNC_FIELD_MAX else self.op_id + 1
        reg = (self.write_count << ASYNC_COUNTER_SHIFT) + (self.op_id << ASYNC_OP_ID_SHIFT)
        if value >= 0:
            reg += min(value, ASYNC_PROGRESS_MASK) + ASYNC_RUNNING_BIT
        return reg
